"""Input checks shared by the kinematics modules: shape, dtype and finiteness, with the input's name."""

from __future__ import annotations

import numpy as np

from services.kinematics.errors import KinematicsInputError

# How far a 4x4 may be from a rigid transform and still be taken as one (rounding in a caller's pipeline).
RIGID_TOL = 1e-6


def finite_array(value, name: str, trailing: tuple[int, ...]) -> np.ndarray:
    """`value` as a float64 array whose last dimensions are `trailing`; raises naming `name` otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise KinematicsInputError(f"{name} must be an array of numbers, got {value!r}") from None
    if arr.ndim < len(trailing) or arr.shape[arr.ndim - len(trailing) :] != trailing:
        want = "(..., " + ", ".join(map(str, trailing)) + ")"
        raise KinematicsInputError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise KinematicsInputError(f"{name} holds NaN or inf: {arr.tolist()}")
    return arr


def rigid_transform(value, name: str) -> np.ndarray:
    """`value` as one 4x4 rigid transform (orthonormal right-handed rotation, bottom row 0 0 0 1)."""
    arr = finite_array(value, name, (4, 4))
    if arr.ndim != 2:
        raise KinematicsInputError(f"{name} must be a single 4x4 transform, got shape {arr.shape}")
    if np.max(np.abs(arr[3] - (0.0, 0.0, 0.0, 1.0))) > RIGID_TOL:
        raise KinematicsInputError(f"{name} bottom row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    rot = arr[:3, :3]
    off = float(np.max(np.abs(rot.T @ rot - np.eye(3))))
    if off > RIGID_TOL or np.linalg.det(rot) < 0:
        raise KinematicsInputError(
            f"{name} rotation part is not a rotation "
            f"(max |RᵀR − I| = {off:.2e}, det = {np.linalg.det(rot):.6f})"
        )
    return arr
