"""The Robot contract, the same tests over the MuJoCo twin and the UR5 backend on the fake ur_rtde cell."""

from __future__ import annotations

import time

import numpy as np
import pytest

from services.robot.robot import ARMS, Command, NotConnectedError, Observation
from services.robot.safety import rotation_angle

BACKENDS = ("twin", "ur5")


def settle(robot) -> None:
    """Let a real-time backend execute the last command (the twin executes inside act)."""
    if robot.name == "ur5":
        time.sleep(1.0 / robot.control_hz)


@pytest.mark.parametrize("kind", BACKENDS)
def test_specs_are_known_while_disconnected_and_io_needs_a_connection(make_robot, kind: str) -> None:
    robot = make_robot(kind)
    spec, action = robot.observation_spec, robot.action_spec
    assert spec.eyes == ("left", "right") and spec.image_shape == (256, 256, 3)
    assert spec.arms == ARMS and len(spec.state7_names) == 7 and len(spec.wrench_channels) == 12
    assert action.limits.max_step_m > 0 and set(action.limits.workspace) == set(ARMS)
    assert not robot.is_connected
    with pytest.raises(NotConnectedError):
        robot.observe()
    with pytest.raises(NotConnectedError):
        robot.act(Command({}))


def check_observation(obs: Observation, robot) -> None:
    spec = robot.observation_spec
    assert set(obs.views) == set(spec.eyes)
    for image in obs.views.values():
        assert image.shape == spec.image_shape and image.dtype == np.uint8
    for arm in ARMS:
        assert obs.q_rad[arm].shape == (spec.joints,) and np.all(np.isfinite(obs.q_rad[arm]))
        assert obs.state7[arm].shape == (7,) and np.all(np.isfinite(obs.state7[arm]))
        assert 0.0 <= obs.gripper_gap_m[arm] <= 0.1
    assert obs.wrench.shape == (spec.wrench_window, 12) and np.all(np.isfinite(obs.wrench))
    assert obs.stamp_ns <= robot.now_ns() and not obs.protective_stop


@pytest.mark.parametrize("kind", BACKENDS)
def test_observations_match_the_spec_and_own_their_arrays(make_robot, kind: str) -> None:
    with make_robot(kind) as robot:
        robot.begin_episode(3)
        first = robot.observe()
        check_observation(first, robot)
        kept = {arm: first.q_rad[arm].copy() for arm in ARMS}
        first.q_rad["left"][:] = 99.0
        first.views["left"][:] = 7
        first.wrench[:] = 1e9
        again = robot.observe()
        check_observation(again, robot)
        assert np.allclose(again.q_rad["left"], kept["left"], atol=1e-3)
        assert not np.all(again.views["left"] == 7)
    assert not robot.is_connected


@pytest.mark.parametrize("kind", BACKENDS)
def test_holding_the_measured_state_is_sent_unchanged(make_robot, kind: str) -> None:
    with make_robot(kind) as robot:
        robot.begin_episode(1)
        obs = robot.observe()
        sent = robot.act(Command({arm: obs.state7[arm] for arm in ARMS}))
        assert sent.interventions == () and not sent.held
        for arm in ARMS:
            assert np.allclose(sent.target7[arm], obs.state7[arm])
        assert robot.interventions.total() == 0


@pytest.mark.parametrize("kind", BACKENDS)
def test_a_far_target_is_clamped_and_the_command_really_sent_is_returned(make_robot, kind: str) -> None:
    with make_robot(kind) as robot:
        robot.begin_episode(1)
        obs = robot.observe()
        lim = robot.limits
        target = obs.state7["right"].copy()
        target[:3] += (0.0, 0.0, 0.5)  # 50 cm in one step, out of the box
        target[5] += 1.0  # 1 rad of yaw
        target[6] = 0.5  # beyond the gripper's range
        sent = robot.act(Command({"right": target}))
        s = sent.target7["right"]
        assert np.linalg.norm(s[:3] - obs.state7["right"][:3]) <= lim.max_step_m + 1e-9
        assert rotation_angle(obs.state7["right"][3:6], s[3:6]) <= lim.max_step_rad + 1e-7
        assert s[6] <= lim.gripper_max_m
        assert {"clamp_position_step", "clamp_orientation_step", "clamp_gripper_range"} <= set(
            sent.interventions
        )
        snapshot = robot.interventions.snapshot()
        assert snapshot["clamp_position_step"] == 1 and snapshot["clamp_gripper_range"] == 1
        assert np.allclose(sent.target7["left"], obs.state7["left"])  # the other arm held


@pytest.mark.parametrize("kind", BACKENDS)
@pytest.mark.parametrize(
    "bad",
    [
        {"right": np.full(7, np.nan)},
        {"right": np.array([0.0, 0.0, np.inf, 0, 0, 0, 0.05])},
        {"right": np.zeros(6)},
        {"elbow": np.zeros(7)},
        {"right": "forward"},
    ],
    ids=["nan", "inf", "shape", "unknown-arm", "text"],
)
def test_invalid_commands_are_refused_and_every_arm_holds(make_robot, kind: str, bad) -> None:
    with make_robot(kind) as robot:
        robot.begin_episode(1)
        obs = robot.observe()
        first = robot.act(Command({arm: obs.state7[arm] for arm in ARMS}))
        sent = robot.act(Command(bad))
        assert sent.held and sent.hold_reason == "invalid_action"
        for arm in ARMS:
            assert np.array_equal(sent.target7[arm], first.target7[arm])
            assert np.array_equal(sent.q_rad[arm], first.q_rad[arm])
        assert robot.interventions["invalid_action"] == 1


@pytest.mark.parametrize("kind", BACKENDS)
def test_the_arm_follows_small_steps_and_the_gripper_its_command(make_robot, kind: str) -> None:
    with make_robot(kind) as robot:
        robot.begin_episode(2)
        start = robot.observe()
        target = start.state7["right"].copy()
        for _ in range(6):
            target[2] += 0.01
            target[6] = max(0.05, target[6] - 0.01)
            sent = robot.act(Command({"right": target.copy()}))
            assert not sent.interventions
            settle(robot)
        for _ in range(3):  # let the servo finish the last segment
            robot.act(Command({}))
            settle(robot)
        end = robot.observe()
        assert end.state7["right"][2] - start.state7["right"][2] == pytest.approx(0.06, abs=0.01)
        assert end.state7["right"][6] == pytest.approx(0.05)
        assert end.gripper_gap_m["right"] == pytest.approx(0.05, abs=0.005)


@pytest.mark.parametrize("kind", BACKENDS)
def test_the_context_manager_disconnects_on_an_error(make_robot, kind: str) -> None:
    robot = make_robot(kind)
    with pytest.raises(RuntimeError, match="boom"), robot:
        assert robot.is_connected
        raise RuntimeError("boom")
    assert not robot.is_connected
    robot.disconnect()  # twice is harmless
