"""Typed samples of the rig's streams, each stamped with its capture time (simulation time, ns).

The master agent publishes these over the wire; this module knows nothing about transport. Arrays are
owned by the sample (copies of the simulator's buffers), so a consumer may keep or modify them.

Default stream rates (RigConfig): encoders 100 Hz, F/T 500 Hz, gaze 120 Hz, stereo 10 Hz, ground truth
with the encoders. A stream is sampled at the first physics step at or after each due time, so a
stamp is at most one physics step (2 ms) late of its nominal instant, never early.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class JointSample:
    """Master encoders of one arm (rad, DH joint order) and its gripper.

    gripper_m is the gripper's opening command (the master's trigger; the twin replays it); below the held
    object's width it encodes squeeze. gripper_gap_m is the measured distance between the pads.
    """

    stamp_ns: int
    arm: str
    q_rad: np.ndarray  # (6,)
    gripper_m: float
    gripper_gap_m: float


@dataclass(frozen=True)
class WrenchSample:
    """One arm's F/T reading in the sensor frame (z along the tool axis): force N, torque N·m.

    Raw, like the real sensor: it includes the gripper's weight and sensor noise.
    """

    stamp_ns: int
    arm: str
    force_n: np.ndarray  # (3,)
    torque_nm: np.ndarray  # (3,)


@dataclass(frozen=True)
class GazeSample:
    """Where the demonstrator looks, in each eye's 256×256 global-view pixels (u right, v down)."""

    stamp_ns: int
    left_px: np.ndarray  # (2,)
    right_px: np.ndarray  # (2,)


@dataclass(frozen=True)
class StereoSample:
    """Both eyes' RGB images, uint8 (H, W, 3): the 256×256 global views or full 1280×720 frames."""

    stamp_ns: int
    left_rgb: np.ndarray
    right_rgb: np.ndarray


@dataclass(frozen=True)
class PedalEvent:
    """A foot-pedal press at a subtask boundary: kind is "start" or "end"."""

    stamp_ns: int
    subtask: str
    kind: str


@dataclass(frozen=True)
class TruthSample:
    """Simulation-only ground truth with the encoders: mocap tip poses and the dual-action label.

    world_from_tip_mocap: arm → 4x4 true tip pose in the world. local is True when the active arm's tip lies
    inside the 128×128 fovea around the gaze in both eyes (the paper's local-action label).
    """

    stamp_ns: int
    world_from_tip_mocap: dict[str, np.ndarray]
    base_from_tip_mocap: dict[str, np.ndarray]
    active_arm: str
    local: bool
    cap_angle_rad: float
    bottle_tilt_rad: float


@dataclass(frozen=True)
class EpisodeEnd:
    """Last sample of an episode: the success detectors' verdicts (simulation-only)."""

    stamp_ns: int
    outcome: object  # detectors.TaskOutcome


Sample = JointSample | WrenchSample | GazeSample | StereoSample | PedalEvent | TruthSample | EpisodeEnd
