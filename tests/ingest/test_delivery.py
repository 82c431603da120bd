"""The delivery protocol end to end over a real router: happy path, gaps, duplicates, verify."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from m2r.v1 import delivery_pb2
from services.common.keys import STREAMS
from services.ingest.catalog import Catalog
from services.ingest.shard_reader import read_shard
from tests.conftest import REPO, m2r_command, wait_until
from tests.ingest.conftest import running_ingest, wait_committed
from tests.ingest.fake_master import FakeEpisode, FakeMaster


def assert_shard_holds_exactly(home: Path, episode: FakeEpisode) -> None:
    """The committed shard holds exactly the episode's messages: same seqs, same bytes, no duplicates."""
    with Catalog.open_readonly(home) as catalog:
        record = catalog.get(episode.uid)
    contents = read_shard(home / record.path)
    expected = episode.payloads()
    for stream in STREAMS:
        got = contents.messages.get(stream, [])
        assert [seq for seq, _ in got] == sorted(expected[stream]), stream
        assert all(payload == expected[stream][seq] for seq, payload in got), stream
        assert record.streams[stream].messages == len(expected[stream])
        assert record.streams[stream].expected == len(expected[stream])
        assert record.streams[stream].lost == 0
    assert contents.images == {"left": len(expected["stereo"]), "right": len(expected["stereo"])}
    assert contents.metadata["episode_uid"] == episode.uid
    assert record.messages == sum(len(v) for v in expected.values())


def shards(*args: str, home: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        m2r_command("shards", "--home", str(home), *args),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )


def test_two_stations_two_episodes_commit_exactly_what_was_published(router, home: Path) -> None:
    with running_ingest(router.endpoint, home) as ingest:
        with FakeMaster(router.endpoint, "station-1") as m1, FakeMaster(router.endpoint, "station-2") as m2:
            m1.wait_for_subscriber()
            m2.wait_for_subscriber()
            episodes = []
            for k in range(2):
                episodes.append(m1.publish_episode(bottle="A", seed=10 + k))
                episodes.append(m2.publish_episode(bottle="B", seed=20 + k))
            assert m1.wait_acked([e.uid for e in episodes if e.station == "station-1"])
            assert m2.wait_acked([e.uid for e in episodes if e.station == "station-2"])
            records = wait_committed(home, [e.uid for e in episodes])
            acks = {**m1.acks, **m2.acks}
        status = ingest.status()

    for episode in episodes:
        record = records[episode.uid]
        assert record.status == "committed" and record.station == episode.station
        assert record.bottle == ("A" if episode.station == "station-1" else "B")
        assert record.task == "bottle-cap" and record.rig == "sim" and record.seed in (10, 11, 20, 21)
        assert [s["subtask"] for s in record.subtasks] == [
            "SUBTASK_GRASP_BOTTLE", "SUBTASK_GRASP_CAP", "SUBTASK_ROTATE"
        ]  # fmt: skip
        assert record.duplicates_dropped == 0 and record.gaps_requested == 0 and record.lost == 0
        assert record.task_success is True
        assert record.start_wall_ns < record.end_wall_ns
        assert (home / record.path).stat().st_size == record.bytes
        assert acks[episode.uid].status == delivery_pb2.EpisodeStatus.EPISODE_STATUS_COMMITTED
        assert acks[episode.uid].shard_sha256 == record.sha256
        assert_shard_holds_exactly(home, episode)
    assert not list((home / "shards").glob("*/*.partial"))
    by_station = {s.station: s for s in status.stations}
    assert by_station["station-1"].episodes_committed == 2 and by_station["station-2"].episodes_committed == 2
    assert by_station["station-1"].episodes_open == 0 and dict(status.rejected) == {}

    listed = shards("ls", "--json", home=home)
    assert listed.returncode == 0, listed.stderr
    assert {r["episode_uid"] for r in json.loads(listed.stdout)} == {e.uid for e in episodes}
    shown = shards("show", episodes[0].uid[:8], home=home)
    assert shown.returncode == 0 and episodes[0].uid in shown.stdout

    verified = shards("verify", home=home)
    assert verified.returncode == 0, verified.stdout + verified.stderr
    assert "4 shard(s) checked, 0 with problems" in verified.stdout

    victim = home / records[episodes[1].uid].path
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    verified = shards("verify", "--json", home=home)
    assert verified.returncode == 1
    report = json.loads(verified.stdout)
    bad = [s for s in report["shards"] if not s["ok"]]
    assert [s["path"] for s in bad] == [str(victim)]
    assert any("sha256" in p for p in bad[0]["problems"])
    text = shards("verify", home=home)
    assert text.returncode == 1 and f"FAIL {victim}" in text.stdout


def test_gaps_are_fetched_from_the_spool_and_duplicates_dropped(router, home: Path) -> None:
    skip = {"wrench": {0, 5, 6, 7, 39}, "joints": {3}, "stereo": {1}, "events": {1}}
    duplicate = {"gaze": {2, 3, 10}, "wrench": {8}}
    with running_ingest(router.endpoint, home) as ingest, FakeMaster(router.endpoint, "station-1") as master:
        master.wait_for_subscriber()
        gappy = master.publish_episode(skip=skip)
        doubled = master.publish_episode(duplicate=duplicate)
        assert master.wait_acked([gappy.uid, doubled.uid])
        records = wait_committed(home, [gappy.uid, doubled.uid])
        requests = list(master.resend_requests)
        counts = ingest.counters.snapshot().stations["station-1"]

    gap_record, dup_record = records[gappy.uid], records[doubled.uid]
    assert gap_record.status == "committed" and gap_record.lost == 0
    assert gap_record.gaps_requested == sum(len(s) for s in skip.values())
    assert gap_record.duplicates_dropped == 0
    asked = {(r.stream, rng.first, rng.last) for r in requests for rng in r.ranges}
    assert (2, 0, 0) in asked and (2, 5, 7) in asked and (2, 39, 39) in asked  # merged ranges, wrench = 2
    assert all(r.episode_uid == gappy.uid and r.station == "station-1" for r in requests)
    assert_shard_holds_exactly(home, gappy)

    assert dup_record.status == "committed" and dup_record.gaps_requested == 0
    assert dup_record.duplicates_dropped == sum(len(s) for s in duplicate.values())
    assert_shard_holds_exactly(home, doubled)
    assert counts.duplicates_dropped == 4 and counts.gaps_requested == 8 and counts.episodes_committed == 2


def test_an_end_repeated_after_commit_is_acked_again(router, home: Path) -> None:
    with running_ingest(router.endpoint, home) as ingest, FakeMaster(router.endpoint, "station-1") as master:
        master.wait_for_subscriber()
        episode = master.publish_episode({"joints": 3, "wrench": 3, "gaze": 3, "stereo": 1})
        assert master.wait_acked([episode.uid])
        first = master.acks.pop(episode.uid)
        master.publishers["events"].put(episode.ending)  # as if the Ack had been lost
        assert master.wait_acked([episode.uid], timeout_s=10)
        assert master.acks[episode.uid].shard_sha256 == first.shard_sha256
        assert wait_until(lambda: ingest.counters.snapshot().events["late_messages"] >= 1)
        assert ingest.counters.snapshot().stations["station-1"].duplicates_dropped == 0
