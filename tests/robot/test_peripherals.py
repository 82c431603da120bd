"""The UR5 cell's devices through the master rig's drivers, on fake devices: F/T sensors and the gripper
board on pseudo-terminals, the stereo camera as a fake capture."""

from __future__ import annotations

import os
import select

import numpy as np

from services.master.rigs.hardware.encoders import encode_line
from services.master.rigs.hardware.force_torque import encode_frame
from services.master.rigs.hardware.settings import CameraSettings, ForceTorqueSettings
from services.robot.peripherals import (
    GripperBoardSettings,
    HardwarePeripherals,
    PeripheralSettings,
    gripper_command_line,
)
from tests.conftest import wait_until
from tests.master.hardware.fakes import FakeCapture, PtyDevice, markers, side_by_side_frame


def read_lines(fd: int, timeout_s: float = 2.0) -> bytes:
    data = b""
    while select.select([fd], [], [], timeout_s)[0]:
        data += os.read(fd, 4096)
        if data.count(b"\n") >= 2:
            break
    return data


def test_wrench_window_views_and_grippers_come_through_the_master_drivers() -> None:
    ft = {arm: PtyDevice() for arm in ("left", "right")}
    board = PtyDevice()
    settings = PeripheralSettings(
        grippers=GripperBoardSettings(port=board.path, baud=921600),
        force_torque=ForceTorqueSettings(ports=[ft["left"].path, ft["right"].path], counts_per_n=1000.0),
        camera=CameraSettings(device="0", fps=30.0),
        stereo_hz=10.0,
    )
    capture = FakeCapture(side_by_side_frame(), fps=30.0)
    devices = HardwarePeripherals(settings, window=16, capture_factory=lambda _d: capture)
    try:
        devices.open()
        n = 40
        ft["left"].stream((encode_frame("left", i, (1000 * i, 0, 0, 0, 0, 0)) for i in range(n)), 500.0)
        ft["right"].stream((encode_frame("right", i, (0, 2000, 0, 0, 0, 0)) for i in range(n)), 500.0)
        lines = [
            encode_line(arm, t, [0.0] * 6, 0.04 if arm == "left" else 0.07)
            for t in range(20)
            for arm in ("left", "right")
        ]
        board.stream(lines, 200.0)
        assert wait_until(lambda: devices.snapshot().wrench[-1, 0] >= 30.0, 5.0)  # left fx grows 1 N/frame
        reading = devices.snapshot()
        assert reading.wrench.shape == (16, 12)
        assert np.all(np.diff(reading.wrench[:, 0]) >= 0)  # newest last
        assert np.allclose(reading.wrench[:, 7], 2.0)  # right fy
        assert wait_until(lambda: devices.snapshot().views_stamp_ns > 0, 5.0)
        views = devices.snapshot().views
        assert views["left"].shape == (256, 256, 3)
        b, g, r = markers()[(678, 428)]
        assert tuple(views["left"][128, 128]) == (r, g, b)  # the crop centre, RGB
        assert wait_until(lambda: devices.snapshot().gripper_gap_m == {"left": 0.04, "right": 0.07}, 5.0)
        devices.command_grippers({"left": 0.03, "right": 0.065})
        sent = read_lines(board.master_fd)
        assert gripper_command_line("left", 0.03) in sent and gripper_command_line("right", 0.065) in sent
        assert gripper_command_line("left", 0.03) == b"G L 0.03*" + sent.split(b"*")[1][:2] + b"\n"
    finally:
        devices.close()
        for device in (*ft.values(), board):
            device.close()
