"""Every kind of bad input is rejected with its reason, counted, logged, and good traffic goes on.

One router and one ingest serve the whole module (stations "good" and "bad" accepted, 64 KiB payload
limit); each test sends one kind of bad input in the middle of an episode of station "good", then
checks the reason's counter (in the IngestStatus the ingest publishes), the log line, and that the good
episode commits complete.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from m2r.v1 import header_pb2, ingest_pb2, joints_pb2, stereo_pb2, wrench_pb2
from services.common import wire
from services.common.config import ZenohSettings
from services.common.session import open_session
from services.ingest.service import IngestService
from tests.conftest import RouterProcess, free_port, wait_until
from tests.ingest.conftest import FLEET, ingest_config, wait_committed
from tests.ingest.fake_master import FakeMaster, stream_message

SMALL = {"joints": 6, "wrench": 6, "gaze": 6, "stereo": 2}
LIMIT = 64 * 1024


@dataclass
class Fleet:
    home: Path
    ingest: IngestService
    good: FakeMaster
    bad: FakeMaster
    latest_status: Callable[[], ingest_pb2.IngestStatus | None]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    router = RouterProcess(f"tcp/127.0.0.1:{free_port()}")
    home = tmp_path_factory.mktemp("home")
    cfg = ingest_config(router.endpoint, stations=["good", "bad"], max_payload_bytes=LIMIT)
    ingest = IngestService(cfg, home=home)
    ingest.start()
    good, bad = FakeMaster(router.endpoint, "good", FLEET), FakeMaster(router.endpoint, "bad", FLEET)
    watcher = open_session(ZenohSettings(connect=[router.endpoint]))
    latest: list[ingest_pb2.IngestStatus] = []
    lock = threading.Lock()

    def on_status(sample: zenoh.Sample) -> None:
        with lock:
            latest[:] = [wire.decode(ingest_pb2.IngestStatus, sample.payload.to_bytes())]

    subscriber = watcher.declare_subscriber(ingest.keys.ingest_status(), on_status)
    try:
        good.wait_for_subscriber()
        bad.wait_for_subscriber()
        yield Fleet(home, ingest, good, bad, lambda: latest[0] if latest else None)
    finally:
        subscriber.undeclare()
        watcher.close()
        good.close()
        bad.close()
        ingest.stop()
        assert router.stop() == 0


def header(station: str, stream: str, seq: int = 0, *, uid: str = "ab" * 16, wall_ns: int | None = None):
    return header_pb2.Header(
        station=station, episode_uid=uid, stream=wire.STREAM_ENUM[stream], seq=seq,
        capture_mono_ns=1, capture_wall_ns=time.time_ns() if wall_ns is None else wall_ns,
    )  # fmt: skip


def encoding_of(message_type) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(wire.schema_name(message_type))


def put(
    fleet: Fleet, station: str, stream: str, payload: bytes, encoding: zenoh.Encoding | None = None
) -> None:
    key = f"m2r/{FLEET}/master/{station}/{stream}"
    message_type = wire.STREAM_MESSAGES.get(stream, joints_pb2.JointState)
    fleet.bad.session.put(key, payload, encoding=encoding or encoding_of(message_type))


def rejected(fleet: Fleet, reason: str) -> int:
    return fleet.ingest.counters.snapshot().rejected[reason]


def check(fleet: Fleet, caplog, reason: str, send: Callable[[], None], n: int = 1) -> None:
    """Send bad input mid-episode of station "good"; the reason counts n more and the episode commits."""
    before = rejected(fleet, reason)
    caplog.set_level("WARNING", logger="m2r.ingest")
    episode = fleet.good.new_episode(SMALL)
    fleet.good.publish(episode, upto=len(episode.order) // 2)
    send()
    fleet.good.publish(episode)
    fleet.good.end(episode)
    assert wait_until(lambda: rejected(fleet, reason) >= before + n, timeout_s=10), rejected(fleet, reason)
    assert fleet.good.wait_acked([episode.uid])
    record = wait_committed(fleet.home, [episode.uid])[episode.uid]
    assert record.status == "committed" and record.lost == 0
    assert record.messages == sum(len(v) for v in episode.expected().values())
    assert rejected(fleet, reason) == before + n
    assert wait_until(lambda: (s := fleet.latest_status()) is not None and s.rejected[reason] == before + n)
    assert any(f"rejected [{reason}]" in r.getMessage() for r in caplog.records), [
        r.getMessage() for r in caplog.records
    ]
    assert fleet.ingest.counters.snapshot().stations["good"].rejected == {}


def test_unknown_stream(fleet: Fleet, caplog) -> None:
    check(fleet, caplog, "unknown_stream", lambda: put(fleet, "bad", "telemetry", b"\x08\x01"))


def test_unknown_station(fleet: Fleet, caplog) -> None:
    payload = joints_pb2.JointState(header=header("intruder", "joints")).SerializeToString()
    check(fleet, caplog, "unknown_station", lambda: put(fleet, "intruder", "joints", payload))


def test_oversized(fleet: Fleet, caplog) -> None:
    frame = stream_message("stereo", header("bad", "stereo"), 0)
    frame.left.jpeg = b"\xff\xd8" + bytes(LIMIT) + b"\xff\xd9"
    check(fleet, caplog, "oversized", lambda: put(fleet, "bad", "stereo", frame.SerializeToString()))


def test_undecodable(fleet: Fleet, caplog) -> None:
    check(
        fleet, caplog, "undecodable", lambda: put(fleet, "bad", "joints", b"\x0a\xff\xff\xff\xff\x0f garbage")
    )


def test_wrong_schema(fleet: Fleet, caplog) -> None:
    wrench = wrench_pb2.Wrench(header=header("bad", "joints")).SerializeToString()

    def send() -> None:
        put(fleet, "bad", "joints", wrench, encoding_of(wrench_pb2.Wrench))  # another message's schema
        put(fleet, "bad", "joints", wrench, zenoh.Encoding.ZENOH_BYTES)  # no schema at all

    check(fleet, caplog, "wrong_schema", send, n=2)


def test_header_mismatch(fleet: Fleet, caplog) -> None:
    other_station = joints_pb2.JointState(header=header("good", "joints")).SerializeToString()
    other_stream = stereo_pb2.StereoFrame(header=header("bad", "wrench")).SerializeToString()
    no_header = joints_pb2.JointState().SerializeToString()

    def send() -> None:
        put(fleet, "bad", "joints", other_station)  # claims to be station "good"
        put(fleet, "bad", "stereo", other_stream)  # a stereo frame that says it is wrench
        put(fleet, "bad", "joints", no_header)

    check(fleet, caplog, "header_mismatch", send, n=3)


def test_future_timestamp(fleet: Fleet, caplog) -> None:
    ahead = header("bad", "wrench", wall_ns=time.time_ns() + 60 * 10**9)
    payload = wrench_pb2.Wrench(header=ahead).SerializeToString()
    check(fleet, caplog, "future_timestamp", lambda: put(fleet, "bad", "wrench", payload))


def test_seq_backwards_is_rejected_live_then_fetched_from_the_spool(fleet: Fleet, caplog) -> None:
    bad = fleet.bad
    episode = bad.new_episode(SMALL)
    late = next(p for s, seq, p in episode.order if s == "joints" and seq == 2)

    def send() -> None:
        bad.publish(episode, skip={"joints": {2}})  # 0, 1, 3, 4, 5 live ...
        bad.publishers["joints"].put(late)  # ... then 2, below the highest seen
        bad.end(episode)

    check(fleet, caplog, "seq_backwards", send)
    assert bad.wait_acked([episode.uid])
    record = wait_committed(fleet.home, [episode.uid])[episode.uid]
    assert record.status == "committed" and record.lost == 0 and record.gaps_requested == 1
    assert record.streams["joints"].messages == SMALL["joints"]
    assert fleet.ingest.counters.snapshot().stations["bad"].rejected["seq_backwards"] >= 1
