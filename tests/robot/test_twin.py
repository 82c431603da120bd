"""What only the twin promises: episodes start as the demonstration with that seed did, determinism for a
seed, a quiet simulation, and default workspace boxes that hold a demonstration."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot.robot import ARMS, Command
from services.robot.safety import SafetyLimits
from services.robot.twin import TwinRobot


@pytest.fixture(scope="module")
def twin():
    with TwinRobot("A") as robot:
        yield robot


def test_an_episode_starts_as_the_demonstration_with_that_seed(twin) -> None:
    from services.sim.demonstrator import home_tip_poses
    from services.sim.rig import episode_setup

    twin.begin_episode(11)
    setup = episode_setup(11, twin.world)
    assert twin.setup == setup
    bottle = twin.world.world_from_bottle()
    assert np.allclose(bottle[:2, 3], setup.bottle_xy_m, atol=2e-3)  # settled on the table
    assert twin.world.model.dof_frictionloss[twin.world.cap_dof] == setup.cap_torque_nm
    home = home_tip_poses(np.random.default_rng([11, 1]))
    for arm in ARMS:
        assert np.allclose(twin.world.world_from_tip(arm)[:3, 3], home[arm][:3, 3], atol=2e-3)


def test_a_repeated_trial_keeps_the_bottle_and_draws_the_arms_start_and_noise_afresh(twin) -> None:
    starts = {}
    for repeat in (0, 1, 0):
        twin.repeat = repeat
        twin.begin_episode(11)
        starts.setdefault(repeat, []).append(
            (twin.setup, twin.world.world_from_tip("left")[:3, 3].copy(), twin.observe().wrench[-1].copy())
        )
    twin.repeat = 0
    (first, again), (other,) = starts[0], starts[1]
    assert first[0] == again[0] == other[0]  # the validation episode's bottle pose, cap torque, ...
    assert np.allclose(first[1], again[1]) and np.array_equal(first[2], again[2])  # repeat 0: as before
    assert 1e-4 < np.linalg.norm(other[1] - first[1]) < 0.05  # another start of the arm, within the jitter
    assert not np.array_equal(other[2], first[2])  # other F/T noise


def test_the_same_seed_and_commands_give_the_same_episode(twin) -> None:
    runs = []
    for _ in range(2):
        twin.begin_episode(4)
        obs = twin.observe()
        target = obs.state7["right"].copy()
        for _ in range(3):
            target[0] += 0.01
            twin.act(Command({"right": target.copy()}))
        end = twin.observe()
        runs.append((end.state7["right"], end.views["left"], end.wrench))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert np.array_equal(runs[0][1], runs[1][1]) and np.array_equal(runs[0][2], runs[1][2])


def test_one_simulated_second_raises_no_mujoco_warning(twin) -> None:
    twin.begin_episode(2)
    obs = twin.observe()
    target = obs.state7["left"].copy()
    for i in range(10):  # down towards the cap and back, closing the gripper
        target[2] += -0.01 if i < 5 else 0.01
        target[6] = max(0.04, target[6] - 0.008)
        twin.act(Command({"left": target.copy()}))
    assert twin.now_ns() >= 1_000_000_000
    assert not any(twin.world.warning_counts().values())


def test_the_wrench_window_is_the_500_hz_sensor_stream(twin) -> None:
    twin.begin_episode(1)
    before = twin.observe()
    twin.act(Command({}))
    after = twin.observe()
    assert after.wrench_stamp_ns - before.wrench_stamp_ns == 100_000_000
    # 50 new rows per 10 Hz step: the newest 14 of the old window are the oldest 14 of the new one
    assert np.array_equal(after.wrench[:14], before.wrench[-14:])
    assert abs(after.wrench[-1, 2]) > 1.0  # the gripper's weight on the left sensor's z


def test_the_default_workspace_holds_a_whole_demonstration() -> None:
    """The scripted demonstrator's true tip path (the states the policy learns) never leaves the boxes."""
    from services.sim.rig import RigConfig, SimRig
    from services.sim.samples import TruthSample

    limits = SafetyLimits()
    with SimRig(RigConfig(render=False)) as rig:
        tips = [s.base_from_tip_mocap for s in rig.episode(0) if isinstance(s, TruthSample)]
    assert len(tips) > 300
    for arm in ARMS:
        box = limits.workspace[arm]
        outside = [t[arm][:3, 3] for t in tips if not box.contains(t[arm][:3, 3])]
        assert not outside, f"{arm}: {len(outside)} samples outside {box}, e.g. {outside[0]}"
