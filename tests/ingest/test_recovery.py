"""Crashes and vanished masters: kill -9 mid-episode, torn partials, clean stops, abandoned and aborted."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

from m2r.v1 import delivery_pb2
from services.common import wire
from services.common.config import ZenohSettings
from services.common.keys import STREAMS, FleetKeys
from services.common.session import open_session
from services.ingest.catalog import Catalog
from services.ingest.recovery import PartialShard, recover_partial
from services.ingest.shard_reader import read_shard, salvage_chunks
from services.ingest.shard_writer import ShardWriter, partial_path
from services.ingest.validate import validate_stored
from tests.conftest import REPO, m2r_command, wait_until
from tests.ingest.conftest import FLEET, running_ingest, wait_committed
from tests.ingest.fake_master import FakeEpisode, FakeMaster, build_episode
from tests.ingest.test_delivery import assert_shard_holds_exactly

BIG = {"joints": 150, "wrench": 300, "gaze": 180, "stereo": 15}


def written(ingest, station: str = "station-1") -> int:
    counts = ingest.counters.snapshot().stations.get(station)
    return 0 if counts is None else counts.messages_written


def write_partial(home: Path, episode: FakeEpisode, upto: int, chunk_bytes: int = 4096) -> Path:
    """What a killed ingest leaves: the first `upto` messages in a `.partial`, never finished."""
    path = partial_path(home / "shards", episode.station, episode.uid)
    writer = ShardWriter(path, chunk_bytes=chunk_bytes)
    for stream, _, payload in episode.order[:upto]:
        accepted = validate_stored(episode.station, stream, episode.uid, payload)
        writer.write(stream, payload, accepted.message, accepted.seq, accepted.capture_wall_ns)
    writer.close()
    return path


def tear(path: Path, fraction: float) -> None:
    """Truncate the file at `fraction` of its size, which lands inside a chunk (checked by the caller)."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


def test_a_torn_partial_keeps_every_complete_chunk(tmp_path: Path) -> None:
    episode = build_episode("station-1", BIG)
    path = write_partial(tmp_path, episode, upto=len(episode.order))
    whole = salvage_chunks(path)
    assert whole.chunks_ok > 10 and whole.chunks_bad == 0 and not whole.finished
    tear(path, 0.6)
    torn = salvage_chunks(path)
    assert torn.error and 0 < torn.chunks_ok < whole.chunks_ok and torn.chunks_bad == 0
    kept = {(s, m.sequence) for s, m in torn.messages}
    assert 0 < len(kept) < len(whole.messages)

    episode_state, writer, report = recover_partial(
        PartialShard("station-1", episode.uid, path), chunk_bytes=4096, now_mono_s=0.0
    )
    writer.close()
    assert report.messages_kept == len(kept) and report.torn and report.duplicates == 0
    assert {(s, seq) for s in STREAMS for seq in range(episode_state.streams[s].max_seen + 1)
            if seq in episode_state.streams[s]} == kept  # fmt: skip
    assert episode_state.recovered and episode_state.bottle == "A"  # the start event was in a complete chunk
    again = salvage_chunks(path)  # the rebuilt partial holds exactly what was kept
    assert {(s, m.sequence) for s, m in again.messages} == kept and again.chunks_bad == 0
    episode.captured = len(episode.order)
    sent = episode.payloads()  # what was received, stereo frames whole: their JPEGs were kept too
    assert all(again.payload(s, m) == sent[s][m.sequence] for s, m in again.messages)
    assert not list(path.parent.glob("*.tmp"))


def test_a_torn_partial_is_completed_from_the_spool(router, home: Path) -> None:
    with FakeMaster(router.endpoint, "station-1") as master:
        episode = master.new_episode(BIG)
        master.publish(episode, upto=0)  # the master's spool has it all, the live copy went nowhere
        episode.captured = len(episode.order)
        path = write_partial(home, episode, upto=len(episode.order) // 2)
        tear(path, 0.7)
        master.end(episode)
        with running_ingest(router.endpoint, home) as ingest:
            assert master.wait_acked([episode.uid])
            record = wait_committed(home, [episode.uid])[episode.uid]
            events = ingest.counters.snapshot().events
    assert record.status == "committed" and record.lost == 0 and record.duplicates_dropped == 0
    assert 0 < record.recovered_messages < len(episode.order) // 2
    assert (
        record.gaps_requested == len(episode.order) - record.recovered_messages
    )  # all but the kept and the end
    assert events["partials_recovered"] == 1
    assert_shard_holds_exactly(home, episode)


def test_a_partial_whose_master_never_returns_is_committed_as_recovered(router, home: Path) -> None:
    episode = build_episode("station-9", BIG)
    path = write_partial(home, episode, upto=len(episode.order) // 2)
    tear(path, 0.8)
    kept = salvage_chunks(path).messages
    acks: list[delivery_pb2.Ack] = []
    with open_session(ZenohSettings(connect=[router.endpoint])) as watcher:
        sub = watcher.declare_subscriber(
            FleetKeys(FLEET).ack("station-9"),
            lambda s: acks.append(wire.decode(delivery_pb2.Ack, s.payload.to_bytes())),
        )
        with running_ingest(router.endpoint, home, abandon_after_s=1.0):
            record = wait_committed(home, [episode.uid], timeout_s=15)[episode.uid]
            assert wait_until(lambda: len(acks) == 1)
        sub.undeclare()
    assert record.status == "recovered" and record.messages == len(kept) == record.recovered_messages
    assert "abandoned" in record.abort_reason
    # Its exact loss: the seqs below each stream's highest kept one that are not in the shard.
    highest = {s: max((m.sequence for st, m in kept if st == s), default=-1) for s in STREAMS}
    present = {s: sum(1 for st, _ in kept if st == s) for s in STREAMS}
    assert record.lost == sum(highest[s] + 1 - present[s] for s in STREAMS)
    assert acks[0].status == delivery_pb2.EpisodeStatus.EPISODE_STATUS_RECOVERED
    assert acks[0].shard_sha256 == record.sha256


def test_a_clean_stop_leaves_a_partial_the_next_start_completes(router, home: Path) -> None:
    with FakeMaster(router.endpoint, "station-1") as master:
        episode = master.new_episode(BIG)
        with running_ingest(router.endpoint, home) as ingest:
            master.wait_for_subscriber()
            master.publish(episode, upto=len(episode.order) // 2)
            assert wait_until(lambda: written(ingest) > 100)
        partial = partial_path(home / "shards", "station-1", episode.uid)
        assert partial.exists() and salvage_chunks(partial).chunks_ok > 0
        master.publish(episode)  # while no ingest runs: only the spool has these
        master.end(episode)
        with running_ingest(router.endpoint, home):
            assert master.wait_acked([episode.uid])
            record = wait_committed(home, [episode.uid])[episode.uid]
    assert record.status == "committed" and record.lost == 0 and record.recovered_messages > 100
    assert_shard_holds_exactly(home, episode)


def test_kill_9_mid_episode_then_restart_loses_nothing(router, home: Path, tmp_path: Path) -> None:
    config = tmp_path / "m2r.toml"
    config.write_text(
        f'fleet = "{FLEET}"\n[zenoh]\nconnect = ["{router.endpoint}"]\n'
        "[ingest]\nchunk_bytes = 4096\nresend_retry_s = 0.2\nstatus_period_s = 0.2\n"
    )

    def start_ingest(log: Path) -> subprocess.Popen:
        with open(log, "w") as stderr:  # the child keeps its own copy of the descriptor
            proc = subprocess.Popen(
                m2r_command("ingest", "--config", str(config)), stdout=subprocess.PIPE, stderr=stderr,
                text=True, cwd=REPO,
            )  # fmt: skip
        line = proc.stdout.readline()
        assert "ready" in line, (line, log.read_text())
        return proc

    with FakeMaster(router.endpoint, "station-1") as master:
        first = start_ingest(tmp_path / "ingest-1.log")
        try:
            master.wait_for_subscriber()
            done = master.publish_episode()  # fully acked before the crash
            assert master.wait_acked([done.uid])
            episode = master.new_episode(BIG)
            master.publish(episode, upto=len(episode.order) // 2)
            partial = partial_path(home / "shards", "station-1", episode.uid)
            assert wait_until(lambda: partial.exists() and partial.stat().st_size > 5 * 4096)
        finally:
            first.send_signal(signal.SIGKILL)
            first.wait(timeout=10)
            first.stdout.close()
        master.publish(episode)  # the ingest is dead: these reach only the spool
        master.end(episode)
        time.sleep(0.3)
        second = start_ingest(tmp_path / "ingest-2.log")
        try:
            assert master.wait_acked([episode.uid]), (tmp_path / "ingest-2.log").read_text()
            records = wait_committed(home, [done.uid, episode.uid])
        finally:
            second.send_signal(signal.SIGTERM)
            assert second.wait(timeout=20) == 0
            second.stdout.close()
    log = (tmp_path / "ingest-2.log").read_text()
    assert "recovered" in log
    record = records[episode.uid]
    assert record.status == "committed" and record.lost == 0 and record.duplicates_dropped == 0
    assert record.recovered_messages > 0
    assert_shard_holds_exactly(home, episode)
    assert_shard_holds_exactly(home, done)  # the acked episode is untouched
    with Catalog.open_readonly(home) as catalog:
        assert len(catalog.episodes()) == 2
    verified = subprocess.run(
        m2r_command("shards", "--home", str(home), "verify"), capture_output=True, text=True, cwd=REPO
    )
    assert verified.returncode == 0, verified.stdout
    assert read_shard(home / records[done.uid].path).metadata["status"] == "committed"


def test_an_abandoned_episode_is_aborted_with_its_loss(router, home: Path) -> None:
    with running_ingest(router.endpoint, home, abandon_after_s=1.0) as ingest:
        master = FakeMaster(router.endpoint, "station-1")
        master.wait_for_subscriber()
        episode = master.new_episode()
        master.publish(episode, upto=len(episode.order) // 2, skip={"joints": {1, 2}})
        assert wait_until(lambda: written(ingest) > 10)
        master.close()  # the master dies with its spool: no token, no traffic
        record = wait_committed(home, [episode.uid], timeout_s=15)[episode.uid]
        counts = ingest.counters.snapshot().stations["station-1"]
    assert record.status == "aborted" and "abandoned" in record.abort_reason
    assert record.lost == 2 and record.streams["joints"].lost == 2
    assert record.streams["joints"].expected is None  # the end was never known
    assert counts.episodes_aborted == 1 and counts.messages_lost == 2 and counts.episodes_open == 0


def test_a_master_abort_is_drained_from_the_spool_and_committed_as_aborted(router, home: Path) -> None:
    with running_ingest(router.endpoint, home) as ingest, FakeMaster(router.endpoint, "station-1") as master:
        master.wait_for_subscriber()
        episode = master.new_episode(BIG)
        half = len(episode.order) // 2
        master.publish(episode, upto=half - 20, skip={"wrench": {4, 5}})
        episode.captured = half  # the last 20 captured messages never went out live (the master was killed)
        master.end(episode, abort="master restarted: episode had no end")
        assert master.wait_acked([episode.uid])
        record = wait_committed(home, [episode.uid])[episode.uid]
        ack = master.acks[episode.uid]
    assert record.status == "aborted" and record.abort_reason == "master restarted: episode had no end"
    assert ack.status == delivery_pb2.EpisodeStatus.EPISODE_STATUS_ABORTED
    assert record.lost == 0
    contents = read_shard(home / record.path)
    expected = episode.expected()
    for stream in STREAMS:
        assert contents.seqs(stream) == expected[stream], stream
    assert ingest.counters.snapshot().events["resend_queries"] >= 4
