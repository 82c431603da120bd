"""The encoder board's line protocol, and its source against a fake board on a pseudo-terminal."""

from __future__ import annotations

import itertools
import os
import queue
import time

import pytest

from services.master.rigs.hardware.encoders import EncoderSource, checksum, encode_line, parse_line
from services.master.rigs.hardware.source import DeviceError, ProtocolError
from tests.conftest import wait_until
from tests.master.hardware.fakes import PtyDevice, collect

Q_LEFT = [0.125, -1.5707963267948966, 1.25, -0.5, 3.0e-05, -3.141592653589793]
Q_RIGHT = [-0.25, -1.0, 2.0, -1.75, 1.5707963267948966, 0.0]


def test_the_documented_line_and_its_checksum() -> None:
    line = encode_line("left", 7, [0.0, -1.5, 1.25, 0.0, 0.0, 0.0], 0.045)
    assert line == b"J L 7 0.0 -1.5 1.25 0.0 0.0 0.0 0.045*%02X\n" % checksum(line.split(b"*")[0])
    assert checksum(b"J") == ord("J") and checksum(b"J L") == ord("J") ^ ord(" ") ^ ord("L")
    arm, tick, q, gripper = parse_line(line.rstrip(b"\n"))
    assert (arm, tick, q, gripper) == ("left", 7, [0.0, -1.5, 1.25, 0.0, 0.0, 0.0], 0.045)
    assert parse_line(encode_line("right", 65535, Q_RIGHT, 0.0)[:-1] + b"\r") == (
        "right",
        65535,
        Q_RIGHT,
        0.0,
    )


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (b"hello board", "garbage"),
        (b"J L 1 0 0 0 0 0 0 0.01", "garbage"),  # no checksum
        (b"J L 1 0 0 0 0 0 0 0.01*ZZ", "bad_checksum"),
        (encode_line("left", 1, Q_LEFT, 0.01)[:-4] + b"*00", "bad_checksum"),
        (b"J X 1 0 0 0 0 0 0 0.01", "bad_fields"),
        (b"J L 1 0 0 0 0 0 0.01", "bad_fields"),
        (b"J L 1 0 0 0 0 0 nan 0.01", "bad_fields"),
        (b"J L 70000 0 0 0 0 0 0 0.01", "bad_fields"),
    ],
)
def test_lines_that_are_not_encoder_lines_are_rejected_by_reason(line: bytes, reason: str) -> None:
    if b"*" not in line and reason != "garbage":
        line += b"*%02X" % checksum(line)
    with pytest.raises(ProtocolError) as e:
        parse_line(line)
    assert e.value.reason == reason


def test_source_parses_a_board_at_100_hz_and_counts_its_garbage() -> None:
    board = PtyDevice()
    inbox: queue.Queue = queue.Queue()
    source = EncoderSource(board.path, 921600, inbox)
    source.open()
    source.start()
    good = []
    for tick in range(30):
        good.append(encode_line("left", tick, [q + tick for q in Q_LEFT], 0.01 * tick))
        good.append(encode_line("right", tick, Q_RIGHT, 0.08))
    torn_start = good[0][20:]  # opened mid-line: the tail of a line, skipped without a count
    chunks = [torn_start, *good[:10]]
    chunks += [b"# board v1.2 ready\n", b"\x00\xff garbage \x13\n"]  # a board message; line noise
    bad_ck = bytearray(good[10])
    bad_ck[-2:-1] = b"0" if bad_ck[-2:-1] != b"0" else b"1"  # one checksum digit flipped
    chunks += [bytes(bad_ck), good[11][:25], *good[12:20]]  # a bad checksum; a line cut short (torn)
    chunks += [good[20][:5], good[20][5:30], good[20][30:], *good[21:40:2], *good[22:40:2]]
    chunks += [b"x" * 300]  # not a line at all: overlong
    try:
        board.stream(chunks, rate_hz=200.0)
        board.wait()
        # Lines 0..9; 11 is torn and runs into 12, which the checksum then rejects; 13..19; 20 in three
        # pieces; the odd ones of 21..39, then the even ones.
        expected = [*good[:10], *good[13:20], good[20], *good[21:40:2], *good[22:40:2]]
        wanted = len(expected)
        items = collect(inbox, wanted + 1, timeout_s=0.3)
        assert wait_until(lambda: source.stats["bad_overlong"] == 1, 5.0)
    finally:
        source.stop()
        source.join()
        board.close()
    assert len(items) == wanted  # and nothing more
    got = [(h.arm, h.tick, list(h.message.encoder_rad), h.message.gripper_m) for h in items]
    assert got == [parse_line(line[:-1]) for line in expected]
    assert all(h.stream == "joints" for h in items)
    first = items[0]
    assert list(first.message.encoder_rad) == Q_LEFT and first.message.gripper_m == 0.0
    assert source.stats["garbage"] == 1
    assert source.stats["bad_checksum"] == 2  # the flipped digit and the torn line
    stamps = [h.capture_mono_ns for h in items]
    assert stamps == sorted(stamps)
    for a, b in itertools.pairwise(items):  # one tick, one stamp: both arms were read together
        assert (a.capture_mono_ns == b.capture_mono_ns) == (a.tick == b.tick)
    walls = [h.capture_wall_ns for h in items]
    assert walls == sorted(walls) and abs(walls[0] - time.time_ns()) < 30e9
    assert source.stats["lost"] > 0  # the reordered ticks of 21..39 count as losses on the board
    assert source.stats["messages"] == wanted


def test_missing_or_wrong_ports_are_named(tmp_path) -> None:
    with pytest.raises(DeviceError, match=r"encoders: serial port /dev/ttyNOPE does not exist"):
        EncoderSource("/dev/ttyNOPE", 921600, queue.Queue()).open()
    not_a_tty = tmp_path / "file"
    not_a_tty.write_bytes(b"")
    with pytest.raises(DeviceError, match=f"encoders: {not_a_tty} is not a serial port"):
        EncoderSource(str(not_a_tty), 921600, queue.Queue()).open()


def test_a_vanishing_board_is_reported_and_does_not_end_the_thread() -> None:
    board = PtyDevice()
    inbox: queue.Queue = queue.Queue()
    source = EncoderSource(board.path, 921600, inbox, reopen_s=0.05)
    source.open()
    source.start()
    board.write(b"\n" + encode_line("left", 0, Q_LEFT, 0.0))
    assert len(collect(inbox, 1)) == 1
    os.close(board.master_fd)  # unplugged
    board.master_fd = -1
    assert wait_until(lambda: source.stats["device_errors"] >= 1, 5.0)
    assert source._thread.is_alive()
    source.stop()
    assert source.join()
    board.close()
