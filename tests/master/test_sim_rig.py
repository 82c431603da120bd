"""The sim rig adapter: one real demonstration in the master variant, as the agent will see it."""

from __future__ import annotations

import argparse

import pytest

from m2r.v1 import events_pb2, joints_pb2, wrench_pb2
from services.common.config import from_mapping
from services.common.errors import ConfigError
from services.master.rig import StereoCapture
from services.master.rigs import make_rig
from services.master.rigs.sim import SimRig
from services.master.settings import MasterSettings
from services.sim.demonstrator import DemoConfig


@pytest.fixture(scope="module")
def episode_samples():
    rig = SimRig(bottle="A", first_seed=0)
    rig.connect()
    try:
        episode = next(iter(rig.episodes()))
        samples = list(episode)
    finally:
        rig.disconnect()
    return episode, samples


def test_every_stream_arrives_in_capture_order_at_its_rate(episode_samples) -> None:
    episode, samples = episode_samples
    stamps = [s.capture_mono_ns for s in samples]
    assert stamps == sorted(stamps)
    duration_s = (stamps[-1] - stamps[0]) / 1e9
    by_stream = {
        name: [s for s in samples if s.stream == name] for name in ("joints", "wrench", "gaze", "stereo")
    }
    for name, rate in SimRig().rates_hz.items():
        assert abs(len(by_stream[name]) / duration_s - rate) / rate < 0.05, name
    assert all(s.capture_wall_ns is None for s in samples)  # the agent stamps wall time at capture
    assert episode.task_success in (True, False) and episode.outcome is not None


def test_messages_carry_both_arms_and_ground_truth(episode_samples) -> None:
    _, samples = episode_samples
    joints = next(s.data for s in samples if s.stream == "joints")
    assert isinstance(joints, joints_pb2.JointState)
    for arm in (joints.left, joints.right):
        assert len(arm.encoder_rad) == 6 and arm.HasField("mocap_tip")
        assert 0.0 <= arm.gripper_m <= 0.1
    assert joints.HasField("sim_truth") and joints.sim_truth.active_arm == "right"
    wrench = next(s.data for s in samples if s.stream == "wrench")
    assert isinstance(wrench, wrench_pb2.Wrench) and wrench.HasField("left") and wrench.HasField("right")
    frame = next(s.data for s in samples if s.stream == "stereo")
    assert isinstance(frame, StereoCapture) and frame.left_rgb.shape == (256, 256, 3)
    assert frame.left_view.crop_centre_px == (678.0, 428.0) and frame.right_view.crop_centre_px == (
        756.0,
        428.0,
    )


def test_the_pedal_marks_the_three_subtasks_in_order(episode_samples) -> None:
    _, samples = episode_samples
    boundaries = [s.data.subtask.subtask for s in samples if s.stream == "events"]
    S = events_pb2.Subtask
    assert boundaries == [S.SUBTASK_GRASP_BOTTLE, S.SUBTASK_GRASP_CAP, S.SUBTASK_ROTATE]


def test_the_sim_section_reaches_the_demonstrator_and_a_bad_range_is_refused_by_name() -> None:
    flags = argparse.Namespace(bottle="A", seed=3, shard=[])
    settings = from_mapping(MasterSettings, {"sim": {"bottle_grasp_short_m": [0.005, 0.02]}}, "master")
    assert make_rig(settings, flags).demo.bottle_grasp_short_m == (0.005, 0.02)
    assert make_rig(MasterSettings(), flags).demo == DemoConfig()  # on the bottle's axis
    for bad in ([0.02, 0.01], [-0.001, 0.01], [0.0, 0.03], [0.01]):
        with pytest.raises(ConfigError, match=r"master\.sim\.bottle_grasp_short_m"):
            from_mapping(MasterSettings, {"sim": {"bottle_grasp_short_m": bad}}, "master")
