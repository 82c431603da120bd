"""Rotation matrices ⇄ rotation vectors (UR's rx, ry, rz) ⇄ roll/pitch/yaw, and [x,y,z,rx,ry,rz] ⇄ 4x4.

Every function takes a batch: leading dimensions pass through. Roll/pitch/yaw are extrinsic X-Y-Z angles,
R = Rz(yaw) · Ry(pitch) · Rx(roll), the convention of the paper's 7-D state and of ROS's RPY.
"""

from __future__ import annotations

import numpy as np

from services.kinematics.validate import finite_array

# Below this angle (rad) the closed forms lose digits to cancellation; use their Taylor series instead.
_SMALL_ANGLE_RAD = 1e-4
# Below this cos(pitch) the frame is in gimbal lock (roll and yaw only matter through their sum or
# difference): yaw := 0. Small enough that setting yaw to 0 moves R by no more than rounding.
_GIMBAL_COS = 1e-15


def wrap_angle(angle_rad):
    """Angles wrapped to (-π, π], elementwise (π stays π, -π becomes π)."""
    angle_rad = np.asarray(angle_rad, dtype=np.float64)
    wrapped = np.pi - np.mod(np.pi - angle_rad, 2.0 * np.pi)
    # np.mod may round up to the divisor itself (mod(-1e-17, 2π) == 2π), which would give −π.
    return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)


def skew(v) -> np.ndarray:
    """(..., 3) → (..., 3, 3) cross-product matrices: skew(a) @ b = a × b."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def matrix_from_rotvec(rotvec_rad) -> np.ndarray:
    """Rotation vector (axis · angle, rad; UR's rx, ry, rz) → rotation matrix, by Rodrigues' formula."""
    v = finite_array(rotvec_rad, "rotvec_rad", (3,))
    theta = np.linalg.norm(v, axis=-1)
    small = theta < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, theta)
    t2 = theta * theta
    # R = I + A·K + B·K² with K = skew(v) (not normalised), A = sinθ/θ, B = (1 − cosθ)/θ².
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * (np.sin(0.5 * safe) / safe) ** 2)
    k = skew(v)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def rotvec_from_matrix(rot) -> np.ndarray:
    """Rotation matrix → rotation vector with angle in [0, π] (UR's convention), accurate near 0 and π.

    Near π the axis comes from the symmetric part of R (the skew part vanishes there); elsewhere from the
    skew part. At exactly π both ±axis describe the rotation; the one the skew part leans to is returned.
    """
    r = finite_array(rot, "rot", (3, 3))
    skew_part = np.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], axis=-1
    )  # = 2 sinθ · axis
    sin_t = 0.5 * np.linalg.norm(skew_part, axis=-1)
    cos_t = np.clip(0.5 * (np.trace(r, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    theta = np.arctan2(sin_t, cos_t)

    # Angles below π/2: rotvec = skew_part · θ / (2 sinθ), with the series near 0.
    small = theta < _SMALL_ANGLE_RAD
    safe_sin = np.where(small | (cos_t <= 0.0), 1.0, sin_t)  # this branch is only kept where cosθ > 0
    scale = np.where(small, 0.5 + theta * theta / 12.0, 0.5 * theta / safe_sin)
    near_zero = skew_part * scale[..., None]

    # Angles from π/2 to π: (R + Rᵀ)/2 − cosθ·I = (1 − cosθ)·axis·axisᵀ; take its largest column.
    sym = 0.5 * (r + np.swapaxes(r, -1, -2)) - cos_t[..., None, None] * np.eye(3)
    diag = np.diagonal(sym, axis1=-2, axis2=-1)
    k = np.argmax(diag, axis=-1)
    col = np.take_along_axis(sym, k[..., None, None], axis=-1)[..., 0]
    norm = np.linalg.norm(col, axis=-1, keepdims=True)
    axis = col / np.where(norm > 0.0, norm, 1.0)
    sign = np.where(np.sum(axis * skew_part, axis=-1) < 0.0, -1.0, 1.0)
    near_pi = axis * (sign * theta)[..., None]

    return np.where((cos_t > 0.0)[..., None], near_zero, near_pi)


def matrix_from_rpy(rpy_rad) -> np.ndarray:
    """(roll, pitch, yaw) in rad → R = Rz(yaw) · Ry(pitch) · Rx(roll)."""
    rpy = finite_array(rpy_rad, "rpy_rad", (3,))
    cr, cp, cy = np.cos(rpy[..., 0]), np.cos(rpy[..., 1]), np.cos(rpy[..., 2])
    sr, sp, sy = np.sin(rpy[..., 0]), np.sin(rpy[..., 1]), np.sin(rpy[..., 2])
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def rpy_from_matrix(rot) -> np.ndarray:
    """Rotation matrix → (roll, pitch, yaw), roll and yaw in (-π, π], pitch in [-π/2, π/2].

    Yaw comes first, then roll and pitch from Rz(yaw)ᵀ·R, whose second row has unit length whatever the
    pitch, so the angles rebuild R to rounding even next to gimbal lock (pitch = ±π/2, where yaw := 0).
    """
    r = finite_array(rot, "rot", (3, 3))
    cos_pitch = np.hypot(r[..., 0, 0], r[..., 1, 0])
    yaw = np.where(cos_pitch < _GIMBAL_COS, 0.0, np.arctan2(r[..., 1, 0], r[..., 0, 0]))
    cy, sy = np.cos(yaw), np.sin(yaw)
    # m = Rz(yaw)ᵀ · R = Ry(pitch) · Rx(roll); only the entries used are formed (m00 = cos_pitch ≥ 0).
    m11 = -sy * r[..., 0, 1] + cy * r[..., 1, 1]
    m12 = -sy * r[..., 0, 2] + cy * r[..., 1, 2]
    roll = np.arctan2(-m12, m11)
    pitch = np.arctan2(-r[..., 2, 0], cos_pitch)
    return np.stack([wrap_angle(roll), pitch, wrap_angle(yaw)], axis=-1)


def matrix_from_pose(pose) -> np.ndarray:
    """[x, y, z (m), rx, ry, rz (rad, rotation vector)] → 4x4 transform (UR's pose vector)."""
    p = finite_array(pose, "pose", (6,))
    out = np.zeros((*p.shape[:-1], 4, 4))
    out[..., :3, :3] = matrix_from_rotvec(p[..., 3:])
    out[..., :3, 3] = p[..., :3]
    out[..., 3, 3] = 1.0
    return out


def pose_from_matrix(transform) -> np.ndarray:
    """4x4 transform → [x, y, z (m), rx, ry, rz (rad, rotation vector, angle in [0, π])]."""
    t = finite_array(transform, "transform", (4, 4))
    return np.concatenate([t[..., :3, 3], rotvec_from_matrix(t[..., :3, :3])], axis=-1)
