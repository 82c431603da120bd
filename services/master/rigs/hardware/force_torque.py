"""A fingertip 6-axis F/T sensor: 32-byte little-endian binary frames at 500 Hz on a serial port.

    offset size  field
    0      2     sync 0xAA 0x55
    2      1     arm: ASCII 'L' or 'R'
    3      1     status: bit 0 = overload (a gauge saturated), other bits 0
    4      2     counter, uint16, +1 a frame, wrapping
    6      24    Fx Fy Fz Tx Ty Tz, int32 counts; N = counts / counts_per_n, N·m = counts / counts_per_nm
    30     2     CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of bytes 2..29, little-endian

Forces and torques are what the fingertip exerts on the sensor, in the sensor frame (z along the rod
towards the fingertip, x along the finger's closing direction), tared by the sensor. Each arm's sensor
has its own port; the merge joins the two arms' frames into one Wrench (docs/hardware.md).
"""

from __future__ import annotations

import binascii
import logging
import queue
import struct

from m2r.v1 import geometry_pb2, wrench_pb2
from services.master.rigs.hardware.serial_port import SerialSource
from services.master.rigs.hardware.source import ArmHalf, CounterClock, ProtocolError

SYNC = b"\xaa\x55"
FRAME = struct.Struct("<2scBH6iH")
FRAME_BYTES = FRAME.size  # 32
ARMS = {b"L": "left", b"R": "right"}
STATUS_OVERLOAD = 0x01
COUNTER_MODULO = 1 << 16


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (check value 0x29B1 for b"123456789")."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(arm: str, counter: int, counts: tuple[int, ...], status: int = 0) -> bytes:
    """The frame a sensor sends (the reference encoder: fake devices and firmware tests use it)."""
    letter = {"left": b"L", "right": b"R"}[arm]
    head = FRAME.pack(SYNC, letter, status, counter % COUNTER_MODULO, *counts, 0)[:-2]
    return head + struct.pack("<H", crc16(head[2:]))


class ForceTorqueSource(SerialSource):
    kind = "force_torque"

    def __init__(
        self,
        port: str,
        baud: int,
        out: queue.Queue,
        counts_per_n: float,
        counts_per_nm: float,
        rate_hz: float = 500.0,
        **kw,
    ) -> None:
        super().__init__(port, baud, out, **kw)
        self.counts_per_n = counts_per_n
        self.counts_per_nm = counts_per_nm
        self.rate_hz = rate_hz
        self.clocks: dict[str, CounterClock] = {}  # per arm: each sensor counts on its own clock
        self.last_counter: dict[str, int] = {}
        self.offset = 0  # bytes read since opening that are no longer in the buffer
        self.grace_end = 0  # until the first frame, bytes before this offset may be a torn frame
        self.covered = 0  # bytes before this offset belong to a frame already rejected
        self.in_garbage = False

    def _open(self) -> None:
        super()._open()
        self.last_counter.clear()
        self.clocks.clear()
        self.offset, self.covered, self.in_garbage = 0, 0, False
        self.grace_end = FRAME_BYTES - 1  # opened mid-frame: its tail is not garbage

    def _skip(self, start: int, stop: int) -> None:
        """Bytes buf[start:stop] lie outside any frame: count them, unless excused or already rejected."""
        start = max(start, self.covered - self.offset, self.grace_end - self.offset)
        if stop > start:
            self.stats["garbage_bytes"] += stop - start
            if not self.in_garbage:  # one count per run of garbage between two good frames
                self.in_garbage = True
                self.bad(ProtocolError("garbage", "bytes outside any frame"), bytes(self.buffer[start:stop]))

    def _consume(self, read_mono_ns: int, read_wall_ns: int) -> None:
        buf = self.buffer
        i = 0
        while True:
            j = buf.find(SYNC, i)
            if j < 0:
                stop = len(buf) - (1 if buf.endswith(SYNC[:1]) else 0)  # it may be the first half of a sync
                self._skip(i, stop)
                i = max(i, stop)
                break
            self._skip(i, j)
            if len(buf) - j < FRAME_BYTES:
                i = j
                break
            frame = bytes(buf[j : j + FRAME_BYTES])
            _, letter, status, counter, *counts, crc = FRAME.unpack(frame)
            if crc16(frame[2:-2]) != crc or letter not in ARMS:
                # A damaged frame, or a sync pattern inside other bytes: resynchronise from the next byte.
                if self.offset + j >= self.grace_end:
                    reason = "bad_crc" if crc16(frame[2:-2]) != crc else "bad_arm"
                    self.bad(ProtocolError(reason, "frame rejected"), frame)
                self.covered = max(self.covered, self.offset + j + FRAME_BYTES)
                i = j + 1
                continue
            self.grace_end, self.in_garbage = 0, False
            end = j + FRAME_BYTES
            arrival = self.stamp(read_mono_ns, read_wall_ns, end)
            arm = ARMS[letter]
            self._check(arm, counter, status)
            if arm not in self.clocks:
                self.clocks[arm] = self.counter_clock(self.rate_hz, COUNTER_MODULO, "wrench")
            mono, wall = self.clocks[arm].stamp(counter, *arrival)
            n, nm = self.counts_per_n, self.counts_per_nm
            message = wrench_pb2.ArmWrench(
                force_n=geometry_pb2.Vector3(x=counts[0] / n, y=counts[1] / n, z=counts[2] / n),
                torque_nm=geometry_pb2.Vector3(x=counts[3] / nm, y=counts[4] / nm, z=counts[5] / nm),
            )
            self.emit(ArmHalf("wrench", arm, None, mono, wall, message))
            i = end
        del buf[:i]
        self.offset += i

    def _check(self, arm: str, counter: int, status: int) -> None:
        self.count_gap(arm, self.last_counter.get(arm), counter, COUNTER_MODULO)
        self.last_counter[arm] = counter
        if status & STATUS_OVERLOAD:
            self.stats["overload"] += 1
            self.throttle(
                f"overload-{arm}", logging.WARNING, "%s: the %s sensor is overloaded", self.label, arm
            )
