"""Pose helpers for scripted motion: building tip frames, minimum-jerk interpolation, rotations about axes."""

from __future__ import annotations

import numpy as np

from services.kinematics.rotations import matrix_from_rotvec, rotvec_from_matrix


def frame(position_m, x_axis, z_axis) -> np.ndarray:
    """4x4 pose with the given z axis and x axis (x is made orthogonal to z)."""
    z = np.asarray(z_axis, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_axis, dtype=float)
    x = x - np.dot(x, z) * z
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    out[:3, 3] = position_m
    return out


def min_jerk(s: float) -> float:
    """Minimum-jerk phase 0 → 1 for s in [0, 1] (zero velocity and acceleration at both ends)."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def interpolate(start: np.ndarray, end: np.ndarray, s: float) -> np.ndarray:
    """Pose a fraction s of the way from start to end: straight line and shortest rotation."""
    out = np.eye(4)
    out[:3, 3] = start[:3, 3] + s * (end[:3, 3] - start[:3, 3])
    delta = rotvec_from_matrix(start[:3, :3].T @ end[:3, :3])
    out[:3, :3] = start[:3, :3] @ matrix_from_rotvec(s * delta)
    return out


def rotate_about_axis(
    pose: np.ndarray, point_m: np.ndarray, axis: np.ndarray, angle_rad: float
) -> np.ndarray:
    """The pose turned by angle_rad about the line through point_m along axis (right-handed)."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    rot = matrix_from_rotvec(axis * angle_rad)
    out = np.eye(4)
    out[:3, :3] = rot @ pose[:3, :3]
    out[:3, 3] = point_m + rot @ (pose[:3, 3] - point_m)
    return out
