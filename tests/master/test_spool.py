"""The master's spool: durable order, torn tails, deletion only on ack, a hard size bound."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.master.spool import Spool, SpoolFullError


def test_records_come_back_by_seq_after_a_reopen(tmp_path: Path) -> None:
    spool = Spool(tmp_path, 1 << 20)
    payloads = [bytes([i]) * (i + 1) for i in range(20)]
    assert [spool.append("ep1", "wrench", p) for p in payloads] == list(range(20))
    spool.close()
    again = Spool(tmp_path, 1 << 20)
    assert again.episodes() == ["ep1"]
    assert again.count("ep1", "wrench") == 20
    assert again.read("ep1", "wrench", [3, 19, 25, 0]) == [payloads[3], payloads[19], payloads[0]]
    assert again.last("ep1", "wrench") == payloads[19]


def test_a_torn_last_record_is_dropped_and_appending_continues(tmp_path: Path) -> None:
    spool = Spool(tmp_path, 1 << 20)
    for _ in range(3):
        spool.append("ep", "gaze", b"x" * 10)
    spool.close()
    log = tmp_path / "ep" / "gaze.log"
    log.write_bytes(log.read_bytes()[:-4])  # the crash cut the last record
    again = Spool(tmp_path, 1 << 20)
    assert again.count("ep", "gaze") == 2
    assert again.append("ep", "gaze", b"new") == 2
    assert again.read("ep", "gaze", [2]) == [b"new"]


def test_delete_drops_the_episode_from_disk(tmp_path: Path) -> None:
    spool = Spool(tmp_path, 1 << 20)
    spool.append("ep", "joints", b"abc")
    assert spool.delete("ep") is True
    assert not (tmp_path / "ep").exists()
    assert spool.delete("ep") is False
    assert spool.read("ep", "joints", [0]) == []


def test_the_size_bound_is_enforced(tmp_path: Path) -> None:
    spool = Spool(tmp_path, 100)
    spool.append("ep", "stereo", b"x" * 60)
    with pytest.raises(SpoolFullError, match="full"):
        spool.append("ep", "stereo", b"x" * 60)
    assert spool.count("ep", "stereo") == 1
    spool.delete("ep")
    spool.append("ep2", "stereo", b"x" * 60)  # room again once acked
