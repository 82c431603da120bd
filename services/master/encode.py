"""What the agent adds to a rig's raw samples before they go on the wire: FK poses and JPEG images."""

from __future__ import annotations

import numpy as np
import simplejpeg

from m2r.v1 import joints_pb2, stereo_pb2
from services.calibration.artifact import Calibration
from services.common.pose_msg import pose_msg
from services.kinematics.fk import fk_tip
from services.master.rig import CameraView, StereoCapture

JPEG_QUALITY = 90


def complete_joints(
    message: joints_pb2.JointState, calibration: Calibration | None, robot: str = "ur5"
) -> None:
    """Fill each arm's fk_tip from its encoders and calibrated_tip through the station's calibration."""
    for arm_name in ("left", "right"):
        arm = getattr(message, arm_name)
        if len(arm.encoder_rad) != 6:
            continue  # an arm the rig does not have; its message stays empty
        base_from_tip = fk_tip(np.array(arm.encoder_rad), robot)
        pose_msg(base_from_tip, arm.fk_tip)
        if calibration is None:
            arm.calibrated_tip.CopyFrom(arm.fk_tip)
            arm.calibration_version = ""
        else:
            pose_msg(calibration.apply(arm_name, base_from_tip), arm.calibrated_tip)
            arm.calibration_version = calibration.version


def _camera_image(rgb: np.ndarray, view: CameraView, quality: int) -> stereo_pb2.CameraImage:
    h, w = rgb.shape[:2]
    image = stereo_pb2.CameraImage(
        jpeg=simplejpeg.encode_jpeg(np.ascontiguousarray(rgb), quality=quality, colorspace="RGB"),
        width_px=w,
        height_px=h,
        sensor_width_px=view.sensor_size_px[0],
        sensor_height_px=view.sensor_size_px[1],
        frame_id=view.frame_id,
    )
    image.crop_centre_px.x_px, image.crop_centre_px.y_px = view.crop_centre_px
    image.intrinsics.fx_px, image.intrinsics.fy_px = view.fx_px, view.fy_px
    image.intrinsics.cx_px, image.intrinsics.cy_px = view.cx_px, view.cy_px
    return image


def stereo_frame(capture: StereoCapture, quality: int = JPEG_QUALITY) -> stereo_pb2.StereoFrame:
    """Encode both eyes with a real JPEG codec (simplejpeg, libjpeg-turbo)."""
    return stereo_pb2.StereoFrame(
        left=_camera_image(capture.left_rgb, capture.left_view, quality),
        right=_camera_image(capture.right_rgb, capture.right_view, quality),
    )
