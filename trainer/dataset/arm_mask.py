"""Painting the arms out of the stereo views by their kinematics, the same way for the master and the robot.

The visual gap between a demonstration and the robot is mostly the arms: the master's thin links and the
operator's hand and forearm on its handle against the UR5's thick links and wrist. Both arms have the UR5's
DH table, so their joint angles say where the links are; projected with the stereo camera, a set of
capsules around each arm, from the base to the F/T sensor, covers the master's links and hand as well as
the UR5's, and the masked pixels get one grey on both sides of the gap. What stays visible is what the
two share: the gripper below the F/T sensor, the bottle, the cap, the table.

    mask = profile.arm_mask                                # trainer.profiles
    if mask.applies_to(subtask):
        frames = mask.apply(frames, q_rad, state7)         # (N, E, 3, S, S) uint8, (N, 2, 6), (N, 2, 7)

The capsules are the UR5's link and housing sizes (services.sim.arm_mjcf.ROBOT_STYLE) and the hand's
reach around the handle (services.sim.human_mjcf), each grown by `margin_m`: the master's encoders do not
see its 1-2 cm of gravity sag, so its links are that far from where their angles put them. A capsule
projects to the hull of its two ends' discs (radius scaled by each end's depth), which is what is painted.
Ours, not the paper's (the paper relies on the gaze alone to suppress the gap).
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from services.kinematics.dh import UR5
from services.kinematics.fk import joint_frames
from services.kinematics.state import tip_from_state7
from services.kinematics.tool import tip_from_flange
from services.sim.arm_mjcf import ROBOT_STYLE, ROD_LENGTH_M
from services.sim.camera import EYES, GLOBAL_VIEW_PX, StereoCamera
from services.sim.layout import ARMS, Layout

_CHUNK = 64  # frames whose capsules are projected at once
_RIM = np.stack([np.cos(t := np.linspace(0.0, 2 * np.pi, 24, endpoint=False)), np.sin(t)], axis=-1)
_SHIFT = 4  # OpenCV's fractional bits: 1/16 px
_SUBPIXEL = 1 << _SHIFT
_NEAR_M = 0.02  # the eyes' near plane

# The operator's hand around the master's handle and the forearm behind it, in the flange frame
# (z along the tool; services.sim.human_mjcf builds them): (from, to, radius), metres. The hand reaches
# 4-6 cm from the handle's axis between 4 cm above the flange and the F/T sensor; the forearm runs
# 27 cm back and up from the wrist. The thumb's tip reaches a little further (a sliver of it shows: 0.1 %
# of the view, tests/sim/test_render_cli.py), which is left as the versions were trained.
HAND_CAPSULES_M = (
    ((-0.012, 0.0, -0.025), (-0.012, 0.0, ROD_LENGTH_M - 0.03), 0.055),
    ((-0.04, 0.0, -0.03), (-0.1615, 0.0, -0.2703), 0.035),
)


@dataclass(frozen=True)
class ArmMask:
    """Which subtasks' views are masked (none: off), how much every capsule is grown, the grey."""

    subtasks: tuple[str, ...] = ()
    margin_m: float = 0.01
    grey: int = 128

    def __post_init__(self) -> None:
        if not (0.0 <= self.margin_m < 0.2 and 0 <= self.grey <= 255):
            raise ValueError(f"bad arm mask {self}")

    @property
    def enabled(self) -> bool:
        return bool(self.subtasks)

    def applies_to(self, subtask: str) -> bool:
        return subtask in self.subtasks

    def to_config(self) -> dict:
        """What a version's config keeps, so the robot masks its views as the training data was."""
        out = asdict(self)
        out["subtasks"] = list(self.subtasks)
        return out

    @classmethod
    def from_config(cls, config: dict | None) -> ArmMask:
        """The mask of a version's config (absent: versions trained before it, no mask)."""
        if not config:
            return cls()
        return cls(
            subtasks=tuple(config.get("subtasks", ())),
            margin_m=float(config.get("margin_m", cls.margin_m)),
            grey=int(config.get("grey", cls.grey)),
        )

    def pixels(
        self, q_rad: np.ndarray, state7: np.ndarray, size: int, layout: Layout | None = None
    ) -> np.ndarray:
        """(N, 2, 6) joint angles and (N, 2, 7) calibrated tip states of [left, right] → (N, E, size, size)
        bool: True where an arm is."""
        layout, cam = (
            (layout, StereoCamera.from_layout(layout)) if layout is not None else _default_geometry()
        )
        q, s7 = np.asarray(q_rad, dtype=float), np.asarray(state7, dtype=float)
        out = np.zeros((len(q), len(EYES), size, size), dtype=bool)
        for lo in range(0, len(q), _CHUNK):
            a, b, r = world_capsules(q[lo : lo + _CHUNK], s7[lo : lo + _CHUNK], self.margin_m, layout)
            out[lo : lo + _CHUNK] = rasterise(a, b, r, size, cam)
        return out

    def apply(
        self, frames: np.ndarray, q_rad: np.ndarray, state7: np.ndarray, layout: Layout | None = None
    ) -> np.ndarray:
        """(N, E, 3, S, S) uint8 views and the (N, 2, 6) joint angles and (N, 2, 7) calibrated tip states
        they were taken at → a masked copy."""
        frames = np.asarray(frames)
        if (
            frames.ndim != 5
            or frames.shape[:2] != (len(q_rad), len(EYES))
            or frames.shape[3] != frames.shape[4]
        ):
            raise ValueError(f"frames {frames.shape} do not match joint angles {np.shape(q_rad)}")
        masked = self.pixels(q_rad, state7, frames.shape[-1], layout)  # (N, E, S, S)
        out = frames.copy()
        out.transpose(0, 1, 3, 4, 2)[masked] = self.grey
        return out


@functools.cache
def _default_geometry() -> tuple[Layout, StereoCamera]:
    """The default layout and its camera, built once: the robot masks a view every control step."""
    layout = Layout()
    return layout, StereoCamera.from_layout(layout)


def _points(frame: np.ndarray, local: np.ndarray) -> np.ndarray:
    """(N, 4, 4) frames and (3,) or (N, 3) local points → (N, 3) world points."""
    return (
        np.einsum("nij,nj->ni", frame[:, :3, :3], np.broadcast_to(local, (len(frame), 3))) + frame[:, :3, 3]
    )


def world_capsules(q_rad: np.ndarray, state7: np.ndarray, margin_m: float, layout: Layout):
    """(N, 2, 6) joint angles, (N, 2, 7) calibrated tip states → capsule ends a, b (N, K, 3) in the world and
    radii (K,), grown by margin_m: per arm the base, each link's housing (along its joint axis) and tube (to
    the next joint), and the hand.

    The shoulder and elbow frames come from the joint angles, the wrist's (frames 3-6) from the calibrated
    tip: the master's sag bends its upper arm and forearm, which its encoders do not see, but not its wrist,
    and the calibration puts the tip where it really is (on the robot both are the same pose). So the mask
    sits on the gripper the same way on both sides of the gap; the forearm's tube takes up the difference."""
    if q_rad.ndim != 3 or q_rad.shape[1:] != (len(ARMS), 6) or not np.isfinite(q_rad).all():
        raise ValueError(f"joint angles must be finite, shaped (N, 2, 6); got {q_rad.shape}")
    if state7.shape != (len(q_rad), len(ARMS), 7) or not np.isfinite(state7).all():
        raise ValueError(f"tip states must be finite, shaped ({len(q_rad)}, 2, 7); got {state7.shape}")
    style = ROBOT_STYLE
    starts, ends, radii = [], [], []
    for k, arm in enumerate(ARMS):
        world_from_base = layout.world_from_base(arm)
        fk = joint_frames(q_rad[:, k], UR5)  # 7 × (N, 4, 4), base frame
        base_from_tip, _ = tip_from_state7(state7[:, k])
        calibrated_flange = base_from_tip @ tip_from_flange()
        to_calibrated = calibrated_flange @ np.linalg.inv(fk[6])  # FK's flange → the calibrated one
        frames = [world_from_base @ f for f in fk[:3]] + [world_from_base @ to_calibrated @ f for f in fk[3:]]
        starts.append(_points(frames[0], np.zeros(3)))
        ends.append(_points(frames[0], np.array([0.0, 0.0, 0.04])))
        radii.append(0.075)
        for i in range(6):
            half = style.joint_radius_m * (1.1 if i < 3 else 0.9)
            starts.append(_points(frames[i], np.array([0.0, 0.0, -half])))
            ends.append(_points(frames[i], np.array([0.0, 0.0, half])))
            radii.append(style.joint_radius_m)
            starts.append(frames[i][:, :3, 3])
            ends.append(frames[i + 1][:, :3, 3])
            radii.append(style.link_radius_m)
        for p, q, radius in HAND_CAPSULES_M:
            starts.append(_points(frames[6], np.asarray(p)))
            ends.append(_points(frames[6], np.asarray(q)))
            radii.append(radius)
    return np.stack(starts, axis=1), np.stack(ends, axis=1), np.asarray(radii) + margin_m


def rasterise(a: np.ndarray, b: np.ndarray, radius_m: np.ndarray, size: int, cam: StereoCamera) -> np.ndarray:
    """Capsules (N, K, 3), (N, K, 3), (K,) → (N, E, size, size) bool in each eye's view at size² (the
    256² global view scaled): each capsule painted as the convex hull of its two ends' projected discs
    (radius scaled by each end's depth), filled by OpenCV at 1/16 px; a pixel is inside when its centre is."""
    import cv2

    scale = size / GLOBAL_VIEW_PX
    out = np.zeros((a.shape[0], len(EYES), size, size), dtype=np.uint8)
    for e, eye in enumerate(EYES):
        pose, k = cam.world_from_cv[eye], cam.intrinsics[eye]
        ends = np.stack([a, b], axis=2)  # (N, K, 2, 3)
        depth = (ends - pose[:3, 3]) @ pose[:3, 2]  # (N, K, 2)
        # A capsule reaching behind the eye is cut at the near plane; one wholly behind it is not drawn.
        drawn = (depth >= _NEAR_M).any(axis=2)
        for end, other in ((0, 1), (1, 0)):
            behind = depth[..., end] < _NEAR_M
            f = np.where(
                behind,
                (_NEAR_M - depth[..., end])
                / np.where(behind & drawn, depth[..., other] - depth[..., end], 1.0),
                0.0,
            )
            ends[..., end, :] += f[..., None] * (ends[..., other, :] - ends[..., end, :])
            depth[..., end] = np.where(behind & drawn, _NEAR_M, depth[..., end])
        centres = cam.project(eye, ends)  # (N, K, 2, 2)
        radii = k.fx_px * radius_m[:, None] / np.maximum(depth, _NEAR_M)  # (N, K, 2)
        rims = centres[..., None, :] + radii[..., None, None] * _RIM  # (N, K, 2, R, 2)
        # OpenCV's pixel (i, j) has its centre at (i, j); ours at (i + 0.5, j + 0.5). Fixed point: 4 bits.
        fixed = np.nan_to_num((rims * scale - 0.5) * _SUBPIXEL).clip(-(2**28), 2**28)
        fixed = np.round(fixed).reshape(*rims.shape[:2], -1, 2).astype(np.int32)
        for n in range(a.shape[0]):
            canvas = out[n, e]
            for j in np.flatnonzero(drawn[n]):
                cv2.fillConvexPoly(canvas, cv2.convexHull(fixed[n, j]), 1, cv2.LINE_8, _SHIFT)
    return out.astype(bool)
