"""The head-mounted stereo camera over UVC, read with OpenCV: a ZED Mini is one side-by-side frame.

Every frame is grabbed (so the driver's buffer never holds stale ones) and stamped the moment `grab()`
returns; only the frames the stereo rate keeps are decoded. Each kept frame (BGR, left eye in the left
half) is split into its eyes and each eye's global view is cropped at its crop centre — or the whole eye
frame is kept with full frames on — and handed over as RGB with the intrinsics of that image.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable
from typing import Any

import numpy as np

from services.master.rig import CameraView, Sample, StereoCapture
from services.master.rigs.hardware.settings import CameraSettings
from services.master.rigs.hardware.source import DeviceError, Source, now_stamp

# The OpenCV property ids used (cv2.CAP_PROP_*), so a fake capture needs no cv2.
CAP_PROP_FRAME_WIDTH, CAP_PROP_FRAME_HEIGHT, CAP_PROP_FPS = 3, 4, 5
FAILED_GRABS_BEFORE_REOPEN = 30
FRAME_IDS = {"left": "head_left_optical", "right": "head_right_optical"}

VideoCaptureFactory = Callable[[int | str], Any]  # cv2.VideoCapture or anything with its methods


def opencv_capture(device: int | str):
    import cv2

    return cv2.VideoCapture(device)


def camera_views(camera: CameraSettings) -> dict[str, CameraView]:
    """Intrinsics of each eye's transmitted image: the crop's (principal point shifted) or the frame's."""
    w, h = camera.eye_size_px
    views = {}
    for eye in ("left", "right"):
        fx, fy, cx, cy = getattr(camera, f"{eye}_intrinsics_px")
        if camera.full_frames:
            views[eye] = CameraView(fx, fy, cx, cy, (w / 2, h / 2), (w, h), FRAME_IDS[eye])
        else:
            x0, y0 = camera.crop_origin_px(eye)
            centre = tuple(float(v) for v in getattr(camera, f"{eye}_crop_centre_px"))
            views[eye] = CameraView(fx, fy, cx - x0, cy - y0, centre, (w, h), FRAME_IDS[eye])
    return views


def device_id(device: str) -> int | str:
    """A V4L2 index ("0") as an int, a path as it is."""
    return int(device) if device.isdigit() else device


class StereoSource(Source):
    kind = "stereo"

    def __init__(
        self,
        camera: CameraSettings,
        rate_hz: float,
        out: queue.Queue,
        capture_factory: VideoCaptureFactory = opencv_capture,
        **kw,
    ) -> None:
        super().__init__(f"camera {camera.device}", out, **kw)
        self.camera = camera
        self.factory = capture_factory
        self.views = camera_views(camera)
        self.period_ns = int(1e9 / rate_hz)
        # A frame within half a camera frame of its due time is on time.
        self.slack_ns = int(0.5e9 / camera.fps)
        self.next_due_ns = 0
        self.cap = None
        self.failed_grabs = 0

    @property
    def label(self) -> str:
        return f"stereo {self.device}"

    def _open(self) -> None:
        cap = self.factory(device_id(self.camera.device))
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise DeviceError(
                f"stereo: {self.device} could not be opened (plugged in? see v4l2-ctl --list-devices)"
            )
        c = self.camera
        cap.set(CAP_PROP_FRAME_WIDTH, c.width_px)
        cap.set(CAP_PROP_FRAME_HEIGHT, c.height_px)
        cap.set(CAP_PROP_FPS, c.fps)
        got = int(cap.get(CAP_PROP_FRAME_WIDTH)), int(cap.get(CAP_PROP_FRAME_HEIGHT))
        if got != (c.width_px, c.height_px):
            log_size = f"{got[0]}×{got[1]}"
            cap.release()
            raise DeviceError(
                f"stereo: {self.device} delivers {log_size} frames, not the side-by-side "
                f"{c.width_px}×{c.height_px} configured (a ZED Mini at HD720 is 2560×720)"
            )
        self.cap = cap
        self.failed_grabs = 0
        self.next_due_ns = 0

    def _close(self) -> None:
        if self.cap is not None:
            cap, self.cap = self.cap, None
            cap.release()

    def _read(self, timeout_s: float) -> None:
        if not self.cap.grab():  # blocks until the next frame (a frame period)
            self.failed_grabs += 1
            self.stats["failed_grabs"] += 1
            if self.failed_grabs >= FAILED_GRABS_BEFORE_REOPEN:
                raise OSError(f"{self.failed_grabs} grabs in a row failed")
            return
        mono, wall = now_stamp()
        self.failed_grabs = 0
        if mono < self.next_due_ns - self.slack_ns:
            return  # not wanted at the stereo rate: never decoded
        # Keep the phase of the schedule; after a stall (or at the first frame), restart it from this frame.
        self.next_due_ns += self.period_ns
        if self.next_due_ns < mono - self.slack_ns:
            self.next_due_ns = mono + self.period_ns
        ok, frame = self.cap.retrieve()
        if not ok or frame is None:
            self.stats["failed_retrieves"] += 1
            return
        capture = self.split(frame)
        if capture is not None:
            self.emit(Sample("stereo", mono, wall, capture))

    def split(self, frame: np.ndarray) -> StereoCapture | None:
        """Both eyes' images (RGB) from one side-by-side BGR frame; None (counted) for a wrong frame."""
        c = self.camera
        if frame.shape != (c.height_px, c.width_px, 3) or frame.dtype != np.uint8:
            self.stats["bad_frame"] += 1
            self.throttle(
                "shape",
                logging.ERROR,
                "%s: a %s %s frame, expected %d×%d×3 uint8 side by side",
                self.label,
                "×".join(map(str, frame.shape)),
                frame.dtype,
                c.height_px,
                c.width_px,
            )
            return None
        w, _ = c.eye_size_px
        eyes = {}
        for eye, x_eye in (("left", 0), ("right", w)):
            if c.full_frames:
                view = frame[:, x_eye : x_eye + w]
            else:
                x0, y0 = c.crop_origin_px(eye)
                n = c.global_view_px
                view = frame[y0 : y0 + n, x_eye + x0 : x_eye + x0 + n]
            eyes[eye] = np.ascontiguousarray(view[:, :, ::-1])  # BGR → RGB, a copy the camera cannot reuse
        return StereoCapture(eyes["left"], eyes["right"], self.views["left"], self.views["right"])
