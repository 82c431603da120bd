"""The stereo UVC source with a fake VideoCapture: eyes split, global views cropped at the right pixels."""

from __future__ import annotations

import queue
import time

import numpy as np
import pytest

from services.master.rigs.hardware.settings import CameraSettings
from services.master.rigs.hardware.source import DeviceError
from services.master.rigs.hardware.stereo_uvc import StereoSource, camera_views
from tests.master.hardware.fakes import FakeCapture, collect, side_by_side_frame


def rgb(bgr: tuple[int, int, int]) -> list[int]:
    return list(bgr[::-1])


def test_global_views_land_on_the_painted_markers() -> None:
    frame = side_by_side_frame()
    source = StereoSource(CameraSettings(), 10.0, queue.Queue(), capture_factory=lambda d: FakeCapture(frame))
    capture = source.split(frame)
    assert capture.left_rgb.shape == capture.right_rgb.shape == (256, 256, 3)
    assert capture.left_rgb.dtype == np.uint8 and capture.left_rgb.flags.c_contiguous
    assert capture.left_rgb[128, 128].tolist() == rgb((10, 20, 250))
    assert capture.left_rgb[0, 0].tolist() == rgb((11, 21, 251))
    assert capture.left_rgb[255, 255].tolist() == rgb((12, 22, 252))
    assert capture.right_rgb[128, 128].tolist() == rgb((13, 23, 253))
    assert capture.right_rgb[0, 0].tolist() == rgb((14, 24, 254))
    # Elsewhere the background: blue channel = frame column % 251, green = row % 241 (RGB order now).
    assert capture.left_rgb[10, 20].tolist() == [0, (300 + 10) % 241, (550 + 20) % 251]
    assert capture.right_rgb[10, 20].tolist() == [0, (300 + 10) % 241, (1280 + 628 + 20) % 251]
    frame[428, 678] = (0, 0, 0)
    assert capture.left_rgb[128, 128].tolist() == rgb(
        (10, 20, 250)
    )  # a copy: the camera may reuse its buffer


def test_views_carry_the_crop_intrinsics() -> None:
    views = camera_views(CameraSettings(left_intrinsics_px=(700.0, 701.0, 645.5, 355.25)))
    left, right = views["left"], views["right"]
    assert (left.fx_px, left.fy_px, left.cx_px, left.cy_px) == (700.0, 701.0, 645.5 - 550, 355.25 - 300)
    assert left.crop_centre_px == (678.0, 428.0) and left.sensor_size_px == (1280, 720)
    assert (right.cx_px, right.cy_px, right.crop_centre_px) == (640.0 - 628, 360.0 - 300, (756.0, 428.0))
    assert left.frame_id == "head_left_optical" and right.frame_id == "head_right_optical"
    full = camera_views(CameraSettings(full_frames=True))["left"]
    assert (full.cx_px, full.cy_px, full.crop_centre_px) == (640.0, 360.0, (640.0, 360.0))


def test_full_frames_are_the_whole_eyes() -> None:
    frame = side_by_side_frame()
    source = StereoSource(CameraSettings(full_frames=True), 10.0, queue.Queue(), capture_factory=FakeCapture)
    capture = source.split(frame)
    assert capture.left_rgb.shape == (720, 1280, 3)
    assert capture.left_rgb[428, 678].tolist() == rgb((10, 20, 250))
    assert capture.right_rgb[428, 756].tolist() == rgb((13, 23, 253))


def test_the_camera_is_decimated_to_the_stereo_rate_and_only_kept_frames_are_decoded() -> None:
    fake = FakeCapture(side_by_side_frame(), fps=60.0)
    inbox: queue.Queue = queue.Queue()
    source = StereoSource(CameraSettings(fps=60.0), 20.0, inbox, capture_factory=lambda device: fake)
    source.open()
    assert fake.props == {3: 2560, 4: 720, 5: 60.0}
    source.start()
    t0 = time.monotonic()
    samples = collect(inbox, 8)
    elapsed = time.monotonic() - t0
    source.stop()
    assert source.join()
    assert fake.released
    assert len(samples) == 8 and all(s.stream == "stereo" for s in samples)
    gaps_ms = np.diff([s.capture_mono_ns for s in samples]) / 1e6
    assert 40 < np.median(gaps_ms) < 60 and elapsed < 3.0  # 20 Hz from a 60 Hz camera: every third frame
    assert fake.retrieves <= fake.grabs / 2


def test_wrong_frames_are_counted_not_delivered() -> None:
    source = StereoSource(CameraSettings(), 10.0, queue.Queue(), capture_factory=FakeCapture)
    assert source.split(np.zeros((480, 1280, 3), np.uint8)) is None
    assert source.split(np.zeros((720, 2560), np.uint8)) is None
    assert source.stats["bad_frame"] == 2


def test_missing_or_wrong_cameras_are_named() -> None:
    with pytest.raises(DeviceError, match="stereo: camera 3 could not be opened"):
        StereoSource(
            CameraSettings(device="3"), 10.0, queue.Queue(), capture_factory=lambda d: FakeCapture(None)
        ).open()
    small = FakeCapture(side_by_side_frame(), size=(1280, 480))
    with pytest.raises(DeviceError, match="delivers 1280×480 frames, not the side-by-side 2560×720"):
        StereoSource(CameraSettings(), 10.0, queue.Queue(), capture_factory=lambda d: small).open()
    assert small.released
