"""The UR5 cell's grippers, fingertip F/T sensors and head stereo camera, through the master rig's drivers.

The robot carries the same end effectors, F/T sensors and camera mount as the master (paper, Fig. 2), so
the same source drivers read them (services/master/rigs/hardware): ForceTorqueSource (32-byte frames at
500 Hz, one port per sensor), StereoSource (the ZED Mini's side-by-side UVC frame, cropped to the
256×256 global views at the paper's crop centres), and EncoderSource for the gripper board, which reports
each gripper's opening in the encoder board's line format with zero joint fields:

    J <L|R> <tick> 0 0 0 0 0 0 <gripper_m>*<CK>\\n          board → host, ~100 Hz (measured opening)

and takes opening commands on the same port:

    G <L|R> <opening_m>*<CK>\\n                             host → board (CK: XOR of the bytes before '*')

Each driver reads in its own thread and puts stamped samples on its queue; `snapshot()` drains them
(newest frame, a window of wrench rows, newest gripper openings). `HardwarePeripherals` is the real
thing; tests inject any object with the `Peripherals` methods.
"""

from __future__ import annotations

import logging
import os
import queue
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from services.common.config import limits
from services.master.rigs.hardware.encoders import EncoderSource, checksum
from services.master.rigs.hardware.force_torque import ForceTorqueSource
from services.master.rigs.hardware.settings import BAUD_RATES, CameraSettings, ForceTorqueSettings
from services.master.rigs.hardware.source import DeviceError
from services.master.rigs.hardware.stereo_uvc import StereoSource, opencv_capture
from services.robot.robot import ARMS, WrenchRing

log = logging.getLogger("m2r.robot.peripherals")


@dataclass
class GripperBoardSettings:
    port: str = "/dev/ttyACM0"
    baud: int = field(default=921600, metadata=limits(choices=BAUD_RATES))
    rate_hz: float = field(default=100.0, metadata=limits(min=1.0, max=2000.0))


@dataclass
class PeripheralSettings:
    grippers: GripperBoardSettings = field(default_factory=GripperBoardSettings)
    force_torque: ForceTorqueSettings = field(default_factory=ForceTorqueSettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    stereo_hz: float = field(default=10.0, metadata=limits(min=0.5, max=120.0))
    wrench_hz: float = field(default=500.0, metadata=limits(min=1.0, max=5000.0))
    reopen_s: float = field(default=1.0, metadata=limits(min=0.05, max=60.0))
    silence_s: float = field(default=1.0, metadata=limits(min=0.05, max=60.0))


@dataclass
class PeripheralReading:
    views: dict[str, np.ndarray]  # eye → (256, 256, 3) uint8 RGB
    views_stamp_ns: int  # CLOCK_MONOTONIC at capture (0 until the first frame)
    wrench: np.ndarray  # (window, 12), newest last
    wrench_stamp_ns: int
    gripper_gap_m: dict[str, float]


class Peripherals(Protocol):
    def open(self) -> None: ...
    def close(self) -> None: ...
    def snapshot(self) -> PeripheralReading: ...
    def command_grippers(self, opening_m: dict[str, float]) -> None: ...


def gripper_command_line(arm: str, opening_m: float) -> bytes:
    """The command line the gripper board takes (the reference encoder: fakes and firmware use it)."""
    body = f"G {'L' if arm == 'left' else 'R'} {float(opening_m)!r}".encode("ascii")
    return body + b"*%02X\n" % checksum(body)


class GripperBoard(EncoderSource):
    """The gripper board: readings through the encoder-line parser, commands written on the same port."""

    kind = "grippers"

    def __init__(self, port: str, baud: int, out: queue.Queue, rate_hz: float, **kw) -> None:
        super().__init__(port, baud, out, rate_hz, **kw)
        self.commands_dropped = 0

    def command(self, arm: str, opening_m: float) -> None:
        fd = self.fd
        if fd is None:  # the board is away (being reopened): the gripper keeps its last command
            self.commands_dropped += 1
            return
        line = gripper_command_line(arm, opening_m)
        try:
            os.write(fd, line)
        except OSError as e:
            self.commands_dropped += 1
            self.throttle("write", logging.ERROR, "%s: cannot send a gripper command: %s", self.label, e)


class HardwarePeripherals:
    def __init__(
        self, settings: PeripheralSettings, *, window: int = 64, capture_factory=opencv_capture
    ) -> None:
        self.settings = settings
        self._queues = {k: queue.Queue(maxsize=20_000) for k in ("ft", "stereo", "grippers")}
        kw = {"reopen_s": settings.reopen_s, "silence_s": settings.silence_s}
        ft = settings.force_torque
        self.ft_sources = [
            ForceTorqueSource(
                port, ft.baud, self._queues["ft"], ft.counts_per_n, ft.counts_per_nm, settings.wrench_hz, **kw
            )
            for port in ft.ports
        ]
        self.camera = StereoSource(
            settings.camera, settings.stereo_hz, self._queues["stereo"], capture_factory=capture_factory, **kw
        )
        g = settings.grippers
        self.grippers = GripperBoard(g.port, g.baud, self._queues["grippers"], g.rate_hz, **kw)
        self._sources = [*self.ft_sources, self.camera, self.grippers]
        size = settings.camera.global_view_px
        self._views = {eye: np.zeros((size, size, 3), np.uint8) for eye in ("left", "right")}
        self._views_ns = 0
        self._ring = WrenchRing(window)
        self._ft_latest: dict[str, np.ndarray] = {}
        self._ft_fresh: set[str] = set()
        self._gap = dict.fromkeys(ARMS, float("nan"))

    def open(self) -> None:
        problems = []
        for source in self._sources:
            try:
                source.open()
            except DeviceError as e:
                problems.append(str(e))
        if problems:
            for source in self._sources:
                source.close()
            raise DeviceError("robot peripherals cannot start: " + "; ".join(problems))
        for source in self._sources:
            source.start()

    def close(self) -> None:
        for source in self._sources:
            source.stop()
        for source in self._sources:
            source.join()

    def command_grippers(self, opening_m: dict[str, float]) -> None:
        for arm, value in opening_m.items():
            self.grippers.command(arm, value)

    def snapshot(self) -> PeripheralReading:
        self._drain_ft()
        while True:
            try:
                sample = self._queues["stereo"].get_nowait()
            except queue.Empty:
                break
            self._views = {"left": sample.data.left_rgb, "right": sample.data.right_rgb}
            self._views_ns = sample.capture_mono_ns
        while True:
            try:
                half = self._queues["grippers"].get_nowait()
            except queue.Empty:
                break
            self._gap[half.arm] = float(half.message.gripper_m)
        return PeripheralReading(
            views={eye: v.copy() for eye, v in self._views.items()},
            views_stamp_ns=self._views_ns,
            wrench=self._ring.window(),
            wrench_stamp_ns=self._ring.stamp_ns,
            gripper_gap_m=dict(self._gap),
        )

    def _drain_ft(self) -> None:
        """F/T halves → rows of both arms: a row each time both arms have a new reading (latest of each)."""
        while True:
            try:
                half = self._queues["ft"].get_nowait()
            except queue.Empty:
                return
            m = half.message
            self._ft_latest[half.arm] = np.array(
                [m.force_n.x, m.force_n.y, m.force_n.z, m.torque_nm.x, m.torque_nm.y, m.torque_nm.z]
            )
            self._ft_fresh.add(half.arm)
            if self._ft_fresh >= set(ARMS):
                row = np.concatenate([self._ft_latest["left"], self._ft_latest["right"]])
                if self._ring.stamp_ns == 0:
                    self._ring.fill(row, half.capture_mono_ns)
                else:
                    self._ring.push(row, half.capture_mono_ns)
                self._ft_fresh.clear()
