"""Least-squares calibration between paired poses, as in the paper's Calibration section.

Position and orientation are fitted separately: a homogeneous 4×4 A_p with [p_dst; 1] ≈ A_p·[p_src; 1]
(an affine map: it absorbs gravity sag that grows with reach), and a 3×3 A_o with R_dst ≈ A_o·R_src.
Both are ordinary linear least squares; the fitted A_o is replaced by its nearest rotation (SVD projection)
so that A_o·R stays a rotation. The result is the artifact's ArmCalibration.

Which poses are paired is the caller's choice. In the paper the master's motion-captured pose is paired
with the robot's; in the simulator (services/sim/calibration_session.py) the twin shares the master's base
frames and has exact kinematics, so the pose the robot must take is the master's true (mocap) pose, and the
fit maps FK(master encoders) onto it.
"""

from __future__ import annotations

import numpy as np

from services.calibration.artifact import ArmCalibration, CalibrationError

MIN_PAIRS = 8


def _check_pairs(
    src: np.ndarray, dst: np.ndarray, trailing: tuple[int, ...], name: str
) -> tuple[np.ndarray, np.ndarray]:
    src, dst = np.asarray(src, dtype=float), np.asarray(dst, dtype=float)
    if src.shape != dst.shape or src.ndim != 1 + len(trailing) or src.shape[1:] != trailing:
        raise CalibrationError(
            f"{name}: need two (n, {', '.join(map(str, trailing))}) arrays of the same shape, "
            f"got {src.shape} and {dst.shape}"
        )
    if len(src) < MIN_PAIRS:
        raise CalibrationError(f"{name}: need at least {MIN_PAIRS} pairs, got {len(src)}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise CalibrationError(f"{name}: pairs hold NaN or inf")
    return src, dst


def fit_position(src_m, dst_m) -> np.ndarray:
    """A_p (4×4, last row 0 0 0 1) minimising Σ‖A_p·[src; 1] − [dst; 1]‖²."""
    src, dst = _check_pairs(src_m, dst_m, (3,), "positions")
    x = np.column_stack([src, np.ones(len(src))])
    if np.linalg.matrix_rank(x) < 4:
        raise CalibrationError("positions: the source points are coplanar, an affine map is not determined")
    a_p = np.eye(4)
    a_p[:3] = np.linalg.lstsq(x, dst, rcond=None)[0].T
    return a_p


def fit_orientation(src_rot, dst_rot) -> np.ndarray:
    """A_o (3×3) minimising Σ‖A_o·R_src − R_dst‖_F² over the pairs.

    The normal equations are A_o·Σ R_src R_srcᵀ = Σ R_dst R_srcᵀ; with rotations Σ R_src R_srcᵀ = n·I.
    """
    src, dst = _check_pairs(src_rot, dst_rot, (3, 3), "orientations")
    gram = np.einsum("nij,nkj->ik", src, src)
    return np.einsum("nij,nkj->ik", dst, src) @ np.linalg.inv(gram)


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation matrix closest to m in the Frobenius norm."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def fit(src_poses, dst_poses) -> ArmCalibration:
    """Fit one arm's A_p and A_o from paired 4×4 poses (n, 4, 4), so that dst ≈ calibration.apply(src).

    A_o is stored as the rotation nearest the least-squares fit, so calibrated orientations stay rotations.
    """
    src, dst = _check_pairs(src_poses, dst_poses, (4, 4), "poses")
    a_o = nearest_rotation(fit_orientation(src[:, :3, :3], dst[:, :3, :3]))
    return ArmCalibration(a_p=fit_position(src[:, :3, 3], dst[:, :3, 3]), a_o=a_o)
