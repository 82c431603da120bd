"""The replay rig refuses a shard it cannot read with an error naming the file, not an mcap traceback."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from mcap.reader import make_reader

from services.common.errors import M2RError
from services.master.rigs.replay import ReplayEpisode, ReplayRig
from tests.ingest.fake_master import build_episode
from tests.ingest.test_shard_writer import write_episode


@pytest.fixture
def shard(tmp_path: Path) -> Path:
    episode = build_episode("st-1", {"joints": 50, "wrench": 100, "gaze": 60, "stereo": 10})
    return write_episode(tmp_path / "e.mcap.partial", episode).finish({}, tmp_path / "e.mcap").path


def test_a_good_shard_replays(shard: Path) -> None:
    (episode,) = ReplayRig([str(shard)]).episodes()
    assert sum(1 for s in episode if s.stream == "wrench") == 100


@pytest.mark.parametrize("damage", ["not an mcap file", "torn", "empty"])
def test_an_unreadable_shard_is_refused_when_the_rig_is_built(shard: Path, damage: str) -> None:
    data = shard.read_bytes()
    bad = shard.with_name("bad.mcap")
    bad.write_bytes(
        {"not an mcap file": b"hello, world" * 8, "torn": data[: len(data) // 2], "empty": b""}[damage]
    )
    with pytest.raises(M2RError, match=re.escape(f"shard {bad} cannot be read")):
        ReplayRig([str(shard), str(bad)])


def test_a_damaged_chunk_is_reported_with_the_file_when_the_episode_is_read(shard: Path) -> None:
    with open(shard, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(shard.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle : middle + 4] = bytes(4)  # the chunk's CRC no longer matches
    shard.write_bytes(bytes(data))
    ReplayRig([str(shard)])  # the file's structure is intact: that much is checked up front
    with pytest.raises(M2RError, match=re.escape(f"shard {shard} cannot be read")):
        ReplayEpisode(shard)
