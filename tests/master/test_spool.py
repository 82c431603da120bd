"""The master's spool: durable order, torn tails, deletion only on ack, a hard size bound."""

from __future__ import annotations

import os
import threading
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


def test_an_appended_record_reaches_the_os_at_once(tmp_path: Path) -> None:
    spool = Spool(tmp_path, 1 << 20)
    spool.append("ep", "joints", b"abc")
    # Read through another file object, as a restarted master would after a kill.
    assert (tmp_path / "ep" / "joints.log").read_bytes() == b"\x03\x00\x00\x00abc"


def test_sync_fsyncs_every_stream_of_the_episode(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spool = Spool(tmp_path, 1 << 20)
    for stream in ("joints", "events"):
        spool.append("ep", stream, b"x")
    spool.append("other", "joints", b"y")
    synced: list[str] = []
    real_fsync = os.fsync
    monkeypatch.setattr(
        os, "fsync", lambda fd: synced.append(os.readlink(f"/proc/self/fd/{fd}")) or real_fsync(fd)
    )
    spool.sync("ep")
    assert {str(tmp_path / "ep" / "joints.log"), str(tmp_path / "ep" / "events.log")} <= set(synced)
    assert not any(p.startswith(str(tmp_path / "other")) for p in synced)


def test_a_resend_read_leaves_the_spool_free_between_records(tmp_path: Path) -> None:
    spool = Spool(tmp_path, 1 << 20)
    payloads = [bytes([i]) * 10 for i in range(5)]
    for p in payloads:
        spool.append("ep", "gaze", p)
    records = spool.iter_read("ep", "gaze", [0, 1, 2, 3, 4, 9])
    got = [next(records)]
    # While a resend reply is on its way the recorder must be able to append (to this very stream too).
    appender = threading.Thread(target=spool.append, args=("ep", "gaze", b"later"))
    appender.start()
    appender.join(timeout=5)
    assert not appender.is_alive()
    got += list(records)
    assert got == payloads
    assert spool.read("ep", "gaze", [5]) == [b"later"]


def test_a_resend_read_survives_the_episode_being_acked_meanwhile(tmp_path: Path) -> None:
    spool = Spool(tmp_path, 1 << 20)
    for i in range(3):
        spool.append("ep", "joints", bytes([i]))
    records = spool.iter_read("ep", "joints", [0, 1, 2])
    assert next(records) == b"\x00"
    spool.delete("ep")
    assert list(records) == [b"\x01", b"\x02"]
