"""A test-side master station that follows docs/delivery.md, with knobs to misbehave.

It publishes episodes (start, subtasks, real protobuf messages on every stream, end) on the demo keys,
keeps every captured message in memory as its spool, answers resend queries from it, re-puts the end
(or abort) event until the ingest acks, records the Acks, and holds a liveliness token. Tests can skip
seqs live (gaps), publish some twice (duplicates), stop half-way (crashes) or abort.
"""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np
import simplejpeg
import zenoh

from m2r.v1 import (
    delivery_pb2,
    events_pb2,
    gaze_pb2,
    geometry_pb2,
    header_pb2,
    joints_pb2,
    stereo_pb2,
    wrench_pb2,
)
from services.common import wire
from services.common.config import ZenohSettings
from services.common.keys import STREAMS, FleetKeys
from services.common.session import demo_publisher, open_session
from tests.conftest import wait_until

S = header_pb2.Stream
DEFAULT_COUNTS = {"joints": 20, "wrench": 40, "gaze": 24, "stereo": 4}
_JPEG: dict[int, bytes] = {}


def jpeg(seed: int) -> bytes:
    """A real baseline JPEG (simplejpeg), 32x32, different per seed."""
    if seed not in _JPEG:
        pixels = np.random.default_rng(seed).integers(0, 255, (32, 32, 3), dtype=np.uint8)
        _JPEG[seed] = simplejpeg.encode_jpeg(pixels, quality=80)
    return _JPEG[seed]


def _pose(x: float) -> geometry_pb2.Pose:
    return geometry_pb2.Pose(position_m=geometry_pb2.Vector3(x=x, y=0.1, z=0.2), qw=1.0)


def _camera(eye: str, seed: int) -> stereo_pb2.CameraImage:
    return stereo_pb2.CameraImage(
        jpeg=jpeg(seed), width_px=32, height_px=32, frame_id=f"head_{eye}_optical",
        crop_centre_px=geometry_pb2.PixelPoint(x_px=678.0 if eye == "left" else 756.0, y_px=428.0),
    )  # fmt: skip


def varint(n: int) -> bytes:
    """n as a protobuf varint, for wire bytes a serializer would not write."""
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


def stream_message(stream: str, header: header_pb2.Header, i: int):
    """A populated message of `stream` with `header`; `i` varies the values."""
    if stream == "joints":
        arm = joints_pb2.ArmJoints(
            encoder_rad=[0.01 * i + k for k in range(6)], gripper_m=0.04, fk_tip=_pose(i)
        )
        return joints_pb2.JointState(header=header, left=arm, right=arm)
    if stream == "wrench":
        arm = wrench_pb2.ArmWrench(force_n=geometry_pb2.Vector3(x=i, y=1.0, z=-9.8))
        return wrench_pb2.Wrench(header=header, left=arm, right=arm)
    if stream == "gaze":
        return gaze_pb2.Gaze(
            header=header, left_px=geometry_pb2.PixelPoint(x_px=i, y_px=5.0),
            right_px=geometry_pb2.PixelPoint(x_px=i, y_px=6.0), valid=True, confidence=0.9,
        )  # fmt: skip
    if stream == "stereo":
        return stereo_pb2.StereoFrame(header=header, left=_camera("left", i), right=_camera("right", i + 1))
    raise ValueError(stream)


@dataclass
class FakeEpisode:
    """An episode's messages in capture order; `captured` of them are in the spool so far."""

    station: str
    uid: str
    order: list[tuple[str, int, bytes]]  # (stream, seq, payload) in capture order, events included
    captured: int = 0
    ending: bytes = b""  # the end or abort event, once published
    ending_seq: int = -1
    published: dict[str, list[int]] = field(default_factory=lambda: {s: [] for s in STREAMS})

    def spool(self) -> dict[str, dict[int, bytes]]:
        out: dict[str, dict[int, bytes]] = {s: {} for s in STREAMS}
        for stream, seq, payload in self.order[: self.captured]:
            out[stream][seq] = payload
        if self.ending:
            out["events"][self.ending_seq] = self.ending
        return out

    def expected(self) -> dict[str, list[int]]:
        """stream → seqs the ingest must end up with (everything captured, plus the ending event)."""
        return {s: sorted(seqs) for s, seqs in self.spool().items()}

    def payloads(self) -> dict[str, dict[int, bytes]]:
        return self.spool()


def build_episode(
    station: str, counts: dict[str, int] | None = None, *, bottle: str = "A", seed: int = 0, subtasks: int = 3
) -> FakeEpisode:
    """An episode's messages in capture order: start, subtask boundaries, every stream's messages."""
    counts = {**DEFAULT_COUNTS, **(counts or {})}
    uid = uuid.uuid4().hex
    order: list[tuple[str, int, bytes]] = []
    base_ns = time.time_ns()
    seqs = dict.fromkeys(STREAMS, 0)

    def header(stream: str, t: float) -> header_pb2.Header:
        seq = seqs[stream]
        seqs[stream] += 1
        return header_pb2.Header(
            station=station, episode_uid=uid, stream=wire.STREAM_ENUM[stream], seq=seq,
            capture_mono_ns=int(t * 1e9), capture_wall_ns=base_ns + int(t * 1e9),
        )  # fmt: skip

    rates = [events_pb2.StreamRate(stream=wire.STREAM_ENUM[s], rate_hz=float(n)) for s, n in counts.items()]
    start = events_pb2.EpisodeEvent(
        header=header("events", 0.0),
        start=events_pb2.EpisodeStart(task="bottle-cap", bottle=bottle, rig="sim", rates=rates, seed=seed),
    )
    order.append(("events", 0, start.SerializeToString()))
    timeline = sorted((i / n, stream, i) for stream, n in counts.items() for i in range(n))  # one "second"
    boundaries = [(k / max(subtasks, 1), k) for k in range(subtasks)]
    for t, stream, i in timeline:
        while boundaries and boundaries[0][0] <= t:
            _, k = boundaries.pop(0)
            event = events_pb2.EpisodeEvent(
                header=header("events", t), subtask=events_pb2.SubtaskBoundary(subtask=k + 1)
            )
            order.append(("events", event.header.seq, event.SerializeToString()))
        message = stream_message(stream, header(stream, t), i)
        order.append((stream, message.header.seq, message.SerializeToString()))
    return FakeEpisode(station, uid, order)


class FakeMaster:
    """One station. Use as a context manager; `publish_episode` covers the usual case."""

    def __init__(
        self, endpoint: str, station: str, fleet: str = "test", *, end_repeat_s: float = 0.3
    ) -> None:
        self.station = station
        self.keys = FleetKeys(fleet)
        self.end_repeat_s = end_repeat_s
        self.session = open_session(ZenohSettings(connect=[endpoint]))
        self.episodes: dict[str, FakeEpisode] = {}
        self.acks: dict[str, delivery_pb2.Ack] = {}
        self.resend_requests: list[delivery_pb2.ResendRequest] = []
        self.serve_spool = True
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.publishers = {
            s: demo_publisher(self.session, self.keys.master_stream(station, s), wire.schema_name(m))
            for s, m in wire.STREAM_MESSAGES.items()
        }
        self._queryable = self.session.declare_queryable(self.keys.spool_queryable(station), self._on_query)
        self._ack_sub = self.session.declare_subscriber(self.keys.ack(station), self._on_ack)
        self._token = self.session.liveliness().declare_token(self.keys.alive("master", station))
        self._repeater = threading.Thread(target=self._repeat_endings, daemon=True)
        self._repeater.start()

    # -- context --------------------------------------------------------------------------------------
    def __enter__(self) -> FakeMaster:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def close(self) -> None:
        """Like a master process dying: token, spool queryable and session all go."""
        self._stop.set()
        self._repeater.join(timeout=5)
        if not self.session.is_closed():
            self.session.close()

    def wait_for_subscriber(self, timeout_s: float = 10.0) -> None:
        """Until every demo publisher matches a subscriber (the ingest's declaration reached us)."""
        ok = wait_until(lambda: all(p.matching_status for p in self.publishers.values()), timeout_s)
        assert ok, "no subscriber matched the fake master's publishers"
        # Measured with zenoh 1.10.2: a publisher declared before the subscriber reports matching a few
        # ms before puts reach it (a put right away is lost ~half the time; 10 ms later, never). The
        # protocol recovers such losses from the spool, but these tests want the live path exercised.
        time.sleep(0.1)

    # -- episodes -------------------------------------------------------------------------------------
    def new_episode(
        self, counts: dict[str, int] | None = None, *, bottle: str = "A", seed: int = 0, subtasks: int = 3
    ) -> FakeEpisode:
        """Build an episode's messages (not yet captured or published), interleaved in capture order."""
        episode = build_episode(self.station, counts, bottle=bottle, seed=seed, subtasks=subtasks)
        with self._lock:
            self.episodes[episode.uid] = episode
        return episode

    def publish(self, episode: FakeEpisode, upto: int | None = None, *, skip=None, duplicate=None) -> None:
        """Capture (spool) and publish messages up to index `upto` of the episode's order.

        skip: {stream: seqs} not published live (they stay in the spool); duplicate: {stream: seqs}
        published a second time right after the first.
        """
        skip, duplicate = skip or {}, duplicate or {}
        upto = len(episode.order) if upto is None else upto
        for stream, seq, payload in episode.order[episode.captured : upto]:
            episode.captured += 1  # spooled first, then published
            if seq in skip.get(stream, ()):
                continue
            self.publishers[stream].put(payload)
            episode.published[stream].append(seq)
            if seq in duplicate.get(stream, ()):
                self.publishers[stream].put(payload)

    def end(self, episode: FakeEpisode, *, abort: str = "") -> None:
        """Publish the end event (or an abort with `abort` as reason) for what was captured."""
        spool = episode.spool()
        seq = max(spool["events"]) + 1 if spool["events"] else 0
        h = header_pb2.Header(
            station=self.station, episode_uid=episode.uid, stream=S.STREAM_EVENTS, seq=seq,
            capture_mono_ns=0, capture_wall_ns=time.time_ns(),
        )  # fmt: skip
        if abort:
            event = events_pb2.EpisodeEvent(header=h, abort=events_pb2.EpisodeAbort(reason=abort))
        else:
            streams = []
            for s in STREAMS:
                n = len(spool[s]) + (1 if s == "events" else 0)
                last = (seq if s == "events" else max(spool[s])) if n else 0
                streams.append(events_pb2.StreamCount(stream=wire.STREAM_ENUM[s], last_seq=last, count=n))
            event = events_pb2.EpisodeEvent(
                header=h, end=events_pb2.EpisodeEnd(streams=streams, task_success=True)
            )
        with self._lock:
            episode.ending, episode.ending_seq = event.SerializeToString(), seq
        self.publishers["events"].put(episode.ending)
        episode.published["events"].append(seq)

    def publish_episode(self, counts=None, *, skip=None, duplicate=None, **labels) -> FakeEpisode:
        episode = self.new_episode(counts, **labels)
        self.publish(episode, skip=skip, duplicate=duplicate)
        self.end(episode)
        return episode

    # -- acks and resends -----------------------------------------------------------------------------
    def wait_acked(self, uids, timeout_s: float = 20.0) -> bool:
        return wait_until(lambda: all(u in self.acks for u in uids), timeout_s, interval_s=0.05)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        ack = wire.decode(delivery_pb2.Ack, sample.payload.to_bytes())
        with self._lock:
            self.acks[ack.episode_uid] = ack

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            if not self.serve_spool or query.payload is None:
                return
            request = wire.decode(delivery_pb2.ResendRequest, query.payload.to_bytes())
            with self._lock:
                self.resend_requests.append(request)
                episode = self.episodes.get(request.episode_uid)
                spool = episode.spool() if episode is not None else None
            if spool is None or request.episode_uid in self.acks:
                return
            stream = wire.STREAM_NAME[request.stream]
            schema = wire.schema_name(wire.STREAM_MESSAGES[stream])
            for r in request.ranges:
                for seq in sorted(s for s in spool[stream] if r.first <= s <= r.last):
                    query.reply(
                        query.key_expr, spool[stream][seq],
                        encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(schema),
                    )  # fmt: skip

    def _repeat_endings(self) -> None:
        while not self._stop.wait(self.end_repeat_s):
            with self._lock:
                pending = [e.ending for u, e in self.episodes.items() if e.ending and u not in self.acks]
            for payload in pending:
                if self.session.is_closed():
                    return
                try:
                    self.publishers["events"].put(payload)
                except zenoh.ZError:
                    return
