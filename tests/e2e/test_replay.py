"""The replay rig: a recorded shard published again by a master, message for message."""

from __future__ import annotations

from pathlib import Path

from services.common import wire
from services.ingest.catalog import Catalog
from services.ingest.shard_reader import read_shard
from tests.e2e.fleet import ingest, master, spawn, stop


def without_header(stream: str, payload: bytes) -> bytes:
    message = wire.decode(wire.STREAM_MESSAGES[stream], payload)
    message.ClearField("header")
    return message.SerializeToString()


def test_a_replayed_shard_carries_the_same_messages(router, tmp_path: Path) -> None:
    ing = ingest(tmp_path, router.endpoint)
    try:
        assert master(tmp_path, router.endpoint, "station-1", 5, 1).wait(timeout=300) == 0
        with Catalog.open_readonly(tmp_path) as catalog:
            (original,) = catalog.episodes()
        replay = spawn(
            tmp_path,
            "station-9",
            *("master", "--connect", router.endpoint, "--fleet", "e2e", "--station", "station-9"),
            *("--rig", "replay", "--shard", str(tmp_path / original.path), "--pace", "0", "--episodes", "1"),
        )
        assert replay.wait(timeout=300) == 0, (tmp_path / "station-9.log").read_text()[-2000:]
    finally:
        stop(ing)
    with Catalog.open_readonly(tmp_path) as catalog:
        (replayed,) = catalog.episodes(station="station-9")
    assert replayed.status == "committed" and replayed.rig == "replay"
    assert (replayed.bottle, replayed.seed) == (original.bottle, original.seed)
    first, again = read_shard(tmp_path / original.path), read_shard(tmp_path / replayed.path)
    for stream in ("joints", "wrench", "gaze", "stereo"):
        assert [without_header(stream, p) for _, p in again.messages[stream]] == [
            without_header(stream, p) for _, p in first.messages[stream]
        ], stream

    # Capture times keep their spacing: the replay is at the original timing.
    def mono(contents, stream):
        return [
            wire.decode(wire.STREAM_MESSAGES[stream], p).header.capture_mono_ns
            for _, p in contents.messages[stream]
        ]

    assert mono(again, "wrench") == mono(first, "wrench")
    subtasks = [s["subtask"] for s in replayed.subtasks]
    assert subtasks == [s["subtask"] for s in original.subtasks] and len(subtasks) == 3
