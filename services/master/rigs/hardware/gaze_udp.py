"""Gaze from the HMD's eye tracker: one 32-byte little-endian UDP datagram per sample, ~120 Hz.

    offset size  field
    0      4     magic b"M2RG"
    4      1     version = 1
    5      1     flags: bit 0 = valid (the tracker has a fix); other bits 0
    6      2     reserved, 0
    8      4     seq, uint32, +1 a datagram (gaps are counted as lost)
    12     4     left eye x, float32 ┐ where each eye looks, in that eye's full camera frame
    16     4     left eye y, float32 │ (1280×720 for the ZED Mini), px: origin at the top-left
    20     4     right eye x, float32│ pixel corner, x right, y down
    24     4     right eye y, float32┘
    28     4     confidence in [0, 1], float32

The point is moved into each eye's global-view crop (the image the stereo stream carries): crop px = frame
px − (crop centre − global_view_px / 2), e.g. left x − 550, y − 300 for the paper's [678, 428] crop.
With full frames on, the stereo stream carries the whole frame and the point stays in frame px.
"""

from __future__ import annotations

import errno
import logging
import math
import queue
import select
import socket
import struct

from m2r.v1 import gaze_pb2
from services.master.rig import Sample
from services.master.rigs.hardware.settings import CameraSettings
from services.master.rigs.hardware.source import DeviceError, ProtocolError, Source, now_stamp

MAGIC = b"M2RG"
VERSION = 1
DATAGRAM = struct.Struct("<4sBBHI5f")
DATAGRAM_BYTES = DATAGRAM.size  # 32
FLAG_VALID = 0x01
SEQ_MODULO = 1 << 32
RECEIVE_BUFFER_BYTES = 1 << 20


def encode_datagram(
    seq: int, left_px: tuple[float, float], right_px: tuple[float, float], valid: bool, confidence: float
) -> bytes:
    """The datagram the HMD sends (the reference encoder: the fake HMD and the HMD's tests use it)."""
    flags = FLAG_VALID if valid else 0
    return DATAGRAM.pack(MAGIC, VERSION, flags, 0, seq % SEQ_MODULO, *left_px, *right_px, confidence)


def parse_datagram(data: bytes) -> tuple[int, tuple[float, float], tuple[float, float], bool, float]:
    """(seq, left frame px, right frame px, valid, confidence); ProtocolError if it is not a gaze datagram."""
    if len(data) != DATAGRAM_BYTES:
        raise ProtocolError("bad_size", f"{len(data)} bytes, a gaze datagram has {DATAGRAM_BYTES}")
    magic, version, flags, _, seq, lx, ly, rx, ry, confidence = DATAGRAM.unpack(data)
    if magic != MAGIC:
        raise ProtocolError("bad_magic", "not an m2r gaze datagram")
    if version != VERSION:
        raise ProtocolError("bad_version", f"version {version}, this reader speaks {VERSION}")
    valid = bool(flags & FLAG_VALID)
    if not (math.isfinite(confidence) and 0.0 <= confidence <= 1.0):
        raise ProtocolError("bad_values", f"confidence {confidence} outside [0, 1]")
    if valid and not all(math.isfinite(v) for v in (lx, ly, rx, ry)):
        raise ProtocolError("bad_values", "a valid gaze point is not finite")
    return seq, (lx, ly), (rx, ry), valid, confidence


class GazeConverter:
    """Frame px of each eye → px of the image the stereo stream carries (global-view crop or whole frame)."""

    def __init__(self, camera: CameraSettings) -> None:
        self.offset_px = {
            eye: (0.0, 0.0) if camera.full_frames else tuple(float(v) for v in camera.crop_origin_px(eye))
            for eye in ("left", "right")
        }

    def message(
        self, left_px: tuple[float, float], right_px: tuple[float, float], valid: bool, confidence: float
    ) -> gaze_pb2.Gaze:
        m = gaze_pb2.Gaze(valid=valid, confidence=confidence)
        for eye, point, field in (("left", left_px, m.left_px), ("right", right_px, m.right_px)):
            ox, oy = self.offset_px[eye]
            if math.isfinite(point[0]) and math.isfinite(point[1]):  # no fix: NaN is allowed, stays unset
                field.x_px, field.y_px = point[0] - ox, point[1] - oy
        return m


class GazeSource(Source):
    kind = "gaze"

    def __init__(self, host: str, port: int, camera: CameraSettings, out: queue.Queue, **kw) -> None:
        super().__init__(f"udp://{host}:{port}", out, **kw)
        self.host, self.port = host, port
        self.converter = GazeConverter(camera)
        self.sock: socket.socket | None = None
        self.address: tuple[str, int] | None = None  # where it listens (the port chosen when port is 0)
        self.last_seq: int | None = None

    def _open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            # A reopened socket keeps the port it had (the one chosen, when 0 was given).
            sock.bind((self.host, self.address[1] if self.address else self.port))
        except OSError as e:
            sock.close()
            why = "is in use" if e.errno == errno.EADDRINUSE else f"cannot be bound ({e.strerror})"
            raise DeviceError(f"{self.kind}: UDP port {self.port} on {self.host} {why}") from None
        sock.setblocking(False)
        self.sock = sock
        self.address = sock.getsockname()[:2]
        self.device = f"udp://{self.address[0]}:{self.address[1]}"
        self.last_seq = None

    def _close(self) -> None:
        if self.sock is not None:
            sock, self.sock = self.sock, None
            sock.close()

    def _read(self, timeout_s: float) -> None:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        while ready:  # every datagram waiting, each stamped as it is taken
            try:
                data, sender = self.sock.recvfrom(2048)
            except BlockingIOError:
                return
            mono, wall = now_stamp()
            self._datagram(data, sender, mono, wall)

    def _datagram(self, data: bytes, sender: tuple, mono: int, wall: int) -> None:
        try:
            seq, left, right, valid, confidence = parse_datagram(data)
        except ProtocolError as e:
            e.args = (f"{e} (from {sender[0]}:{sender[1]})",)
            self.bad(e, data)
            return
        if self.last_seq is not None and seq != (self.last_seq + 1) % SEQ_MODULO:
            if seq <= self.last_seq:
                self.throttle(
                    "restart", logging.WARNING, "%s: seq went back to %d: HMD restarted?", self.label, seq
                )
            else:
                self.stats["lost"] += seq - self.last_seq - 1
                self.throttle(
                    "lost", logging.WARNING, "%s: %d datagram(s) lost", self.label, seq - self.last_seq - 1
                )
        self.last_seq = seq
        self.emit(Sample("gaze", mono, wall, self.converter.message(left, right, valid, confidence)))
