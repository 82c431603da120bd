"""The F/T sensor's binary frame, and its source against a fake sensor on a pseudo-terminal."""

from __future__ import annotations

import queue
import struct
import time

import pytest

from services.master.rigs.hardware.force_torque import (
    FRAME_BYTES,
    STATUS_OVERLOAD,
    ForceTorqueSource,
    crc16,
    encode_frame,
)
from services.master.rigs.hardware.source import DeviceError
from tests.conftest import wait_until
from tests.master.hardware.fakes import PtyDevice, collect

COUNTS = (1_500_000, -250_000, 2_000_000_000, 12_500, -1, 0)  # µN and µN·m


def test_the_documented_frame() -> None:
    frame = encode_frame("right", 0x1234, COUNTS, status=STATUS_OVERLOAD)
    assert len(frame) == FRAME_BYTES == 32
    assert frame[:2] == b"\xaa\x55" and frame[2:3] == b"R" and frame[3] == STATUS_OVERLOAD
    assert frame[4:6] == b"\x34\x12"  # little-endian counter
    assert struct.unpack("<6i", frame[6:30]) == COUNTS
    assert struct.unpack("<H", frame[30:])[0] == crc16(frame[2:30])
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE's check value


def start(port: PtyDevice, counts_per_n: float = 1e6, counts_per_nm: float = 1e6):
    inbox: queue.Queue = queue.Queue()
    source = ForceTorqueSource(port.path, 921600, inbox, counts_per_n, counts_per_nm)
    source.open()
    source.start()
    return source, inbox


def test_frames_become_newtons_exactly_and_garbage_is_counted_once_per_run() -> None:
    sensor = PtyDevice()
    source, inbox = start(sensor)
    frames = [encode_frame("left", i, (*(c + i for c in COUNTS[:-1]), i)) for i in range(40)]
    damaged = bytearray(frames[12])
    damaged[10] ^= 0xFF  # a flipped byte: the CRC catches it
    chunks = [frames[0][7:]]  # opened mid-frame: a torn tail, not counted
    chunks += frames[:10]
    chunks += [b"\x01\x02\xaa\x03garbage\xaa"]  # line noise (ending in half a sync), one run of 12 bytes
    chunks += [frames[10], frames[11], bytes(damaged), *frames[13:20]]
    chunks += [frames[20][:3], frames[20][3:17], frames[20][17:]]  # a frame split across reads
    chunks += [frames[21] + frames[22] + frames[23]]  # three frames in one read
    chunks += frames[25:40]  # frame 24 never sent: lost
    try:
        sensor.stream(chunks, rate_hz=500.0)
        sensor.wait()
        expected = [*range(12), *range(13, 24), *range(25, 40)]
        items = collect(inbox, len(expected) + 1, timeout_s=0.3)
    finally:
        source.stop()
        source.join()
        sensor.close()
    assert len(items) == len(expected)
    assert [round(h.message.torque_nm.z * 1e6) for h in items] == expected  # Tz counts = frame index
    first = items[0].message
    assert (first.force_n.x, first.force_n.y, first.force_n.z) == (1.5, -0.25, 2000.0)
    assert (first.torque_nm.x, first.torque_nm.y, first.torque_nm.z) == (12_500 / 1e6, -1 / 1e6, 0.0)
    last = items[-1].message
    assert last.force_n.x == (1_500_000 + 39) / 1e6 and last.torque_nm.y == 38 / 1e6
    assert all(h.stream == "wrench" and h.arm == "left" and h.tick is None for h in items)
    assert source.stats["garbage"] == 1 and source.stats["garbage_bytes"] == 12
    assert source.stats["bad_crc"] == 1
    assert source.stats["lost"] == 2  # frame 12 (damaged) and 24 (never sent)
    stamps = [h.capture_mono_ns for h in items]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


def test_scale_arm_and_overload() -> None:
    sensor = PtyDevice()
    source, inbox = start(sensor, counts_per_n=1000.0, counts_per_nm=4.0)
    try:
        sensor.write(encode_frame("right", 5, (1000, 2000, -500, 2, 6, -1), status=STATUS_OVERLOAD))
        (half,) = collect(inbox, 1)
        assert wait_until(lambda: source.stats["overload"] == 1, 2.0)
    finally:
        source.stop()
        source.join()
        sensor.close()
    w = half.message
    assert half.arm == "right"
    assert (w.force_n.x, w.force_n.y, w.force_n.z, w.torque_nm.x, w.torque_nm.y, w.torque_nm.z) == (
        1.0,
        2.0,
        -0.5,
        0.5,
        1.5,
        -0.25,
    )


def test_a_frame_ending_in_half_a_sync_is_not_garbage() -> None:
    sensor = PtyDevice()
    source, inbox = start(sensor)
    frame = encode_frame("left", 414, (1, 2, 3, 4, 5, 6))
    assert frame[-1:] == b"\xaa"  # its CRC's high byte looks like the start of the next sync
    try:
        sensor.write(frame)
        time.sleep(0.05)  # the next frame comes in another read
        sensor.write(encode_frame("left", 415, (1, 2, 3, 4, 5, 6)))
        assert len(collect(inbox, 2)) == 2
    finally:
        source.stop()
        source.join()
        sensor.close()
    assert source.stats["garbage"] == 0 and source.stats["lost"] == 0


def test_a_port_speaking_only_garbage_is_counted_and_named(caplog) -> None:
    sensor = PtyDevice()
    source, inbox = start(sensor)
    try:
        sensor.write(bytes(range(256)) * 4)  # the wrong baud rate looks like this
        assert wait_until(lambda: source.stats["garbage_bytes"] >= 1024 - FRAME_BYTES, 5.0)
    finally:
        source.stop()
        source.join()
        sensor.close()
    assert inbox.empty()
    assert f"force_torque on {sensor.path}" in caplog.text


def test_missing_port_is_named() -> None:
    with pytest.raises(DeviceError, match="force_torque: serial port /dev/ttyFT9 does not exist"):
        ForceTorqueSource("/dev/ttyFT9", 921600, queue.Queue(), 1e6, 1e6).open()
