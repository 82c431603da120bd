"""The writer thread's rules on a fake clock and a fake network: abandon, stall, orphans, settings."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from m2r.v1 import delivery_pb2, events_pb2, header_pb2
from services.common import wire
from services.common.config import load_service_config
from services.common.errors import ConfigError
from services.ingest.catalog import Catalog
from services.ingest.counters import Counters
from services.ingest.ingestor import Ingestor
from services.ingest.items import Alive, Live, QueryDone, Reply
from services.ingest.settings import IngestSettings
from services.ingest.shard_writer import final_path, partial_path
from tests.ingest.fake_master import FakeEpisode, build_episode

FLEET = "f"
SMALL = {"joints": 4, "wrench": 4, "gaze": 4, "stereo": 1}


class FakeNetwork:
    def __init__(self) -> None:
        self.connected = True
        self.acks: list[delivery_pb2.Ack] = []
        self.queries: list[tuple[str, str, str, delivery_pb2.ResendRequest, int]] = []
        self.declared: list[str] = []

    def request_resend(self, station: str, uid: str, stream: str, request: bytes, query_id: int) -> None:
        self.queries.append(
            (station, uid, stream, wire.decode(delivery_pb2.ResendRequest, request), query_id)
        )

    def publish_ack(self, station: str, ack: bytes) -> None:
        self.acks.append(wire.decode(delivery_pb2.Ack, ack))

    def declare_key(self, key: str) -> None:
        self.declared.append(key)

    def is_connected(self) -> bool:
        return self.connected


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def make(home: Path, **settings) -> tuple[Ingestor, FakeNetwork, Clock]:
    net, clock = FakeNetwork(), Clock()
    ingestor = Ingestor(
        IngestSettings(**{"chunk_bytes": 4096, **settings}), FLEET, home, net, Counters(),
        ingest_id="test", mono_s=clock,
    )  # fmt: skip
    ingestor.start()
    return ingestor, net, clock


def feed(ingestor: Ingestor, episode: FakeEpisode, upto: int | None = None, skip=()) -> None:
    for stream, seq, payload in episode.order[:upto]:
        if (stream, seq) in skip:
            continue
        key = f"m2r/{FLEET}/master/{episode.station}/{stream}"
        encoding = f"application/protobuf;{wire.schema_name(wire.STREAM_MESSAGES[stream])}"
        ingestor.handle(Live(key, encoding, payload))


def tick(ingestor: Ingestor, clock: Clock, seconds: float, step: float = 0.5) -> None:
    end = clock.t + seconds
    while clock.t < end:
        clock.t += step
        ingestor.tick()


def test_no_episode_is_abandoned_while_the_ingest_itself_is_cut_off(tmp_path: Path) -> None:
    ingestor, net, clock = make(tmp_path, abandon_after_s=5.0)
    episode = build_episode("st-1", SMALL)
    feed(ingestor, episode, upto=10)
    ingestor.handle(Alive("st-1", True))
    ingestor.handle(Alive("st-1", False))
    net.connected = False  # the router is down: every token looks gone
    tick(ingestor, clock, 60.0)
    assert episode.uid in ingestor.open_episodes and not net.acks
    net.connected = True  # back: the master gets abandon_after_s from now to show up
    tick(ingestor, clock, 4.0)
    assert episode.uid in ingestor.open_episodes
    tick(ingestor, clock, 2.0)
    assert episode.uid not in ingestor.open_episodes
    assert [a.status for a in net.acks] == [delivery_pb2.EpisodeStatus.EPISODE_STATUS_ABORTED]
    ingestor.shutdown()


def test_a_live_master_keeps_its_episode_open_until_the_stall_limit(tmp_path: Path) -> None:
    ingestor, net, clock = make(tmp_path, abandon_after_s=5.0, stall_after_s=30.0, resend_retry_s=1.0)
    episode = build_episode("st-1", SMALL)
    episode.captured = len(episode.order)
    feed(ingestor, episode, skip={("joints", 1)})
    ingestor.handle(Alive("st-1", True))
    # The end makes the gap known; it is asked for every retry and never answered.
    end = _end_payload(episode)
    ingestor.handle(Live(f"m2r/{FLEET}/master/st-1/events", _events_encoding(), end))
    tick(ingestor, clock, 10.0)
    asked = [(q[2], [(r.first, r.last) for r in q[3].ranges]) for q in net.queries]
    assert asked[0] == ("joints", [(1, 1)])
    for _, uid, stream, _, query_id in net.queries:
        ingestor.handle(QueryDone("st-1", uid, stream, query_id))
    assert episode.uid in ingestor.open_episodes  # master alive: not abandoned
    tick(ingestor, clock, 25.0)
    assert episode.uid not in ingestor.open_episodes
    with Catalog.open_readonly(tmp_path) as catalog:
        record = catalog.get(episode.uid)
    assert record.status == "aborted" and "stalled" in record.abort_reason and record.lost == 1
    assert record.streams["joints"].expected == SMALL["joints"] and record.gaps_requested == 1
    ingestor.shutdown()


def _events_encoding() -> str:
    return "application/protobuf;m2r.v1.EpisodeEvent"


def _end_payload(episode: FakeEpisode) -> bytes:
    """The end event of everything the episode captured (the events stream's last seq is its own)."""
    spool = episode.spool()
    seq = max(spool["events"]) + 1
    counts = []
    for stream, seqs in spool.items():
        last, n = (seq, seq + 1) if stream == "events" else (max(seqs, default=0), len(seqs))
        counts.append(events_pb2.StreamCount(stream=wire.STREAM_ENUM[stream], last_seq=last, count=n))
    header = header_pb2.Header(
        station=episode.station, episode_uid=episode.uid, stream=wire.STREAM_ENUM["events"], seq=seq,
        capture_wall_ns=10**18,
    )  # fmt: skip
    return events_pb2.EpisodeEvent(
        header=header, end=events_pb2.EpisodeEnd(streams=counts)
    ).SerializeToString()


def test_replies_and_queries_for_unknown_episodes_are_harmless(tmp_path: Path) -> None:
    ingestor, net, _ = make(tmp_path)
    ingestor.handle(Reply("st-1", "ab" * 16, "joints", 1, "", b"\x00"))
    ingestor.handle(Reply("st-1", "ab" * 16, "joints", 1, error="no such episode"))
    ingestor.handle(QueryDone("st-1", "ab" * 16, "joints", 1))
    assert ingestor.counters.snapshot().events["late_messages"] == 2 and not net.acks
    ingestor.shutdown()


def test_a_shard_renamed_but_never_catalogued_is_catalogued_at_start(tmp_path: Path) -> None:
    ingestor, net, _ = make(tmp_path)
    episode = build_episode("st-1", SMALL)
    episode.captured = len(episode.order)
    feed(ingestor, episode)
    ingestor.handle(Live(f"m2r/{FLEET}/master/st-1/events", _events_encoding(), _end_payload(episode)))
    assert net.acks and net.acks[0].status == delivery_pb2.EpisodeStatus.EPISODE_STATUS_COMMITTED
    ingestor.shutdown()
    with Catalog.open_readonly(tmp_path) as catalog:
        original = catalog.get(episode.uid)
    with sqlite3.connect(tmp_path / "catalog.sqlite") as db:  # as if killed between rename and insert
        db.execute("DELETE FROM episode_streams")
        db.execute("DELETE FROM episodes")
    (tmp_path / "shards" / "st-1" / f"{'cd' * 16}.mcap.partial.tmp").write_bytes(b"interrupted recovery")
    again, net2, _ = make(tmp_path)
    assert again.counters.snapshot().events["orphans_catalogued"] == 1
    assert not list((tmp_path / "shards").glob("*/*.tmp"))
    with Catalog.open_readonly(tmp_path) as catalog:
        rebuilt = catalog.get(episode.uid)
    assert rebuilt.sha256 == original.sha256 and rebuilt.streams == original.streams
    assert rebuilt.messages == original.messages and rebuilt.path == original.path
    # The master re-puts its end (it never heard the Ack): the same Ack again.
    again.handle(Live(f"m2r/{FLEET}/master/st-1/events", _events_encoding(), _end_payload(episode)))
    assert net2.acks[0].shard_sha256 == original.sha256
    assert final_path(tmp_path / "shards", "st-1", episode.uid).exists()
    assert not partial_path(tmp_path / "shards", "st-1", episode.uid).exists()
    again.shutdown()


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ('[ingest]\nstations = ["ok", "not ok"]\n', r"ingest\.stations\[1\]"),
        ("[ingest]\nchunk_bytes = 10\n", "ingest.chunk_bytes"),
        ("[ingest]\nabandon_after_s = 0\n", "ingest.abandon_after_s"),
        ("[ingest]\nmax_payload_bytes = 'big'\n", "ingest.max_payload_bytes"),
        ("[ingest]\nworkers = 2\n", "ingest.workers"),
    ],
)
def test_bad_settings_are_named(tmp_path: Path, text: str, named: str) -> None:
    path = tmp_path / "m2r.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=named):
        load_service_config(path, "ingest", IngestSettings)


def test_settings_defaults_and_a_valid_file(tmp_path: Path) -> None:
    path = tmp_path / "m2r.toml"
    path.write_text('[ingest]\nstations = ["station-1"]\nabandon_after_s = 5\n')
    cfg = load_service_config(path, "ingest", IngestSettings)
    assert cfg.service.stations == ["station-1"] and cfg.service.abandon_after_s == 5.0
    defaults = IngestSettings()
    assert defaults.max_payload_bytes == 4 << 20 and defaults.future_tolerance_s == 5.0
    assert (
        defaults.resend_retry_s == 1.0
        and defaults.abandon_after_s == 30.0
        and defaults.status_period_s == 1.0
    )
