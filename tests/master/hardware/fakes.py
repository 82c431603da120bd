"""Fake devices for the hardware rig's tests: serial ports and a pedal on pseudo-terminals, an HMD on UDP
loopback and a VideoCapture-like camera. They speak the documented protocols through the reference
encoders in the source modules."""

from __future__ import annotations

import contextlib
import os
import queue
import socket
import threading
import time
import tty
from collections.abc import Callable, Iterable

import numpy as np


class PtyDevice:
    """A device behind a pseudo-terminal: the source opens `path`, the test writes to the other side."""

    def __init__(self) -> None:
        self.master_fd, self.slave_fd = os.openpty()
        tty.setraw(self.slave_fd)  # no line discipline until (and after) the source opens the port
        self.path = os.ttyname(self.slave_fd)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master_fd, view)
            view = view[n:]

    def stream(self, chunks: Iterable[bytes], rate_hz: float) -> None:
        """Write each chunk in turn at `rate_hz` from a thread (the device's own clock)."""

        def run() -> None:
            period = 1.0 / rate_hz
            due = time.monotonic()
            for chunk in chunks:
                if self._stop.is_set():
                    return
                self.write(chunk)
                due += period
                time.sleep(max(0.0, due - time.monotonic()))

        self._thread = threading.Thread(target=run, name="fake-device", daemon=True)
        self._thread.start()

    def wait(self, timeout_s: float = 10.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)

    def close(self) -> None:
        self._stop.set()
        self.wait()
        for fd in (self.master_fd, self.slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


def collect(inbox: queue.Queue, n: int, timeout_s: float = 10.0) -> list:
    """The first n items a source puts on its queue (fewer if the timeout passes first)."""
    items = []
    deadline = time.monotonic() + timeout_s
    while len(items) < n and time.monotonic() < deadline:
        with contextlib.suppress(queue.Empty):
            items.append(inbox.get(timeout=0.05))
    return items


class FakeHMD:
    """Sends gaze datagrams to a port on loopback."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.address = ("127.0.0.1", port)

    def send(self, datagram: bytes) -> None:
        self.sock.sendto(datagram, self.address)

    def close(self) -> None:
        self.sock.close()


def side_by_side_frame(width_px: int = 2560, height_px: int = 720) -> np.ndarray:
    """A BGR side-by-side frame: a gradient background and painted markers (see `markers`)."""
    frame = np.zeros((height_px, width_px, 3), np.uint8)
    frame[:, :, 0] = (np.arange(width_px) % 251)[None, :]
    frame[:, :, 1] = (np.arange(height_px) % 241)[:, None]
    for (x, y), bgr in markers().items():
        frame[y, x] = bgr
    return frame


def markers() -> dict[tuple[int, int], tuple[int, int, int]]:
    """Painted pixels of the fake frame: (x, y) in the side-by-side frame → BGR."""
    return {
        (678, 428): (10, 20, 250),  # left crop centre → left global view (128, 128)
        (550, 300): (11, 21, 251),  # left crop's top-left pixel → (0, 0)
        (805, 555): (12, 22, 252),  # left crop's bottom-right pixel → (255, 255)
        (1280 + 756, 428): (13, 23, 253),  # right crop centre → right global view (128, 128)
        (1280 + 628, 300): (14, 24, 254),  # right crop's top-left pixel → (0, 0)
    }


class FakeCapture:
    """cv2.VideoCapture's methods the stereo source uses, delivering one frame every 1/fps s."""

    def __init__(
        self, frame: np.ndarray | None, fps: float = 30.0, size: tuple[int, int] | None = None
    ) -> None:
        self.frame = frame
        self.fps = fps
        self.props: dict[int, float] = {}
        self.size = size  # what the "driver" reports, when it ignores the requested size
        self.grabs = 0
        self.retrieves = 0
        self.released = False
        self._next = time.monotonic()
        self.make_frame: Callable[[int], np.ndarray] | None = None

    def isOpened(self) -> bool:
        return self.frame is not None

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        if self.size is not None and prop in (3, 4):
            return float(self.size[prop - 3])
        return self.props.get(prop, 0.0)

    def grab(self) -> bool:
        self._next += 1.0 / self.fps
        time.sleep(max(0.0, self._next - time.monotonic()))
        self.grabs += 1
        return True

    def retrieve(self):
        self.retrieves += 1
        frame = self.make_frame(self.grabs) if self.make_frame else self.frame
        return True, frame

    def release(self) -> None:
        self.released = True
