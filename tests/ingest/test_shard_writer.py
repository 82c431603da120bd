"""Shards on disk: codecs per chunk, Foxglove images, received bytes kept, metadata, the catalog."""

from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_protobuf.decoder import DecoderFactory

from services.common.keys import STREAMS
from services.ingest.catalog import (
    Catalog,
    CatalogError,
    EpisodeRecord,
    StreamRecord,
    record_from_metadata,
    record_to_metadata,
)
from services.ingest.mcap_records import CHANNEL_IDS, IMAGE_CHANNELS
from services.ingest.shard_reader import read_shard
from services.ingest.shard_writer import ShardWriter
from services.ingest.validate import validate_stored
from tests.ingest.fake_master import FakeEpisode, build_episode


def write_episode(path: Path, episode: FakeEpisode, chunk_bytes: int = 4096) -> ShardWriter:
    writer = ShardWriter(path, chunk_bytes=chunk_bytes)
    for stream, _, payload in episode.order:
        accepted = validate_stored(episode.station, stream, episode.uid, payload)
        writer.write(stream, payload, accepted.message, accepted.seq, accepted.capture_wall_ns)
    return writer


def test_jpeg_chunks_are_stored_as_is_and_the_rest_with_zstd(tmp_path: Path) -> None:
    episode = build_episode("st-1", {"joints": 100, "wrench": 200, "gaze": 120, "stereo": 30})
    writer = write_episode(tmp_path / "e.mcap.partial", episode)
    shard = writer.finish({"k": "v"}, tmp_path / "e.mcap")
    codecs: dict[str, set[frozenset[int]]] = {"zstd": set(), "": set()}
    with open(shard.path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(record, Chunk):
                channels = {
                    m.channel_id for m in breakup_chunk(record, validate_crc=True) if isinstance(m, Message)
                }
                codecs[record.compression].add(frozenset(channels))
    assert codecs["zstd"] and codecs[""]
    assert all(not (c & IMAGE_CHANNELS) for c in codecs["zstd"]), "a JPEG channel in a zstd chunk"
    assert all(c <= IMAGE_CHANNELS for c in codecs[""]), "a data channel in an uncompressed chunk"
    assert shard.sha256 == hashlib.sha256(shard.path.read_bytes()).hexdigest()
    assert shard.size_bytes == shard.path.stat().st_size and not (tmp_path / "e.mcap.partial").exists()


def test_a_shard_reads_back_with_mcap_and_foxglove_schemas(tmp_path: Path) -> None:
    episode = build_episode("st-1", {"joints": 5, "wrench": 5, "gaze": 5, "stereo": 3})
    shard = write_episode(tmp_path / "e.mcap.partial", episode).finish(
        {"station": "st-1"}, tmp_path / "e.mcap"
    )
    contents = read_shard(shard.path)
    episode.captured = len(episode.order)
    expected = episode.payloads()
    for stream in STREAMS:
        assert dict(contents.messages.get(stream, [])) == expected[stream]  # the received bytes, untouched
    assert contents.images == {"left": 3, "right": 3} and contents.metadata == {"station": "st-1"}
    with open(shard.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        images = [m for _, c, _, m in reader.iter_decoded_messages(topics=["/stereo/left"])]
    assert topics["/stereo/left"] == topics["/stereo/right"] == "foxglove.CompressedImage"
    assert topics["/joints"] == "m2r.v1.JointState" and topics["/events"] == "m2r.v1.EpisodeEvent"
    assert {c.id for c in summary.channels.values()} == set(CHANNEL_IDS.values())
    assert images[0].format == "jpeg" and images[0].data.startswith(b"\xff\xd8")
    frames = [p for s, _, p in episode.order if s == "stereo"]
    assert images[0].timestamp.ToNanoseconds() > 0 and len(images) == len(frames)


def record(uid: str = "ab" * 16, **changes) -> EpisodeRecord:
    base = EpisodeRecord(
        episode_uid=uid, station="st-1", status="committed", messages=12, bytes=999, sha256="cd" * 32,
        path=f"shards/st-1/{uid}.mcap", committed_wall_ns=5, task="bottle-cap", bottle="B", rig="sim",
        seed=2**64 - 1, task_success=False, start_wall_ns=1, end_wall_ns=4,
        subtasks=[{"subtask": "SUBTASK_ROTATE", "capture_wall_ns": 3, "capture_mono_ns": 2, "seq": 1}],
        streams={s: StreamRecord(2, 3, 1) for s in STREAMS}, lost=5, gaps_requested=7,
    )  # fmt: skip
    for name, value in changes.items():
        setattr(base, name, value)
    return base


def test_catalog_rows_round_trip_and_readers_see_them(tmp_path: Path) -> None:
    with Catalog.open(tmp_path) as catalog:
        catalog.insert(record(seed=7))
        catalog.insert(record("ef" * 16, station="st-2", status="aborted", committed_wall_ns=6))
        with pytest.raises(CatalogError):
            catalog.insert(record(seed=7))  # a uid is catalogued once
        with pytest.raises(CatalogError):
            catalog.insert(record("01" * 16, status="lost"))
        with Catalog.open_readonly(tmp_path) as reader:  # WAL: a reader beside the writer
            got = reader.get("ab" * 16)
            assert got == record(seed=7)
            assert [r.episode_uid for r in reader.find("ef")] == ["ef" * 16]
            assert [r.station for r in reader.episodes(statuses=["aborted"])] == ["st-2"]
            assert [r.station for r in reader.episodes(station="st-1")] == ["st-1"]
            assert [r.station for r in reader.episodes(limit=1)] == ["st-2"]
            assert reader.known_episodes()["ab" * 16] == ("st-1", "committed", "cd" * 32)
            assert reader.totals_by_station()["st-1"] == {
                "messages": 12,
                "lost": 5,
                "bytes": 999,
                "committed": 1,
            }
    with Catalog.open(tmp_path) as catalog:  # a seed too big for SQLite is NULL (the shard keeps it)
        catalog.insert(record("02" * 16))
        assert catalog.get("02" * 16).seed is None


def test_a_catalog_of_another_schema_version_is_refused(tmp_path: Path) -> None:
    Catalog.open(tmp_path).close()
    with sqlite3.connect(tmp_path / "catalog.sqlite") as db:
        db.execute("UPDATE schema_version SET version = 99")
    with pytest.raises(CatalogError, match="schema version 99"):
        Catalog.open(tmp_path)
    with pytest.raises(CatalogError, match="no catalog"):
        Catalog.open_readonly(tmp_path / "nowhere")


def test_the_shard_metadata_rebuilds_the_catalog_row() -> None:
    original = record()
    meta = record_to_metadata(original)
    assert all(isinstance(v, str) for v in meta.values()) and "sha256" not in meta
    rebuilt = record_from_metadata(
        meta, size_bytes=original.bytes, sha256=original.sha256, path=original.path
    )
    assert rebuilt == original
    with pytest.raises(CatalogError):
        record_from_metadata({"format": "m2r.episode/1"}, size_bytes=0, sha256="", path="")
