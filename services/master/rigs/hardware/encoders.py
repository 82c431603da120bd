"""The encoder/gripper board: both master arms' six joint angles and gripper opening, ASCII lines at 100 Hz.

One line per arm per tick (docs/hardware.md):

    J <arm> <tick> <q1> <q2> <q3> <q4> <q5> <q6> <gripper_m>*<CK>\\n

arm L or R; tick 0-65535, the board's tick counter (the same on both arms' lines of one tick, +1 a tick,
wrapping); q1..q6 the joint angles in rad in UR joint order (base to wrist, the UR5's zero and signs);
gripper_m the fingertip distance in m; CK two hex digits, the XOR of every byte before the '*'. A
trailing \\r is accepted. Lines starting with '#' are the board's own messages: logged, not data.
"""

from __future__ import annotations

import logging
import math
import queue

from m2r.v1 import joints_pb2
from services.master.rigs.hardware.serial_port import SerialSource
from services.master.rigs.hardware.source import ArmHalf, ProtocolError

ARMS = {b"L": "left", b"R": "right"}
MAX_LINE_BYTES = 256
TICK_MODULO = 1 << 16
HEX_DIGITS = b"0123456789ABCDEFabcdef"


def checksum(body: bytes) -> int:
    ck = 0
    for b in body:
        ck ^= b
    return ck


def encode_line(arm: str, tick: int, encoder_rad: list[float], gripper_m: float) -> bytes:
    """The line the board sends (the reference encoder: fake devices and firmware tests use it)."""
    letter = {"left": "L", "right": "R"}[arm]
    body = " ".join(
        ["J", letter, str(tick % TICK_MODULO), *(repr(float(q)) for q in encoder_rad), repr(gripper_m)]
    )
    raw = body.encode("ascii")
    return raw + b"*%02X\n" % checksum(raw)


def parse_line(line: bytes) -> tuple[str, int, list[float], float]:
    """(arm, tick, encoder_rad, gripper_m) of one line without its newline; ProtocolError if it is not one."""
    line = line.removesuffix(b"\r")
    body, star, ck = line.rpartition(b"*")
    if not line.startswith(b"J ") or not star:
        raise ProtocolError("garbage", "not an encoder line")
    if len(ck) != 2 or not all(c in HEX_DIGITS for c in ck):
        raise ProtocolError("bad_checksum", "the checksum is not two hex digits")
    if checksum(body) != int(ck, 16):
        raise ProtocolError("bad_checksum", "checksum mismatch")
    fields = body.split(b" ")
    if len(fields) != 10 or fields[1] not in ARMS:
        raise ProtocolError(
            "bad_fields", f"expected J, arm L|R, tick and 7 numbers; got {len(fields)} fields"
        )
    try:
        tick = int(fields[2])
        values = [float(v) for v in fields[3:]]
    except ValueError:
        raise ProtocolError("bad_fields", "a field is not a number") from None
    if not 0 <= tick < TICK_MODULO or not all(math.isfinite(v) for v in values):
        raise ProtocolError("bad_fields", "tick out of range or a value not finite")
    return ARMS[fields[1]], tick, values[:6], values[6]


class EncoderSource(SerialSource):
    kind = "encoders"

    def __init__(self, port: str, baud: int, out: queue.Queue, rate_hz: float = 100.0, **kw) -> None:
        super().__init__(port, baud, out, **kw)
        self.rate_hz = rate_hz
        self.last_tick: dict[str, int] = {}
        self.clock = self.counter_clock(rate_hz, TICK_MODULO, "joints")

    def _open(self) -> None:
        super()._open()
        self.last_tick.clear()
        self.clock = self.counter_clock(self.rate_hz, TICK_MODULO, "joints")

    def _consume(self, read_mono_ns: int, read_wall_ns: int) -> None:
        buf = self.buffer
        start = 0
        while (nl := buf.find(b"\n", start)) >= 0:
            line, end, start = bytes(buf[start:nl]), nl + 1, nl + 1
            if not self.synced:
                self.synced = True  # the first line after opening may be torn: skip it, uncounted
                continue
            if line.startswith(b"#"):
                said = line[1:].strip().decode("ascii", "replace")
                self.throttle("says", logging.INFO, "%s says: %s", self.label, said)
                continue
            arrival = self.stamp(read_mono_ns, read_wall_ns, end)
            try:
                arm, tick, q, gripper_m = parse_line(line)
            except ProtocolError as e:
                self.bad(e, line)
                continue
            self.count_gap(arm, self.last_tick.get(arm), tick, TICK_MODULO)
            self.last_tick[arm] = tick
            mono, wall = self.clock.stamp(tick, *arrival)
            message = joints_pb2.ArmJoints(encoder_rad=q, gripper_m=gripper_m)
            self.emit(ArmHalf("joints", arm, tick, mono, wall, message))
        del buf[:start]
        if len(buf) > MAX_LINE_BYTES:  # no newline in sight: not our protocol, or the wrong baud rate
            self.bad(
                ProtocolError("bad_overlong", f"over {MAX_LINE_BYTES} bytes without a newline"), bytes(buf)
            )
            buf.clear()
            self.synced = False
