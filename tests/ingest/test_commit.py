"""Commits on the commit threads: durable, then the catalog row, then the Ack; the outcome reported back."""

from __future__ import annotations

import queue
from pathlib import Path

from m2r.v1 import delivery_pb2
from services.ingest.catalog import Catalog
from services.ingest.commit import Committed
from services.ingest.counters import Counters
from services.ingest.ingestor import REACK_INTERVAL_S, Ingestor
from services.ingest.items import Live
from services.ingest.settings import IngestSettings
from services.ingest.shard_writer import ShardWriter, final_path, partial_path
from tests.ingest.fake_master import FakeEpisode, build_episode
from tests.ingest.test_ingestor import FLEET, SMALL, Clock, FakeNetwork, _end_payload, _events_encoding, feed


class CheckingNetwork(FakeNetwork):
    """Acks only for episodes whose shard is final and whose catalog row is already there."""

    def __init__(self, home: Path) -> None:
        super().__init__()
        self.home = home
        self.seen_before_ack: list[tuple[bool, bool]] = []

    def publish_ack(self, station: str, ack: bytes) -> None:
        super().publish_ack(station, ack)
        uid = self.acks[-1].episode_uid
        with Catalog.open_readonly(self.home) as catalog:
            row = catalog.get(uid)
        durable = final_path(self.home / "shards", station, uid).exists()
        self.seen_before_ack.append((durable, row is not None))


def make(home: Path) -> tuple[Ingestor, CheckingNetwork, Clock, queue.SimpleQueue]:
    net, clock, done = CheckingNetwork(home), Clock(), queue.SimpleQueue()
    ingestor = Ingestor(
        IngestSettings(chunk_bytes=4096), FLEET, home, net, Counters(), ingest_id="test", mono_s=clock,
        post_committed=done.put,
    )  # fmt: skip
    ingestor.start()
    return ingestor, net, clock, done


def complete(ingestor: Ingestor, episode: FakeEpisode) -> bytes:
    episode.captured = len(episode.order)
    feed(ingestor, episode)
    end = _end_payload(episode)
    ingestor.handle(Live(f"m2r/{FLEET}/master/{episode.station}/events", _events_encoding(), end))
    return end


def test_episodes_commit_on_the_threads_and_are_acked_after_their_row(tmp_path: Path) -> None:
    ingestor, net, clock, done = make(tmp_path)
    episodes = [build_episode(f"st-{k}", SMALL) for k in range(6)]
    ends = [complete(ingestor, e) for e in episodes]
    outcomes = [done.get(timeout=20) for _ in episodes]
    assert {o.episode_uid for o in outcomes} == {e.uid for e in episodes} and all(o.sha256 for o in outcomes)
    assert net.seen_before_ack == [(True, True)] * len(episodes)
    assert {a.episode_uid for a in net.acks} == {e.uid for e in episodes}
    assert all(a.status == delivery_pb2.EpisodeStatus.EPISODE_STATUS_COMMITTED for a in net.acks)
    # Until the writer thread takes the outcome, a re-put end is a late message and is not acked again.
    ingestor.handle(Live(f"m2r/{FLEET}/master/st-0/events", _events_encoding(), ends[0]))
    assert len(net.acks) == len(episodes)
    for outcome in outcomes:
        ingestor.handle(outcome)
    clock.t += REACK_INTERVAL_S
    ingestor.handle(Live(f"m2r/{FLEET}/master/st-0/events", _events_encoding(), ends[0]))
    assert len(net.acks) == len(episodes) + 1 and net.acks[-1].episode_uid == episodes[0].uid
    snap = ingestor.counters.snapshot()
    assert snap.events["late_messages"] == 2 and snap.events["acks_sent"] == len(episodes) + 1
    assert all(snap.stations[f"st-{k}"].episodes_committed == 1 for k in range(6))
    assert all(snap.stations[f"st-{k}"].episodes_open == 0 for k in range(6))
    ingestor.shutdown()
    with Catalog.open_readonly(tmp_path) as catalog:
        assert {r.episode_uid for r in catalog.episodes()} == {e.uid for e in episodes}


def test_a_commit_that_fails_is_counted_and_never_acked(tmp_path: Path, monkeypatch) -> None:
    ingestor, net, _, done = make(tmp_path)

    def full_disk(self, metadata, final):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ShardWriter, "finish", full_disk)
    episode = build_episode("st-1", SMALL)
    complete(ingestor, episode)
    outcome = done.get(timeout=20)
    assert outcome == Committed("st-1", episode.uid, "committed")  # no sha256: it failed
    ingestor.handle(outcome)
    assert not net.acks and ingestor.counters.snapshot().events["commit_errors"] == 1
    assert partial_path(tmp_path / "shards", "st-1", episode.uid).exists()  # left for the next attempt
    ingestor.shutdown()


def test_a_stop_finishes_the_commits_already_decided(tmp_path: Path) -> None:
    ingestor, net, _, _ = make(tmp_path)
    episodes = [build_episode(f"st-{k}", SMALL) for k in range(3)]
    for e in episodes:
        complete(ingestor, e)
    ingestor.shutdown()  # joins the commit threads after their queue
    assert {a.episode_uid for a in net.acks} == {e.uid for e in episodes}
    with Catalog.open_readonly(tmp_path) as catalog:
        assert len(catalog.episodes()) == 3
