"""One episode's bookkeeping: header and seq on every sample, encode once, spool first, then publish."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable

from google.protobuf.message import Message

from m2r.v1 import events_pb2, stereo_pb2
from services.calibration.artifact import Calibration
from services.common import wire
from services.common.keys import STREAMS
from services.master.encode import complete_joints, stereo_frame
from services.master.rig import EpisodeInfo, Sample, StereoCapture
from services.master.spool import Spool

Publish = Callable[[str, bytes], None]  # (stream, payload)


def wall_ns() -> int:
    return time.time_ns()


class EpisodeRecorder:
    """Records one episode. Seqs come from the spool, so spooling and numbering cannot disagree."""

    def __init__(
        self,
        station: str,
        spool: Spool,
        publish: Publish,
        calibration: Calibration | None = None,
        episode_uid: str | None = None,
    ) -> None:
        self.station = station
        self.spool = spool
        self.publish = publish
        self.calibration = calibration
        self.episode_uid = episode_uid or uuid.uuid4().hex
        self.closed = False

    def _emit(
        self, stream: str, message: Message, capture_mono_ns: int, capture_wall_ns: int, sync: bool = False
    ) -> bytes:
        h = message.header
        h.station = self.station
        h.episode_uid = self.episode_uid
        h.stream = wire.STREAM_ENUM[stream]
        h.seq = self.spool.count(self.episode_uid, stream)
        h.capture_mono_ns = capture_mono_ns
        h.capture_wall_ns = capture_wall_ns
        payload = wire.encode(message)
        self.spool.append(self.episode_uid, stream, payload)  # in the OS's hands before it is on the wire
        if sync:
            self.spool.sync(self.episode_uid)  # the whole episode on disk before its close is announced
        self.publish(stream, payload)
        return payload

    def start(self, info: EpisodeInfo, rig: str, rates_hz: dict[str, float], mono_ns: int) -> None:
        start = events_pb2.EpisodeStart(
            task=info.task,
            bottle=info.bottle,
            rig=rig,
            calibration_version=self.calibration.version if self.calibration else "",
            seed=info.seed,
            rates=[events_pb2.StreamRate(stream=wire.STREAM_ENUM[s], rate_hz=r) for s, r in rates_hz.items()],
        )
        self._emit("events", events_pb2.EpisodeEvent(start=start), mono_ns, wall_ns())

    def record(self, sample: Sample) -> None:
        data = sample.data
        if isinstance(data, StereoCapture):
            data = stereo_frame(data)
        elif isinstance(data, stereo_pb2.StereoFrame):
            data = stereo_pb2.StereoFrame(left=data.left, right=data.right)  # replayed: keep its JPEG
        else:
            data = type(data).FromString(data.SerializeToString())  # the rig's message stays the rig's
            if sample.stream == "joints":
                complete_joints(data, self.calibration)
        self._emit(sample.stream, data, sample.capture_mono_ns, sample.capture_wall_ns or wall_ns())

    def _close(self, event: events_pb2.EpisodeEvent, mono_ns: int) -> bytes:
        self.closed = True
        return self._emit("events", event, mono_ns, wall_ns(), sync=True)

    def _extent(self) -> list[events_pb2.StreamCount]:
        """Every stream's count so far, the closing event included (it is the events stream's last)."""
        streams = []
        for stream in STREAMS:
            n = self.spool.count(self.episode_uid, stream) + (stream == "events")
            streams.append(
                events_pb2.StreamCount(stream=wire.STREAM_ENUM[stream], last_seq=max(n - 1, 0), count=n)
            )
        return streams

    def end(self, mono_ns: int, task_success: bool) -> bytes:
        """Publish the end event stating every stream's extent; returns its bytes (re-put until acked)."""
        end = events_pb2.EpisodeEnd(streams=self._extent(), task_success=task_success)
        return self._close(events_pb2.EpisodeEvent(end=end), mono_ns)

    def abort(self, mono_ns: int, reason: str) -> bytes:
        abort = events_pb2.EpisodeAbort(reason=reason, streams=self._extent())
        return self._close(events_pb2.EpisodeEvent(abort=abort), mono_ns)
