"""Capture to shards, end to end: real router, ingest and sim masters, each its own `m2r` process.

The masters run the scripted demonstrator in the MuJoCo master variant; a tap session listens to every
stream like a second ingest, so each committed shard is compared with what was really published.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from services.common import wire
from services.ingest.catalog import Catalog
from services.ingest.shard_reader import read_shard
from tests.conftest import REPO, RouterProcess, free_port, m2r_command, wait_until
from tests.e2e.fleet import Tap, ingest, master, stop


def write_ingest_config(home: Path, **settings) -> Path:
    path = home / "ingest.toml"
    lines = ["[ingest]"] + [f"{k} = {v!r}" for k, v in settings.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def committed(home: Path) -> dict[str, object]:
    with Catalog.open_readonly(home) as catalog:
        return {e.episode_uid: e for e in catalog.episodes()}


def assert_complete_and_unique(home: Path, record) -> dict[str, list[int]]:
    """The shard holds every seq of every stream exactly once, as its end event stated."""
    contents = read_shard(home / record.path)
    seqs = {}
    for stream in wire.STREAM_MESSAGES:
        got = contents.seqs(stream)
        assert got == list(range(len(got))), f"{record.episode_uid} {stream}: gaps or duplicates"
        assert record.streams[stream].messages == len(got)
        if record.streams[stream].expected is not None:
            assert record.streams[stream].expected == len(got)
        seqs[stream] = got
    assert len(seqs["stereo"]) > 10 and len(seqs["wrench"]) > 1000
    return seqs


def verify(home: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        m2r_command("shards", "--home", str(home), "verify", "--json"),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )


def test_three_stations_record_into_exactly_what_they_published(router, tmp_path: Path) -> None:
    tap = Tap(router.endpoint)
    ing = ingest(tmp_path, router.endpoint)
    masters = [master(tmp_path, router.endpoint, f"station-{i}", 1000 * i, 2) for i in (1, 2, 3)]
    try:
        for m in masters:
            assert m.wait(timeout=400) == 0, (tmp_path / "station-1.log").read_text()[-3000:]
    finally:
        for m in masters:
            stop(m)
        assert stop(ing) == 0
        tap.close()
    episodes = committed(tmp_path)
    assert len(episodes) == 6
    assert {e.station for e in episodes.values()} == {"station-1", "station-2", "station-3"}
    for uid, record in episodes.items():
        assert record.status == "committed" and record.duplicates_dropped == 0 and record.lost == 0
        contents = read_shard(tmp_path / record.path)
        for stream in wire.STREAM_MESSAGES:
            published = tap.published[(record.station, uid, stream)]
            stored = dict(contents.messages[stream])
            assert stored == published, f"{uid} {stream}: shard differs from what was published"
        assert_complete_and_unique(tmp_path, record)
        assert contents.images == {
            "left": len(contents.seqs("stereo")),
            "right": len(contents.seqs("stereo")),
        }
    result = verify(tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert len(json.loads(result.stdout)["shards"]) == 6


def test_a_killed_ingest_loses_nothing(router, tmp_path: Path) -> None:
    ing = ingest(tmp_path, router.endpoint)
    station = master(tmp_path, router.endpoint, "station-1", 7, 2, "--pace", "1")
    try:
        # Mid-way through the first episode (real time), kill -9 the ingest, then start it again.
        assert wait_until(lambda: any((tmp_path / "shards").rglob("*.partial")), timeout_s=60)
        time.sleep(3.0)
        ing.send_signal(signal.SIGKILL)
        ing.wait()
        time.sleep(2.0)
        ing = ingest(tmp_path, router.endpoint)
        assert station.wait(timeout=300) == 0, (tmp_path / "station-1.log").read_text()[-3000:]
    finally:
        stop(station)
        stop(ing)
    episodes = committed(tmp_path)
    assert len(episodes) == 2
    for record in episodes.values():
        assert record.status == "committed", record
        assert_complete_and_unique(tmp_path, record)
    assert sum(r.gaps_requested for r in episodes.values()) > 0  # the lost part came from the spool
    assert not list((tmp_path / "shards").rglob("*.partial"))
    assert not any((tmp_path / "spool" / "station-1").iterdir())
    assert verify(tmp_path).returncode == 0


def test_a_killed_master_aborts_its_episode_and_spares_the_others(router, tmp_path: Path) -> None:
    config = write_ingest_config(tmp_path, abandon_after_s=3.0)
    ing = subprocess.Popen(
        m2r_command("ingest", "--config", str(config), "--connect", router.endpoint, "--fleet", "e2e"),
        stdout=open(tmp_path / "ingest.log", "ab"),  # noqa: SIM115
        stderr=subprocess.STDOUT,
        env={**os.environ, "M2R_HOME": str(tmp_path)},
        cwd=REPO,
    )
    good = master(tmp_path, router.endpoint, "station-1", 11, 1, "--pace", "1")
    doomed = master(tmp_path, router.endpoint, "station-2", 12, 1, "--pace", "1")
    try:
        assert wait_until(lambda: len(list((tmp_path / "shards").rglob("*.partial"))) == 2, timeout_s=60)
        time.sleep(2.0)
        doomed.send_signal(signal.SIGKILL)
        doomed.wait()
        assert good.wait(timeout=300) == 0
        assert wait_until(lambda: len(committed(tmp_path)) == 2, timeout_s=60)
    finally:
        stop(good)
        stop(ing)
    by_station = {r.station: r for r in committed(tmp_path).values()}
    assert by_station["station-1"].status == "committed"
    assert_complete_and_unique(tmp_path, by_station["station-1"])
    assert by_station["station-2"].status == "aborted"


def test_a_restarted_master_closes_its_cut_episode_from_the_spool(router, tmp_path: Path) -> None:
    ing = ingest(tmp_path, router.endpoint)
    station = master(tmp_path, router.endpoint, "station-1", 31, 1, "--pace", "1")
    try:
        assert wait_until(lambda: any((tmp_path / "shards").rglob("*.partial")), timeout_s=60)
        time.sleep(2.0)
        station.send_signal(signal.SIGKILL)
        station.wait()
        # The restarted master finds the cut episode in its spool, aborts it stating what it holds,
        # and records a new one.
        station = master(tmp_path, router.endpoint, "station-1", 32, 1)
        assert station.wait(timeout=300) == 0, (tmp_path / "station-1.log").read_text()[-3000:]
    finally:
        stop(station)
        stop(ing)
    records = sorted(committed(tmp_path).values(), key=lambda r: r.status)
    assert [r.status for r in records] == ["aborted", "committed"]
    cut = records[0]
    assert cut.lost == 0 and "restarted" in cut.abort_reason
    assert_complete_and_unique(tmp_path, records[1])
    contents = read_shard(tmp_path / cut.path)
    for stream in wire.STREAM_MESSAGES:  # every message the killed master had spooled is in its shard
        assert contents.seqs(stream) == list(range(cut.streams[stream].messages)), stream


def test_a_router_outage_mid_episode_is_spooled_then_drained(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = RouterProcess(endpoint)
    ing = ingest(tmp_path, endpoint)
    station = master(tmp_path, endpoint, "station-1", 21, 1, "--pace", "1")
    try:
        assert wait_until(lambda: any((tmp_path / "shards").rglob("*.partial")), timeout_s=60)
        time.sleep(2.0)
        assert router.stop() == 0
        time.sleep(4.0)  # the master keeps recording into its spool meanwhile
        router = RouterProcess(endpoint)
        assert station.wait(timeout=300) == 0, (tmp_path / "station-1.log").read_text()[-3000:]
    finally:
        stop(station)
        stop(ing)
        router.stop()
    (record,) = committed(tmp_path).values()
    assert record.status == "committed" and record.lost == 0
    assert record.gaps_requested > 0
    assert_complete_and_unique(tmp_path, record)


@pytest.fixture(autouse=True)
def _quiet_transport_logs(monkeypatch) -> None:
    monkeypatch.setenv("RUST_LOG", "error")
