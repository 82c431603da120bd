"""A serial port in raw 8N1 mode with the stdlib (os + termios), and the source base that reads one.

No flow control, no line discipline, exclusive access (TIOCEXCL). Pseudo-terminals work the same way,
which is how the tests run the serial sources against fake devices.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import queue
import select
import termios
import tty

from services.master.rigs.hardware.source import (
    ArrivalStamper,
    CounterClock,
    DeviceError,
    Source,
    log,
    now_stamp,
)

READ_BYTES = 65536


def open_serial(path: str, baud: int, what: str) -> int:
    """Open `path` raw at `baud` 8N1 and return its fd; DeviceError saying what is wrong with it."""
    speed = getattr(termios, f"B{baud}", None)
    if speed is None:
        raise DeviceError(f"{what}: {baud} baud is not a rate this system can set on {path}")
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise DeviceError(
            f"{what}: serial port {path} does not exist (plugged in? see /dev/serial/by-id/)"
        ) from None
    except PermissionError:
        raise DeviceError(
            f"{what}: no permission to open {path} (is the user in the dialout group?)"
        ) from None
    except OSError as e:
        if e.errno == errno.EBUSY:
            raise DeviceError(f"{what}: {path} is in use by another process") from None
        raise DeviceError(f"{what}: cannot open {path}: {e.strerror}") from None
    try:
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        attrs[2] &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
        attrs[2] |= termios.CS8 | termios.CLOCAL | termios.CREAD
        attrs[4] = attrs[5] = speed
        attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 0, 0
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        termios.tcflush(fd, termios.TCIFLUSH)  # what waited in the driver predates this session
    except termios.error:
        os.close(fd)
        raise DeviceError(f"{what}: {path} is not a serial port (termios refused it)") from None
    with contextlib.suppress(OSError):  # exclusivity is a courtesy; some drivers do not offer it
        fcntl.ioctl(fd, termios.TIOCEXCL)
    return fd


def read_available(fd: int, timeout_s: float) -> bytes:
    """Bytes that arrive within timeout_s (b"" if none); OSError once the device is gone."""
    ready, _, _ = select.select([fd], [], [], timeout_s)
    if not ready:
        return b""
    try:
        data = os.read(fd, READ_BYTES)
    except BlockingIOError:
        return b""
    if not data:
        raise OSError(errno.EIO, "the device closed (unplugged?)")
    return data


class SerialSource(Source):
    """A source on one serial port; subclasses parse the bytes in `_consume`."""

    def __init__(self, port: str, baud: int, out: queue.Queue, **kw) -> None:
        super().__init__(port, out, **kw)
        self.baud = baud
        self.fd: int | None = None
        self.buffer = bytearray()
        self.stamper = ArrivalStamper(baud)
        self.synced = False  # the first bytes after opening may be the tail of a message: skip, uncounted

    def _open(self) -> None:
        self.fd = open_serial(self.device, self.baud, self.kind)
        self.buffer.clear()
        self.synced = False

    def _close(self) -> None:
        if self.fd is not None:
            fd, self.fd = self.fd, None
            os.close(fd)

    def _read(self, timeout_s: float) -> None:
        data = read_available(self.fd, timeout_s)
        if data:
            mono, wall = now_stamp()
            self.buffer += data
            self._consume(mono, wall)

    def counter_clock(self, rate_hz: float, modulo: int, stream: str) -> CounterClock:
        """A clock for the device's sample counter that reports a device off its configured rate."""

        def wrong_rate(measured_hz: float) -> None:
            self.stats["wrong_rate"] += 1
            log.error(
                "%s: the device samples at %.1f Hz, not the %g Hz of [master.rates_hz] %s: fix the setting; "
                "until then its samples are stamped when they are read",
                self.label,
                measured_hz,
                rate_hz,
                stream,
            )

        return CounterClock(rate_hz, modulo, on_wrong_rate=wrong_rate)

    def count_gap(self, arm: str, last: int | None, counter: int, modulo: int) -> None:
        """Count the messages the device's counter skipped; a counter going back means it restarted."""
        if last is None:
            return
        step = (counter - last) % modulo
        if step == 1:
            return
        if step == 0 or step > modulo // 2:
            self.stats["restarts"] += 1
            self.throttle(
                f"restart-{arm}",
                logging.WARNING,
                "%s: %s counter %d → %d: the device restarted?",
                self.label,
                arm,
                last,
                counter,
            )
            return
        self.stats["lost"] += step - 1
        self.throttle(f"lost-{arm}", logging.WARNING, "%s: %d %s message(s) lost", self.label, step - 1, arm)

    def stamp(self, read_mono_ns: int, read_wall_ns: int, end: int) -> tuple[int, int]:
        """Capture stamp of the message whose last byte is buffer[end - 1], read at read_*_ns."""
        return self.stamper.stamp(read_mono_ns, read_wall_ns, len(self.buffer) - end)

    def _consume(self, read_mono_ns: int, read_wall_ns: int) -> None:
        raise NotImplementedError
