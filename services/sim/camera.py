"""The head-mounted stereo camera: intrinsics of the paper's crops, eye poses, and 3-D → pixel projection.

Pixel coordinates everywhere: continuous (u, v) with the origin at the image's top-left corner, u to the
right, v down; pixel (i, j) covers [i, i+1) × [j, j+1). Camera frames are OpenCV's (x right, y down, z
forward); MuJoCo's cameras look along −z with y up, which is this frame turned by π about x.

The full frame is a ZED Mini at HD720 (1280×720, 90° horizontal field of view, principal point at the
centre). The paper crops 256×256 global views centred at [678, 428] (left eye) and [756, 428] (right eye);
a crop is the full camera with its principal point shifted, so MuJoCo renders it directly at 256×256.
With parallel optics those two centres could only see one point at negative disparity, so each eye is
turned (a converged rig) until its crop centre looks at the layout's head target.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from services.sim.layout import Layout

EYES = ("left", "right")
FULL_WIDTH_PX, FULL_HEIGHT_PX = 1280, 720
FULL_FOCAL_PX = 640.0  # = 1280 / 2 / tan(90° / 2): the ZED Mini's 90° horizontal field of view
GLOBAL_VIEW_PX = 256
FOVEA_PX = 128
CROP_CENTRE_PX = {"left": (678.0, 428.0), "right": (756.0, 428.0)}
# MuJoCo wants a physical sensor size with its pixel intrinsics; the pitch only scales both, so any value
# works. This is the ZED Mini's 2 µm pixel.
PIXEL_PITCH_M = 2e-6
# CV camera frame ← MuJoCo camera frame (y and z flipped).
CV_FROM_GL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Intrinsics:
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    def matrix(self) -> np.ndarray:
        """The 3x3 pinhole matrix K (pixels)."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def cropped(self, centre_px: tuple[float, float], size_px: int) -> Intrinsics:
        """The intrinsics of a size×size window of this image centred at centre_px."""
        left, top = centre_px[0] - size_px / 2, centre_px[1] - size_px / 2
        return replace(
            self, width_px=size_px, height_px=size_px, cx_px=self.cx_px - left, cy_px=self.cy_px - top
        )

    def mjcf_attributes(self) -> dict[str, object]:
        """MJCF camera attributes that make MuJoCo render exactly these intrinsics.

        MuJoCo 4.0.1 places the principal point at (W/2 − principalpixel_x, H/2 − principalpixel_y)
        (measured; tests/sim/test_camera.py checks a projected site lands where it renders).
        """
        return {
            "resolution": (self.width_px, self.height_px),
            "sensorsize": (self.width_px * PIXEL_PITCH_M, self.height_px * PIXEL_PITCH_M),
            "focalpixel": (self.fx_px, self.fy_px),
            "principalpixel": (self.width_px / 2 - self.cx_px, self.height_px / 2 - self.cy_px),
        }


FULL_FRAME = Intrinsics(
    FULL_WIDTH_PX, FULL_HEIGHT_PX, FULL_FOCAL_PX, FULL_FOCAL_PX, FULL_WIDTH_PX / 2, FULL_HEIGHT_PX / 2
)


def intrinsics(eye: str, full: bool = False) -> Intrinsics:
    """The eye's intrinsics: the paper's 256×256 global-view crop, or the whole 1280×720 frame."""
    if eye not in EYES:
        raise ValueError(f"unknown eye {eye!r}: expected one of {EYES}")
    return FULL_FRAME if full else FULL_FRAME.cropped(CROP_CENTRE_PX[eye], GLOBAL_VIEW_PX)


def _look_rotation(forward: np.ndarray) -> np.ndarray:
    """world_from_cv rotation whose z axis is `forward` and whose x axis is level (no roll)."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b (Rodrigues)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis, cos = np.cross(a, b), float(np.dot(a, b))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + cos)


def world_from_eye(eye: str, layout: Layout) -> np.ndarray:
    """4x4 pose of the eye's OpenCV camera frame in the world (the same for the crop and the full frame)."""
    head = np.asarray(layout.head_xyz_m)
    target = np.asarray(layout.head_target_xyz_m)
    level = _look_rotation(target - head)
    side = -1.0 if eye == "left" else 1.0  # the head's x axis points to the right eye
    position = head + side * layout.stereo_baseline_m / 2 * level[:, 0]
    full = FULL_FRAME
    u, v = CROP_CENTRE_PX[eye]
    crop_ray_cv = np.array([(u - full.cx_px) / full.fx_px, (v - full.cy_px) / full.fy_px, 1.0])
    look = _look_rotation(target - position)
    # Turn the eye so that its crop-centre ray, not its optical axis, points at the target.
    rot = look @ _rotation_between(crop_ray_cv, np.array([0.0, 0.0, 1.0]))
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, position
    return out


@dataclass(frozen=True)
class StereoCamera:
    """Both eyes' intrinsics and poses, and projection of world points into their pixels."""

    world_from_cv: dict[str, np.ndarray]
    intrinsics: dict[str, Intrinsics]

    @classmethod
    def from_layout(cls, layout: Layout, full: bool = False) -> StereoCamera:
        return cls(
            world_from_cv={eye: world_from_eye(eye, layout) for eye in EYES},
            intrinsics={eye: intrinsics(eye, full) for eye in EYES},
        )

    def project(self, eye: str, world_points_m: np.ndarray) -> np.ndarray:
        """(..., 3) world points → (..., 2) pixel (u, v) in that eye; points behind the eye give NaN."""
        pts = np.asarray(world_points_m, dtype=float)
        pose = self.world_from_cv[eye]
        cam = (pts - pose[:3, 3]) @ pose[:3, :3]  # rows: R^T (p - t)
        k = self.intrinsics[eye]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(cam[..., 2] > 1e-9, cam[..., 2], np.nan)
            u = k.fx_px * cam[..., 0] / z + k.cx_px
            v = k.fy_px * cam[..., 1] / z + k.cy_px
        return np.stack([u, v], axis=-1)

    def in_view(self, eye: str, pixel_uv: np.ndarray) -> np.ndarray:
        k = self.intrinsics[eye]
        uv = np.asarray(pixel_uv)
        return (uv[..., 0] >= 0) & (uv[..., 0] < k.width_px) & (uv[..., 1] >= 0) & (uv[..., 1] < k.height_px)
