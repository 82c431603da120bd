"""A fake fleet for dashboard tests: stations publishing every demo stream, and an ingest status.

Messages are tests.wire.samples' populated examples with their headers rewritten (station, seq, capture
times) and real JPEG stereo frames from simplejpeg: each eye is a flat, saturated colour with a white
square, so a screenshot of the viewer can be searched for them.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import simplejpeg
import zenoh

from m2r.v1 import events_pb2, ingest_pb2
from services.common import wire
from services.common.config import ZenohSettings
from services.common.keys import STREAMS, FleetKeys
from services.common.session import demo_publisher, open_session
from tests.wire.samples import all_messages

# Eye colours (RGB) of the synthetic frames: magenta left, cyan right; far from the viewer's greys.
EYE_RGB = {"left": (230, 20, 200), "right": (20, 210, 230)}
IMAGE_PX = 256


def eye_jpeg(eye: str, t_s: float) -> bytes:
    """A 256² JPEG of the eye's colour with a white square that moves with time."""
    image = np.empty((IMAGE_PX, IMAGE_PX, 3), dtype=np.uint8)
    image[:] = EYE_RGB[eye]
    x = int(64 + 48 * math.sin(t_s))
    image[96:160, x : x + 64] = 255
    return simplejpeg.encode_jpeg(image, quality=85, colorspace="RGB")


def stream_message(kind: str, station: str, seq: int, t_s: float, wall0_ns: int):
    """One message of `kind` (a samples.all_messages() name) for `station` at sim time t_s."""
    message = type(_SAMPLES[kind])()
    message.CopyFrom(_SAMPLES[kind])
    h = message.header
    h.station, h.seq = station, seq
    h.episode_uid = "ab" * 16
    h.capture_mono_ns = int(t_s * 1e9)
    h.capture_wall_ns = wall0_ns + h.capture_mono_ns
    if kind == "Wrench":
        message.left.force_n.z = -9.8 + 3 * math.sin(2 * t_s)
        message.right.force_n.x = 2 * math.cos(3 * t_s)
        message.left.torque_nm.z = 0.3 * math.sin(t_s)
    elif kind == "JointState":
        for arm, sign in ((message.left, 1.0), (message.right, -1.0)):
            del arm.encoder_rad[:]
            arm.encoder_rad.extend(
                [sign * 0.4 * math.sin(t_s + i) - (1.2 if i == 1 else 0) for i in range(6)]
            )
    elif kind == "Gaze":
        message.left_px.x_px = 128 + 60 * math.cos(t_s)
        message.left_px.y_px = 128 + 40 * math.sin(t_s)
        message.right_px.x_px = message.left_px.x_px - 12
        message.right_px.y_px = message.left_px.y_px
    elif kind == "StereoFrame":
        message.left.jpeg = eye_jpeg("left", t_s)
        message.right.jpeg = eye_jpeg("right", t_s)
    return message


_SAMPLES = all_messages()
KIND = {"joints": "JointState", "wrench": "Wrench", "gaze": "Gaze", "stereo": "StereoFrame"}
RATES_HZ = {"joints": 50.0, "wrench": 100.0, "gaze": 60.0, "stereo": 10.0}


class FakeFleet:
    """Publishes every stream of `stations` (at RATES_HZ unless told) on a monotonic clock until stopped."""

    def __init__(
        self, endpoint: str, fleet: str, stations: list[str], rates_hz: dict[str, float] | None = None
    ) -> None:
        self.keys = FleetKeys(fleet)
        self.rates_hz = rates_hz or RATES_HZ
        self.stations = stations
        self.session = open_session(ZenohSettings(connect=[endpoint]))
        self.pubs = {
            (s, stream): demo_publisher(
                self.session,
                self.keys.master_stream(s, stream),
                wire.schema_name(wire.STREAM_MESSAGES[stream]),
            )
            for s in stations
            for stream in STREAMS
        }
        self.status_pub = self.session.declare_publisher(
            self.keys.ingest_status(),
            encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("m2r.v1.IngestStatus"),
        )
        self.published: dict[str, int] = dict.fromkeys(STREAMS, 0)
        self._stop = threading.Event()
        self._streaming = threading.Event()
        self._streaming.set()
        self._thread = threading.Thread(target=self._run, name="fake-fleet", daemon=True)

    def __enter__(self) -> FakeFleet:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        self.session.close()

    def pause(self) -> None:
        """Publish nothing more (the sessions stay open), as a fleet between episodes with its ingest idle."""
        self._streaming.clear()

    def put_raw(self, station: str, stream: str, payload: bytes, schema: str | None = None) -> None:
        """A payload as it is, for bad-input tests (schema None: the stream's own)."""
        key = self.keys.master_stream(station, stream)
        if schema is None:
            self.pubs[station, stream].put(payload)
        else:
            self.session.put(key, payload, encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(schema))

    def _event(self, station: str, seq: int, t_s: float, wall0_ns: int, kind: str):
        event = events_pb2.EpisodeEvent()
        event.CopyFrom(_SAMPLES[f"EpisodeEvent.{kind}"])
        h = event.header
        h.station, h.seq, h.episode_uid = station, seq, "ab" * 16
        h.capture_mono_ns = int(t_s * 1e9)
        h.capture_wall_ns = wall0_ns + h.capture_mono_ns
        return event

    def _status(self, t_s: float) -> ingest_pb2.IngestStatus:
        return ingest_pb2.IngestStatus(
            ingest_id="ingest-test",
            stamp_wall_ns=time.time_ns(),
            stations=[
                ingest_pb2.StationCounters(
                    station=s, episodes_open=1, episodes_committed=int(t_s), messages_written=int(400 * t_s)
                )
                for s in self.stations
            ],
            rejected={"undecodable": 1},
            bytes_written=int(1e6 * t_s),
        )

    def _run(self) -> None:
        t0 = time.monotonic()
        wall0_ns = time.time_ns()
        seq = {(s, stream): 0 for s in self.stations for stream in STREAMS}
        next_due = dict.fromkeys(self.rates_hz, 0.0)
        next_status = 0.0
        subtasks = ("EpisodeEvent.start", "EpisodeEvent.subtask")
        event_every_s, next_event, event_index = 1.0, 0.0, 0
        while not self._stop.is_set():
            t = time.monotonic() - t0
            for stream, rate in self.rates_hz.items():
                if t < next_due[stream] or not self._streaming.is_set():
                    continue
                next_due[stream] += 1.0 / rate
                for s in self.stations:
                    message = stream_message(KIND[stream], s, seq[s, stream], t, wall0_ns)
                    seq[s, stream] += 1
                    self.pubs[s, stream].put(wire.encode(message))
                    self.published[stream] += 1
            if t >= next_event and self._streaming.is_set():
                next_event += event_every_s
                kind = subtasks[min(event_index, 1)].split(".")[1]
                event_index += 1
                for s in self.stations:
                    event = self._event(s, seq[s, "events"], t, wall0_ns, kind)
                    seq[s, "events"] += 1
                    self.pubs[s, "events"].put(wire.encode(event))
                    self.published["events"] += 1
            if t >= next_status and self._streaming.is_set():
                next_status += 1.0
                self.status_pub.put(wire.encode(self._status(t)))
            self._stop.wait(0.002)
