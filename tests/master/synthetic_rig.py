"""A small deterministic rig for agent tests: every stream at its rate, real protobufs, real pixels."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from m2r.v1 import events_pb2, gaze_pb2, joints_pb2, wrench_pb2
from services.master.rig import CameraView, EpisodeInfo, Sample, StereoCapture

VIEW = CameraView(fx_px=300.0, fy_px=300.0, cx_px=128.0, cy_px=128.0, crop_centre_px=(678.0, 428.0))


class SyntheticEpisode:
    def __init__(self, seed: int, duration_s: float, rates: dict[str, float], image_px: int) -> None:
        self.info = EpisodeInfo(bottle="A", seed=seed)
        self.start_mono_ns = 1_000_000_000 * (seed + 1)
        self.task_success = False
        self.duration_s = duration_s
        self.rates = rates
        self.image_px = image_px

    def _message(self, stream: str, i: int):
        if stream == "joints":
            m = joints_pb2.JointState()
            for arm, sign in ((m.left, 1.0), (m.right, -1.0)):
                arm.encoder_rad.extend([sign * 0.1 * i % 1.0, -1.2, 1.4, -1.7, -1.57, 0.0])
                arm.gripper_m = 0.04
            return m
        if stream == "wrench":
            m = wrench_pb2.Wrench()
            m.left.force_n.z = float(i)
            return m
        if stream == "gaze":
            m = gaze_pb2.Gaze(valid=True, confidence=0.9)
            m.left_px.x_px = m.right_px.x_px = 128.0 + i % 7
            return m
        rng = np.random.default_rng(i)
        img = rng.integers(0, 255, (self.image_px, self.image_px, 3), dtype=np.uint8)
        return StereoCapture(img, img[::-1].copy(), VIEW, VIEW)

    def __iter__(self) -> Iterator[Sample]:
        events = []
        for stream, rate in self.rates.items():
            n = int(self.duration_s * rate)
            events += [(int(i * 1e9 / rate), stream, i) for i in range(n)]
        events.sort()
        for k, (t_ns, stream, i) in enumerate(events):
            if k == len(events) // 2:  # the pedal, half-way
                boundary = events_pb2.SubtaskBoundary(subtask=events_pb2.Subtask.SUBTASK_GRASP_CAP)
                yield Sample(
                    "events", self.start_mono_ns + t_ns, None, events_pb2.EpisodeEvent(subtask=boundary)
                )
            yield Sample(stream, self.start_mono_ns + t_ns, None, self._message(stream, i))
        self.task_success = True


class SyntheticRig:
    name = "sim"

    def __init__(self, episodes: int = 2, duration_s: float = 1.0, image_px: int = 32, rates=None) -> None:
        self.n = episodes
        self.duration_s = duration_s
        self.image_px = image_px
        self._rates = rates or {"joints": 100.0, "wrench": 500.0, "gaze": 120.0, "stereo": 10.0}
        self.connected = False

    @property
    def rates_hz(self) -> dict[str, float]:
        return dict(self._rates)

    def connect(self) -> None:
        self.connected = True

    def episodes(self) -> Iterator[SyntheticEpisode]:
        for seed in range(self.n):
            yield SyntheticEpisode(seed, self.duration_s, self._rates, self.image_px)

    def disconnect(self) -> None:
        self.connected = False
