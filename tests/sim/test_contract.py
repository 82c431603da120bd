"""Contract tests over both variants (master rig, robot twin): determinism, units and frames, no MuJoCo
warnings over 10 simulated seconds, no shared buffers."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.kinematics.tool import GRIPPER_OPEN_MAX_M
from services.sim.camera import GLOBAL_VIEW_PX
from services.sim.recording import Recording
from services.sim.replay import TwinReplayer
from services.sim.rig import RigConfig, SimRig
from services.sim.samples import GazeSample, JointSample, PedalEvent, StereoSample, TruthSample, WrenchSample

from .conftest import SEED


def _recording_of(samples: list) -> Recording:
    rec = Recording(SEED)
    for s in samples:
        rec.add(s)
    return rec


def _equal(a, b) -> bool:
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, dict):
            if x.keys() != y.keys() or not all(np.array_equal(x[k], y[k]) for k in x):
                return False
        elif isinstance(x, np.ndarray):
            if not np.array_equal(x, y):
                return False
        elif name != "outcome" and x != y:
            return False
    return True


def test_master_rig_is_deterministic_for_a_seed(master_episode: list) -> None:
    with SimRig(RigConfig(render=False)) as rig:
        again = list(itertools.islice(rig.episode(SEED), 4000))
    assert all(_equal(a, b) for a, b in zip(master_episode[:4000], again, strict=True))


def test_a_different_seed_gives_a_different_episode(master_episode: list) -> None:
    with SimRig(RigConfig(render=False)) as rig:
        other = list(itertools.islice(rig.episode(SEED + 1), 2000))
    assert not all(_equal(a, b) for a, b in zip(master_episode[:2000], other, strict=True))


def test_twin_replay_is_deterministic(master_episode: list) -> None:
    rec = _recording_of(master_episode)
    first, second = TwinReplayer("A"), TwinReplayer("A")
    a, b = first.replay(rec), second.replay(rec)
    assert a.success == b.success and a.cap_angle_rad == b.cap_angle_rad
    np.testing.assert_array_equal(first.world.data.qpos, second.world.data.qpos)


def test_no_mujoco_warnings_over_a_whole_episode_in_either_variant(master_episode: list) -> None:
    with SimRig(RigConfig(render=False)) as rig:
        for _sample in rig.episode(SEED):
            pass
        assert rig.world.time_s >= 8.0  # every subtask, contacts included
        assert not any(rig.world.warning_counts().values()), rig.world.warning_counts()
    twin = TwinReplayer("A")
    twin.replay(_recording_of(master_episode))
    assert twin.world.time_s >= 8.0
    assert not any(twin.world.warning_counts().values()), twin.world.warning_counts()


def test_every_stream_is_in_its_documented_unit_and_range(master_episode: list) -> None:
    joints = [s for s in master_episode if isinstance(s, JointSample)]
    wrenches = [s for s in master_episode if isinstance(s, WrenchSample)]
    gazes = [s for s in master_episode if isinstance(s, GazeSample)]
    truths = [s for s in master_episode if isinstance(s, TruthSample)]
    q = np.array([s.q_rad for s in joints])
    assert q.shape[1] == 6 and np.all(np.abs(q) <= 2 * np.pi)
    assert all(
        -0.05 <= s.gripper_m <= GRIPPER_OPEN_MAX_M and 0 <= s.gripper_gap_m <= GRIPPER_OPEN_MAX_M + 1e-3
        for s in joints
    )
    # F/T in N and N·m, sensor frame: at rest before anything is touched it carries the gripper's weight,
    # about 5.2 N, pointing up in the world, i.e. along the sensor's z when the tool points down (left hand).
    rest = np.array([s.force_n for s in wrenches if s.arm == "left" and s.stamp_ns < 200_000_000])
    assert 4.5 < np.linalg.norm(rest.mean(axis=0)) < 5.6 and rest.mean(axis=0)[2] < -4.5
    px = np.array([np.concatenate([g.left_px, g.right_px]) for g in gazes])
    assert np.all((px > -GLOBAL_VIEW_PX / 2) & (px < 1.5 * GLOBAL_VIEW_PX))
    tips = np.array([t.world_from_tip_mocap["left"] for t in truths])
    np.testing.assert_allclose(tips[:, 3], np.tile([0, 0, 0, 1], (len(tips), 1)))
    assert np.all((tips[:, 2, 3] > 0.75) & (tips[:, 2, 3] < 1.2))  # metres above the floor, over the table


def test_streams_run_at_their_rates_with_monotonic_capture_stamps(master_episode: list) -> None:
    duration_s = master_episode[-1].stamp_ns / 1e9
    by_type: dict[str, list[int]] = {}
    for s in master_episode:
        key = type(s).__name__ + (f":{s.arm}" if hasattr(s, "arm") else "")
        by_type.setdefault(key, []).append(s.stamp_ns)
    rates = {"JointSample:left": 100, "WrenchSample:right": 500, "GazeSample": 120, "TruthSample": 100}
    for key, hz in rates.items():
        stamps = np.array(by_type[key])
        assert np.all(np.diff(stamps) > 0)
        assert abs(len(stamps) / duration_s - hz) < 0.02 * hz, key
        nominal = np.arange(len(stamps)) * 1e9 / hz  # the first sample is due at time 0
        assert np.all(stamps - nominal < 2_000_001) and np.all(stamps - nominal > -1)  # ≤ 1 physics step late


def test_readings_and_samples_never_share_buffers(master_episode: list) -> None:
    with SimRig(RigConfig(render=True, stereo_hz=50.0)) as rig:
        samples = list(itertools.islice(rig.episode(SEED), 400))
        world = rig.world
        q = world.joint_angles_rad("left")
        q[:] = 99.0
        assert not np.any(world.joint_angles_rad("left") == 99.0)
        force, _ = world.wrench_ft("left")
        force[:] = 99.0
        assert not np.any(world.wrench_ft("left")[0] == 99.0)
        pose = world.world_from_tip("left")
        pose[:] = 0.0
        assert np.any(world.world_from_tip("left") != 0.0)
    arrays = []
    for s in samples:
        for name in s.__dataclass_fields__:
            value = getattr(s, name)
            values = value.values() if isinstance(value, dict) else [value]
            arrays += [v for v in values if isinstance(v, np.ndarray)]
    stereo = [s for s in samples if isinstance(s, StereoSample)]
    assert len(stereo) >= 2
    images = [x for s in stereo for x in (s.left_rgb, s.right_rgb)]
    others = [a for a in arrays if not any(a is x for x in images)][:80]
    for a, b in itertools.combinations(others + images, 2):
        assert not np.shares_memory(a, b)
    assert stereo[0].left_rgb.shape == (256, 256, 3) and stereo[0].left_rgb.dtype == np.uint8


@pytest.mark.parametrize("subtask", ["GraspBottle", "GraspCap", "Rotate"])
def test_pedal_events_bracket_each_subtask_in_order(master_episode: list, subtask: str) -> None:
    events = [(e.subtask, e.kind) for e in master_episode if isinstance(e, PedalEvent)]
    assert events == [(s, k) for s in ("GraspBottle", "GraspCap", "Rotate") for k in ("start", "end")]
    assert (subtask, "end") in events
