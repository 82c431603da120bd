"""The foot pedal: a USB keyboard as the kernel's evdev device (/dev/input/eventN), read with the stdlib.

The device delivers `struct input_event` records (64-bit Linux: struct timeval, __u16 type, __u16 code,
__s32 value; 24 bytes, native byte order). A key press is type EV_KEY with value 1 (0 is the release,
2 the auto-repeat, both ignored). Each press is stamped with the kernel's time of the key event (the
device is switched to CLOCK_MONOTONIC, the clock of every stamp here), or, where the device cannot be
(not an evdev device), the moment it is read; then it goes to the rig, which gives it its meaning
(start, next subtask, end: see rig.py). The device is grabbed (EVIOCGRAB) so that the pedal does not
also type into whatever window has the focus.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import queue
import select
import struct

from services.master.rigs.hardware.keycodes import EV_KEY, key_name
from services.master.rigs.hardware.source import DeviceError, PedalPress, Source, log, now_stamp

INPUT_EVENT = struct.Struct("@llHHi")  # tv_sec, tv_usec, type, code, value
EV_MAX = 0x1F
KEY_PRESS, KEY_RELEASE, KEY_REPEAT = 1, 0, 2
EVIOCGRAB = 0x40044590  # _IOW('E', 0x90, int)
EVIOCSCLOCKID = 0x400445A0  # _IOW('E', 0xa0, int)
CLOCK_MONOTONIC = 1
READ_EVENTS = 64


def encode_event(type_: int, code: int, value: int, sec: int = 0, usec: int = 0) -> bytes:
    """One input_event record as the kernel writes it (the fake pedal of the tests writes these)."""
    return INPUT_EVENT.pack(sec, usec, type_, code, value)


def key_press(code: int) -> bytes:
    """What one press of a key looks like on the device: press, sync; release, sync."""
    sync = encode_event(0, 0, 0)
    return encode_event(EV_KEY, code, KEY_PRESS) + sync + encode_event(EV_KEY, code, KEY_RELEASE) + sync


class PedalSource(Source):
    kind = "pedal"

    def __init__(
        self, device: str, out: queue.Queue, *, grab: bool = True, debounce_s: float = 0.2, **kw
    ) -> None:
        super().__init__(device, out, **kw)
        self.grab = grab
        self.debounce_ns = int(debounce_s * 1e9)
        self.fd: int | None = None
        self.buffer = bytearray()
        self.last_press_ns: dict[int, int] = {}
        self.kernel_clock = False
        self.last_stamp_ns = 0

    def _open(self) -> None:
        try:
            fd = os.open(self.device, os.O_RDONLY | os.O_NONBLOCK)
        except FileNotFoundError:
            raise DeviceError(
                f"pedal: {self.device} does not exist (plugged in? see /dev/input/by-id/*-event-kbd)"
            ) from None
        except PermissionError:
            raise DeviceError(
                f"pedal: no permission to read {self.device} (is the user in the input group?)"
            ) from None
        except OSError as e:
            raise DeviceError(f"pedal: cannot open {self.device}: {e.strerror}") from None
        if self.grab:
            try:
                fcntl.ioctl(fd, EVIOCGRAB, 1)
            except OSError as e:
                if e.errno == errno.EBUSY:
                    log.warning(
                        "pedal: %s is grabbed by another program; its presses may go there too", self.device
                    )
                else:  # not an evdev device (a pipe or a pty in the tests): nothing to grab
                    log.debug("pedal: %s cannot be grabbed: %s", self.device, e)
        try:
            fcntl.ioctl(fd, EVIOCSCLOCKID, struct.pack("i", CLOCK_MONOTONIC))
            self.kernel_clock = True
        except OSError:
            self.kernel_clock = False  # stamps at reading
        self.fd = fd
        self.buffer.clear()

    def _close(self) -> None:
        if self.fd is not None:
            fd, self.fd = self.fd, None
            os.close(fd)  # closing releases the grab

    def _check_silence(self) -> None:
        pass  # a pedal is silent between presses

    def _read(self, timeout_s: float) -> None:
        ready, _, _ = select.select([self.fd], [], [], timeout_s)
        if not ready:
            return
        try:
            data = os.read(self.fd, INPUT_EVENT.size * READ_EVENTS)
        except BlockingIOError:
            return
        if not data:
            raise OSError(errno.ENODEV, "the device closed (unplugged?)")
        mono, wall = now_stamp()
        self.buffer += data
        n = len(self.buffer) // INPUT_EVENT.size * INPUT_EVENT.size
        for sec, usec, type_, code, value in INPUT_EVENT.iter_unpack(bytes(self.buffer[:n])):
            if type_ > EV_MAX:
                self.stats["bad_event"] += 1
                self.throttle(
                    "bad", logging.WARNING, "%s: event type %d: not an input device?", self.label, type_
                )
            elif type_ == EV_KEY and value == KEY_PRESS:
                self._press(code, *self._stamp(sec, usec, mono, wall))
        del self.buffer[:n]

    def _stamp(self, sec: int, usec: int, read_mono_ns: int, read_wall_ns: int) -> tuple[int, int]:
        """The kernel's stamp of the event where it has one (and it is sane), else the read time."""
        mono = read_mono_ns
        if self.kernel_clock:
            event_ns = sec * 1_000_000_000 + usec * 1000
            if 0 <= read_mono_ns - event_ns < 1_000_000_000:
                mono = event_ns
        mono = max(mono, self.last_stamp_ns + 1)  # presses read together keep their order
        self.last_stamp_ns = mono
        return mono, read_wall_ns - (read_mono_ns - mono)

    def _press(self, code: int, mono: int, wall: int) -> None:
        last = self.last_press_ns.get(code)
        if last is not None and mono - last < self.debounce_ns:
            self.stats["bounces"] += 1
            log.info("pedal: %s again after %.0f ms: a bounce, ignored", key_name(code), (mono - last) / 1e6)
            return
        self.last_press_ns[code] = mono
        self.emit(PedalPress(code, mono, wall))
