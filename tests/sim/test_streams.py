"""What the rig streams mean: gaze fixes the current target and saccades at subtask changes, the
global/local label follows the tip into the fovea, the F/T feels the cap."""

from __future__ import annotations

import itertools

import numpy as np

from services.sim.camera import StereoCamera
from services.sim.layout import Layout
from services.sim.samples import GazeSample, PedalEvent, TruthSample, WrenchSample


def _event_ns(samples: list, subtask: str, kind: str) -> int:
    return next(
        s.stamp_ns for s in samples if isinstance(s, PedalEvent) and (s.subtask, s.kind) == (subtask, kind)
    )


def test_gaze_saccades_to_the_cap_when_grasp_cap_starts(master_episode: list) -> None:
    t_switch = _event_ns(master_episode, "GraspCap", "start")
    gaze = [(s.stamp_ns, s.left_px) for s in master_episode if isinstance(s, GazeSample)]
    before = np.array([px for t, px in gaze if t_switch - 300_000_000 < t < t_switch])
    after = np.array([px for t, px in gaze if t_switch + 100_000_000 < t < t_switch + 400_000_000])
    # The bottle's middle is far below the cap in the image; the jump is done within 100 ms.
    assert np.linalg.norm(after.mean(0) - before.mean(0)) > 40
    # Fixational noise: the gaze wanders by a few pixels around the target, never frozen.
    assert 0.5 < after.std(0).max() < 12


def test_gaze_lands_on_the_cap_in_both_eyes(master_episode: list) -> None:
    stereo = StereoCamera.from_layout(Layout())
    t0, t1 = _event_ns(master_episode, "Rotate", "start"), _event_ns(master_episode, "Rotate", "end")
    gaze = [s for s in master_episode if isinstance(s, GazeSample) and t0 < s.stamp_ns < t1]
    truth = next(s for s in master_episode if isinstance(s, TruthSample) and s.stamp_ns > t0)
    cap = truth.world_from_tip_mocap["left"][:3, 3]  # the left tip sits at the cap while rotating
    for eye, attr in (("left", "left_px"), ("right", "right_px")):
        mean = np.mean([getattr(g, attr) for g in gaze], axis=0)
        assert np.linalg.norm(mean - stereo.project(eye, cap)) < 15


def test_the_local_label_turns_on_near_the_cap_and_is_off_far_from_it(master_episode: list) -> None:
    t0, t1 = _event_ns(master_episode, "GraspCap", "start"), _event_ns(master_episode, "GraspCap", "end")
    labels = [
        (s.stamp_ns, s.local)
        for s in master_episode
        if isinstance(s, TruthSample) and t0 <= s.stamp_ns <= t1 and s.active_arm == "left"
    ]
    assert not labels[0][1]  # the left hand starts out of the fovea
    assert labels[-1][1]  # and ends on the cap inside it
    switches = sum(a != b for (_, a), (_, b) in itertools.pairwise(labels))
    assert switches <= 3


def test_the_left_ft_feels_the_cap_torque_only_while_rotating(master_episode: list) -> None:
    t0, t1 = _event_ns(master_episode, "Rotate", "start"), _event_ns(master_episode, "Rotate", "end")
    torque = [
        (s.stamp_ns, s.torque_nm[2])
        for s in master_episode
        if isinstance(s, WrenchSample) and s.arm == "left"
    ]
    during = max(abs(tz) for t, tz in torque if t0 < t < t1)
    before = max(abs(tz) for t, tz in torque if t < t0 - 1_000_000_000)
    assert during > 0.05 and before < 0.02
