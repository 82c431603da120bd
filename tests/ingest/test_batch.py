"""Live samples in batches: the hot path stores what the reference path would, and nothing else.

Ingestor.handle_samples checks the common case inline and hands every other sample to `_on_live`, the
rule-by-rule reference. These tests feed batches mixing good samples with every kind of bad one, and
random orders with duplicates, gaps and repeats, and compare with the reference path sample by sample.
Each runs on both forms of the batch loop: batch.py's and its compiled twin (batch_compiled.pyx).
"""

from __future__ import annotations

import random
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest
import zenoh

from m2r.v1 import delivery_pb2, header_pb2, joints_pb2, stereo_pb2, wrench_pb2
from services.common import wire
from services.common.errors import WireError
from services.ingest import batch_compiled
from services.ingest.batch import BatchPath, drain_reference
from services.ingest.catalog import Catalog
from services.ingest.counters import Counters
from services.ingest.inbox import Inbox
from services.ingest.ingestor import Ingestor
from services.ingest.items import QueryDone, Reply
from services.ingest.service import BATCH_MAX_SAMPLES
from services.ingest.settings import IngestSettings
from services.ingest.shard_reader import read_shard, salvage_chunks
from services.ingest.validate import Limits, validate_live
from tests.conftest import wait_until
from tests.ingest.conftest import FLEET, running_ingest, wait_committed
from tests.ingest.fake_master import FakeEpisode, FakeMaster, build_episode, stream_message, varint
from tests.ingest.test_ingestor import FakeNetwork, _end_payload

SMALL = {"joints": 6, "wrench": 12, "gaze": 6, "stereo": 2}


def enc(stream: str) -> str:
    return f"application/protobuf;{wire.schema_name(wire.STREAM_MESSAGES[stream])}"


def key(station: str, stream: str) -> str:
    return f"m2r/{FLEET}/master/{station}/{stream}"


def samples_of(episode: FakeEpisode, order=None) -> list[tuple[str, str, bytes]]:
    return [(key(episode.station, s), enc(s), p) for s, _, p in (order or episode.order)]


LOOPS = {
    "compiled": getattr(batch_compiled, "handle_samples", None),
    "python": BatchPath.handle_samples_reference,
}


def built(name: str):
    """One form of the batch loop; the compiled one must be there (`make setup` builds it)."""
    fn = LOOPS[name]
    assert fn is not None, "services/ingest/batch_compiled.pyx is not built: `make setup` builds it"
    return fn


@pytest.fixture(params=list(LOOPS))
def loop(request):
    return built(request.param)


def test_the_ingest_runs_the_compiled_loop_and_the_python_one_where_it_is_not_built() -> None:
    assert BatchPath.compiled and BatchPath.handle_samples is batch_compiled.handle_samples
    not_built = (  # an import of the extension that fails, as on a machine with no C compiler
        "import sys; sys.modules['services.ingest.batch_compiled'] = None\n"
        "from services.ingest import batch\n"
        "assert not batch.BatchPath.compiled and batch.drain is batch.drain_reference\n"
        "assert batch.BatchPath.handle_samples is batch.BatchPath.handle_samples_reference\n"
    )
    subprocess.run([sys.executable, "-c", not_built], check=True, timeout=60)


@pytest.mark.parametrize(
    "drain", [getattr(batch_compiled, "drain", None), drain_reference], ids=["compiled", "python"]
)
def test_a_drain_takes_what_the_channel_holds_up_to_its_limits(drain) -> None:
    assert drain is not None, "services/ingest/batch_compiled.pyx is not built"
    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", "[]")  # one session, nothing bound: its own puts come back
    session = zenoh.open(config)
    try:
        subscriber = session.declare_subscriber(f"m2r/{FLEET}/master/*/*", zenoh.handlers.FifoChannel(256))
        sent = [
            (key(f"st-{i % 3}", "joints"), enc("joints") if i % 2 else "zenoh/bytes", bytes([i]) * (i * 7))
            for i in range(40)
        ]
        for k, e, p in sent:
            session.put(k, p, encoding=e)
        # a session delivers its own puts to its own subscribers within put(): all 40 are queued
        got = []
        first, nbytes, full = drain(subscriber.try_recv, 10, 1 << 20)  # cut by the count
        assert (len(first), nbytes, full) == (10, sum(len(p) for *_, p in sent[:10]), True)
        got += first
        # cut by the bytes: the sample that passes them is in
        second, nbytes, full = drain(subscriber.try_recv, 100, 300)
        assert full and nbytes >= 300 and nbytes - len(second[-1][2]) < 300
        got += second
        rest, _, full = drain(subscriber.try_recv, 100, 1 << 20)  # the rest: the channel ran dry
        assert not full
        got += rest
        assert [(k, str(e), p) for k, e, p in got] == sent
        assert all(isinstance(e, zenoh.Encoding) for _, e, _ in got)  # as received: a string only if needed
        assert drain(subscriber.try_recv, 100, 1 << 20) == ([], 0, False)
    finally:
        session.close()


def make(home: Path, loop=None, **settings) -> tuple[Ingestor, FakeNetwork]:
    net = FakeNetwork()
    ingestor = Ingestor(
        IngestSettings(**{"chunk_bytes": 4096, "max_payload_bytes": 64 * 1024, **settings}),
        FLEET, home, net, Counters(), ingest_id="test",
    )  # fmt: skip
    if loop is not None:
        ingestor.handle_samples = types.MethodType(loop, ingestor)
    ingestor.start()
    return ingestor, net


def header(station="st-1", stream="joints", seq=0, uid="ab" * 16, wall_ns=None) -> header_pb2.Header:
    return header_pb2.Header(
        station=station, episode_uid=uid, stream=wire.STREAM_ENUM[stream], seq=seq, capture_mono_ns=1,
        capture_wall_ns=time.time_ns() if wall_ns is None else wall_ns,
    )  # fmt: skip


# the service hands the samples' zenoh.Encoding objects over as received; strings are taken too
@pytest.mark.parametrize("encoding_as", [str, zenoh.Encoding])
def test_bad_samples_in_a_batch_are_counted_by_reason_and_the_rest_is_stored(
    tmp_path: Path, encoding_as, loop
) -> None:
    ingestor, net = make(tmp_path, loop, stations=["st-1", "st-2"])
    episode = build_episode("st-1", SMALL)
    episode.captured = len(episode.order)
    uid = episode.uid
    good = samples_of(episode)
    late_joints = next(i for i, (s, seq, _) in enumerate(episode.order) if s == "joints" and seq == 2)
    held_back = good.pop(late_joints)  # joints seq 2 comes after seq 3 below: seq_backwards, then resent
    no_header = joints_pb2.JointState().SerializeToString()
    ahead = header(stream="wrench", uid=uid, seq=97, wall_ns=time.time_ns() + 60 * 10**9)
    big = stream_message("wrench", header(stream="wrench", uid=uid), 0)
    big.left.force_n.x = 1.0
    oversized = big.SerializeToString() + b"\x00" * (65 * 1024)  # field 0 padding: never parsed, too big
    bad = [
        (key("st-1", "telemetry"), enc("joints"), b"\x08\x01", "unknown_stream"),
        ("m2r/other/master/st-1/joints", enc("joints"), b"\x08\x01", "unknown_stream"),
        (key("st-3", "joints"), enc("joints"), b"\x08\x01", "unknown_station"),
        (key("st-1", "wrench"), enc("wrench"), oversized, "oversized"),
        (key("st-1", "joints"), enc("joints"), b"\x0a\xff\xff\xff\xff\x0f garbage", "undecodable"),
        (key("st-1", "joints"), enc("wrench"), good[5][2], "wrong_schema"),
        (key("st-1", "joints"), "zenoh/bytes", good[5][2], "wrong_schema"),
        (key("st-2", "joints"), enc("joints"),
         joints_pb2.JointState(header=header(station="st-1", uid=uid, seq=99)).SerializeToString(),
         "header_mismatch"),
        (key("st-1", "joints"), enc("joints"),
         wrench_pb2.Wrench(header=header(stream="wrench", uid=uid, seq=98)).SerializeToString(),
         "header_mismatch"),
        (key("st-1", "joints"), enc("joints"), no_header, "header_mismatch"),
        (key("st-1", "stereo"), enc("stereo"), b"", "header_mismatch"),  # an empty StereoFrame: no header
        (key("st-1", "stereo"), enc("stereo"),
         stereo_pb2.StereoFrame(header=header(stream="wrench", uid=uid, seq=96)).SerializeToString(),
         "header_mismatch"),
        (key("st-1", "stereo"), enc("stereo"), b"\x0a\x02\x0a", "undecodable"),
        (key("st-1", "wrench"), enc("wrench"), wrench_pb2.Wrench(header=ahead).SerializeToString(),
         "future_timestamp"),
    ]  # fmt: skip
    rng = random.Random(1)
    batch = list(good)
    for sample in bad:  # spread through the batch, after the episode has opened
        batch.insert(rng.randrange(5, len(batch)), sample[:3])
    batch.insert(len(batch) // 2, good[10])  # a duplicate
    joints3_payload = next(p for s, seq, p in episode.order if s == "joints" and seq == 3)
    joints3 = next(i for i, s in enumerate(batch) if s[2] == joints3_payload)
    batch.insert(joints3 + 1, held_back)  # seq 2 live after 3
    end = (key("st-1", "events"), enc("events"), _end_payload(episode))
    ingestor.handle_samples([(k, encoding_as(e), p) for k, e, p in [*batch, end]])

    snap = ingestor.counters.snapshot()
    expected = {}
    for *_, reason in bad:
        expected[reason] = expected.get(reason, 0) + 1
    expected["seq_backwards"] = 1
    assert dict(snap.rejected) == expected
    assert snap.stations["st-1"].duplicates_dropped == 1
    assert snap.stations["st-1"].rejected == {
        "oversized": 1, "undecodable": 2, "wrong_schema": 2, "header_mismatch": 4, "future_timestamp": 1,
        "seq_backwards": 1,
    }  # fmt: skip
    assert snap.stations["st-2"].rejected == {"header_mismatch": 1}  # named by its key
    # every key of a configured station's stream declared once, in arrival order; no other key
    configured = {*(key("st-1", s) for s in [*SMALL, "events"]), key("st-2", "joints")}
    assert net.declared == [k for k in dict.fromkeys(k for k, *_ in [*batch, end]) if k in configured]
    assert set(net.declared) == configured
    assert not net.acks  # joints seq 2 is missing: asked from the spool
    ingestor.tick()
    [(_, quid, stream, request, query_id)] = net.queries
    assert (stream, [(r.first, r.last) for r in request.ranges]) == ("joints", [(2, 2)])
    ingestor.handle(Reply("st-1", quid, "joints", query_id, enc("joints"), held_back[2]))
    ingestor.handle(QueryDone("st-1", quid, "joints", query_id))
    assert [a.status for a in net.acks] == [delivery_pb2.EpisodeStatus.EPISODE_STATUS_COMMITTED]
    with Catalog.open_readonly(tmp_path) as catalog:
        record = catalog.get(uid)
    assert record.lost == 0 and record.duplicates_dropped == 1 and record.gaps_requested == 1
    assert record.messages == len(episode.order) + 1  # the end event included
    contents = read_shard(tmp_path / record.path)
    spool = episode.spool()
    for stream, items in contents.messages.items():
        if stream != "events":
            assert dict(items) == spool[stream], stream
    assert ingestor.counters.snapshot().stations["st-1"].messages_written == record.messages
    ingestor.shutdown()


def _shuffled(episode: FakeEpisode, rng: random.Random) -> list[tuple[str, int, bytes]]:
    """The episode with local reorderings, duplicates and drops, like a lossy, reordering network."""
    order = list(episode.order)
    out = []
    for item in order:
        r = rng.random()
        if r < 0.05:
            continue  # lost live: fetched from the spool after the end, or counted lost
        out.append(item)
        if r < 0.10:
            out.append(item)  # duplicated
    for _ in range(len(out) // 20):  # a few swaps of neighbours (seq_backwards for the later one)
        i = rng.randrange(1, len(out) - 1)
        out[i], out[i + 1] = out[i + 1], out[i]
    return out


@pytest.mark.parametrize("seed", range(6))
def test_the_hot_path_agrees_with_the_reference_path(tmp_path: Path, seed: int, loop) -> None:
    rng = random.Random(seed)
    episodes = [
        build_episode(f"st-{k}", {"joints": 40, "wrench": 90, "gaze": 40, "stereo": 4}) for k in (1, 2)
    ]
    streams = []
    for ep in episodes:
        ep.captured = len(ep.order)
        streams.append(_shuffled(ep, rng))
    # Interleave the stations in runs, like a burst; then both ends.
    mixed: list[tuple[str, str, bytes]] = []
    cursors = [0, 0]
    while any(c < len(s) for c, s in zip(cursors, streams, strict=True)):
        k = rng.randrange(2)
        run = streams[k][cursors[k] : cursors[k] + rng.randrange(1, 40)]
        cursors[k] += len(run)
        mixed += [(key(episodes[k].station, s), enc(s), p) for s, _, p in run]
    ends = [(key(ep.station, "events"), enc("events"), _end_payload(ep)) for ep in episodes]
    if seed % 2:
        mixed += ends  # ended: committed, or waiting for its gaps

    fast, fast_net = make(tmp_path / "fast", loop)
    ref, ref_net = make(tmp_path / "ref")
    slow = []
    fast._on_live = lambda *sample: (slow.append(sample), Ingestor._on_live(fast, *sample))
    i = 0
    while i < len(mixed):
        n = rng.randrange(1, 300)
        fast.handle_samples(mixed[i : i + n])
        i += n
    assert 0 < len(slow) < len(mixed) // 3  # both paths taken, most samples inline
    for sample in mixed:
        ref._on_live(*sample)  # the reference path, one sample at a time

    a, b = fast.counters.snapshot(), ref.counters.snapshot()
    assert a.stations == b.stations and a.rejected == b.rejected and a.events == b.events
    assert a.bytes_written == b.bytes_written
    assert [q[2:] for q in fast_net.queries] == [q[2:] for q in ref_net.queries]
    assert [(x.episode_uid, x.status) for x in fast_net.acks] == [
        (x.episode_uid, x.status) for x in ref_net.acks
    ]
    assert fast.open_episodes.keys() == ref.open_episodes.keys()
    for uid, ep in fast.open_episodes.items():
        other = ref.open_episodes[uid]
        for s in ep.streams:
            x, y = ep.streams[s], other.streams[s]
            assert (x.below, x.above, x.max_seen) == (y.below, y.above, y.max_seen), s
        assert (ep.first_wall_ns, ep.last_wall_ns, ep.first_mono_ns, ep.last_mono_ns) == (
            other.first_wall_ns, other.last_wall_ns, other.first_mono_ns, other.last_mono_ns,
        )  # fmt: skip
        assert ep.bytes_payload == other.bytes_payload and ep.duplicates == other.duplicates
    fast.shutdown()
    ref.shutdown()
    for shard in sorted((tmp_path / "fast" / "shards").glob("*/*.mcap*")):
        twin = tmp_path / "ref" / shard.relative_to(tmp_path / "fast")
        got = sorted((s, m.sequence, m.log_time, m.data) for s, m in salvage_chunks(shard).messages)
        want = sorted((s, m.sequence, m.log_time, m.data) for s, m in salvage_chunks(twin).messages)
        assert got == want, shard.name


def test_the_service_drains_a_burst_in_batches_with_bad_samples_inside(router, home: Path) -> None:
    with running_ingest(router.endpoint, home) as ingest, FakeMaster(router.endpoint, "station-1") as master:
        master.wait_for_subscriber()
        episode = master.new_episode({"joints": 500, "wrench": 2500, "gaze": 600, "stereo": 10})
        bad = joints_pb2.JointState(header=header(station="station-1", uid=episode.uid, seq=10**6))
        master.publish(episode, upto=len(episode.order) // 3)
        for _ in range(3):
            master.publishers["joints"].put(b"\x0a\xff\xff\xff\xff\x0f garbage")  # undecodable
            master.publishers["joints"].put(bad.SerializeToString()[:-2])  # truncated: undecodable
        master.publish(episode)
        master.end(episode)
        assert master.wait_acked([episode.uid], timeout_s=30)
        record = wait_committed(home, [episode.uid])[episode.uid]
        assert wait_until(lambda: ingest.counters.snapshot().rejected["undecodable"] == 6)
        declared = dict(ingest._ingestor.transport.declared)
    # the station's keys were declared to Zenoh (routed by id from then on) and the samples kept coming
    assert {k: str(v) for k, v in declared.items()} == {
        key("station-1", s): key("station-1", s) for s in ("joints", "wrench", "gaze", "stereo", "events")
    }
    assert record.status == "committed" and record.lost == 0 and record.duplicates_dropped == 0
    assert record.messages == len(episode.order) + 1
    assert ingest.batches >= 1 and 1 < ingest.batch_max_samples <= BATCH_MAX_SAMPLES
    assert dict(ingest.counters.snapshot().rejected) == {"undecodable": 6}


def test_data_streams_are_decoded_as_far_as_their_header_and_top_level_framing() -> None:
    limits = Limits(max_payload_bytes=1 << 16, future_tolerance_ns=5 * 10**9)
    good = stream_message("joints", header(), 1)
    payload = good.SerializeToString()
    now = time.time_ns()
    accepted = validate_live(key("st-1", "joints"), enc("joints"), payload, now, FLEET, limits)
    assert accepted.payload is payload and accepted.seq == 0
    assert accepted.message.header.SerializeToString() == good.header.SerializeToString()
    # A nested field the ingest never reads is stored as received, even when its contents are not a
    # message (field 2 `left`, length 3, three bytes that do not parse as ArmJoints) ...
    odd = header().SerializeToString()
    odd = b"\x0a" + bytes([len(odd)]) + odd + b"\x12\x03\xff\xff\xff"
    assert validate_live(key("st-1", "joints"), enc("joints"), odd, now, FLEET, limits).seq == 0
    # ... but a broken top-level field is undecodable, and stereo frames are decoded whole.
    for broken in (payload[:-3], odd[:-1], payload + b"\x12\x7f"):
        with pytest.raises(WireError) as info:
            validate_live(key("st-1", "joints"), enc("joints"), broken, now, FLEET, limits)
        assert info.value.reason == "undecodable"
    frame = stream_message("stereo", header(stream="stereo"), 1).SerializeToString()
    assert validate_live(key("st-1", "stereo"), enc("stereo"), frame, now, FLEET, limits).message.left.jpeg
    odd_frame = header(stream="stereo").SerializeToString()
    odd_frame = b"\x0a" + bytes([len(odd_frame)]) + odd_frame + b"\x12\x03\xff\xff\xff"
    with pytest.raises(WireError) as info:
        validate_live(key("st-1", "stereo"), enc("stereo"), odd_frame, now, FLEET, limits)
    assert info.value.reason == "undecodable"


def test_the_inbox_hands_over_everything_queued_at_once() -> None:
    inbox = Inbox(max_bytes=1 << 20)
    inbox.put("a", 10)
    inbox.put_control("b")
    assert inbox.drain() == ["a", "b"] and inbox.drain() == [] and inbox.queued_bytes == 0
    t0 = time.monotonic()
    inbox.wait(0.05)  # nothing queued: waits the whole timeout
    assert time.monotonic() - t0 >= 0.04
    inbox.put_control("c")
    t0 = time.monotonic()
    inbox.wait(5.0)  # something queued: returns at once
    assert time.monotonic() - t0 < 1.0 and inbox.drain() == ["c"]
    inbox.close()
    inbox.wait(5.0)  # closed: never waits
    assert not inbox.put_control("d") and inbox.drain() == []


def test_both_loops_store_and_reject_edge_values_alike(tmp_path: Path) -> None:
    """Stamps at and past the tolerance's edge, seqs past 32 bits, a stream number past 32 bits, the
    latency probe's list: the compiled loop and the Python one end in the same state."""
    now = time.time_ns()
    episode = build_episode("st-1", SMALL)
    uid = episode.uid
    edge = now + 5 * 10**9  # the default future tolerance, from the frozen clock below

    def joints(seq: int, **fields) -> bytes:
        return joints_pb2.JointState(header=header(uid=uid, seq=seq, **fields)).SerializeToString()

    no_stream = header(uid=uid, seq=200, stream="joints")
    no_stream.stream = 0  # the enum's zero: not written; given below as 2^32 + joints
    head = no_stream.SerializeToString() + b"\x18" + varint(2**32 + wire.STREAM_ENUM["joints"])
    wide_stream = b"\x0a" + varint(len(head)) + head
    extra = [  # after the episode's own joints, in rising seq
        joints(100, wall_ns=edge),  # exactly at the edge: stored
        joints(101, wall_ns=edge + 1),  # past it: future_timestamp
        joints(102, wall_ns=0),  # not a stamp: header_mismatch
        joints(103, wall_ns=-5),
        wide_stream,  # seq 200: stored by the reference path (the compiled one leaves it there)
        joints(2**32 + 7),  # the record's sequence is its low 32 bits, the seq is kept whole
        joints(2**64 - 1),
    ]
    samples = samples_of(episode) + [(key("st-1", "joints"), enc("joints"), p) for p in extra]
    states = []
    for name in LOOPS:
        fn = built(name)
        ingestor, _ = make(tmp_path / name, fn)
        ingestor._wall_ns = lambda: now
        ingestor.stored_walls = walls = []
        ingestor.handle_samples([(k, zenoh.Encoding(e), p) for k, e, p in samples])
        snap = ingestor.counters.snapshot()
        seqs = ingestor.open_episodes[uid].streams["joints"]
        states.append((snap.stations, snap.rejected, seqs.below, seqs.above, seqs.max_seen, sorted(walls)))
        ingestor.shutdown()
        records = salvage_chunks(next((tmp_path / name / "shards").glob("*/*.mcap*"))).messages
        states.append(sorted((s, m.sequence, m.log_time, m.data) for s, m in records))
    compiled, compiled_records, python, python_records = states
    assert compiled == python and compiled_records == python_records
    _, rejected, _, above, max_seen, walls = compiled
    assert dict(rejected) == {"future_timestamp": 1, "header_mismatch": 2}  # the stamps 0 and -5
    assert above == {100, 200, 2**32 + 7, 2**64 - 1} and max_seen == 2**64 - 1
    assert edge in walls and not {0, -5, edge + 1} & set(walls)
    sequences = {seq for s, seq, _, _ in compiled_records if s == "joints"}
    assert {7, 2**32 - 1} <= sequences  # the records' sequences: the seqs' low 32 bits


def test_a_failed_chunk_write_drops_the_episode_unacked_alike_on_both_loops(tmp_path: Path) -> None:
    episode = build_episode("st-1", SMALL)
    samples = [(k, zenoh.Encoding(e), p) for k, e, p in samples_of(episode)]
    seen = []
    for name in LOOPS:
        loop = built(name)
        ingestor, net = make(tmp_path / name, loop, chunk_bytes=1024)
        ingestor.handle_samples(samples[:1])  # the start event: the episode opens
        dropped = ingestor._open[episode.uid]

        def full_disk(batch) -> None:
            raise OSError(28, "No space left on device")

        dropped.writer._write_chunk = dropped.writer._data.on_full = full_disk  # stereo frames', data's
        ingestor.handle_samples(samples[1:])
        snap = ingestor.counters.snapshot()
        assert snap.events["write_errors"] == 1 and not net.acks
        assert ingestor._open.get(episode.uid) is not dropped  # dropped; its later samples start anew
        seen.append((snap.stations, snap.rejected, snap.events))
        ingestor.shutdown()
    assert seen[0] == seen[1]
