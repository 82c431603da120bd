"""The `Rig` interface: what a demonstration station's hardware (or its simulation) gives the agent.

A rig knows its streams and their nominal rates while disconnected. Each episode it yields samples in
capture order, each stamped at capture. The agent adds the header (station, episode, seq), forward
kinematics, calibration and JPEG encoding, so every backend stays a thin reader of its sources.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from google.protobuf.message import Message


@dataclass(frozen=True)
class EpisodeInfo:
    """What the rig knows about the episode it is about to record (goes into the start event)."""

    task: str = "bottle-cap"
    bottle: str = "A"
    seed: int = 0


@dataclass(frozen=True)
class CameraView:
    """Intrinsics of one transmitted eye image and where it was cropped from the sensor frame, px."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    crop_centre_px: tuple[float, float]
    sensor_size_px: tuple[int, int] = (1280, 720)
    frame_id: str = ""


@dataclass
class StereoCapture:
    """Raw pixels of both eyes (H×W×3 uint8 RGB); the agent encodes them as JPEG."""

    left_rgb: np.ndarray
    right_rgb: np.ndarray
    left_view: CameraView
    right_view: CameraView


@dataclass
class Sample:
    """One captured sample. `data` is the stream's protobuf message without its header (joints, wrench,
    gaze, events: the subtask boundaries of the pedal), or for stereo a StereoCapture or an already
    encoded m2r.v1.StereoFrame (the replay rig)."""

    stream: str
    capture_mono_ns: int
    # Hardware stamps the wall clock at capture. Simulated and replayed rigs leave it None: their sample
    # is "captured" when the agent takes it (after pacing), so the agent stamps it then.
    capture_wall_ns: int | None
    data: Message | StereoCapture
    ground_truth: dict = field(default_factory=dict)  # sim-only extras, never published


class RigEpisode(Protocol):
    """One episode as a rig records it: iterate it for the samples, then read its outcome."""

    info: EpisodeInfo
    start_mono_ns: int  # the rig's clock at episode start (same clock as its samples)
    task_success: bool  # valid once iteration has finished (sim: the success detectors)

    def __iter__(self) -> Iterator[Sample]: ...


class Rig(Protocol):
    name: str  # "sim", "replay" or "hardware"

    @property
    def rates_hz(self) -> dict[str, float]:
        """Nominal rate of each stream this rig produces; known while disconnected."""
        ...

    def connect(self) -> None: ...

    def episodes(self) -> Iterator[RigEpisode]:
        """Each episode in turn, its samples in capture order; ends when the rig has no more."""
        ...

    def disconnect(self) -> None: ...
