"""The master's deflection (the kinematic gap) and its least-squares calibration (calibration/fit.py)."""

from __future__ import annotations

import numpy as np
import pytest

from services.calibration.artifact import CalibrationError
from services.calibration.fit import fit, fit_orientation, fit_position, nearest_rotation
from services.kinematics.rotations import matrix_from_rotvec
from services.sim.layout import ARMS


@pytest.fixture
def session(calibration_session):
    return calibration_session


def test_deflection_puts_fk_of_the_encoders_1_to_2_cm_off_mostly_in_z(session) -> None:
    errors = [session.error_before_m[arm] for arm in ARMS]
    assert 0.01 <= np.mean(errors) <= 0.02, errors
    for arm in ARMS:
        assert 0.008 <= session.error_before_m[arm] <= 0.022
        # FK(encoders) sits above the sagging tip: the error is almost all +z.
        assert session.error_before_z_m[arm] > 0.9 * session.error_before_m[arm]


def test_the_fitted_calibration_removes_most_of_the_gap(session) -> None:
    for arm in ARMS:
        assert session.error_after_m[arm] < 0.2 * session.error_before_m[arm]
        assert session.error_after_m[arm] < 0.002
        a_o = session.calibration[arm].a_o
        np.testing.assert_allclose(a_o @ a_o.T, np.eye(3), atol=1e-9)


def test_fit_recovers_a_known_affine_map_and_rotation() -> None:
    rng = np.random.default_rng(0)
    a_p = np.eye(4)
    a_p[:3, :3] = np.eye(3) + 0.02 * rng.normal(size=(3, 3))
    a_p[:3, 3] = (0.01, -0.02, 0.015)
    a_o = matrix_from_rotvec([0.01, -0.02, 0.03])
    src = np.tile(np.eye(4), (30, 1, 1))
    src[:, :3, 3] = rng.uniform(-0.5, 0.5, (30, 3))
    src[:, :3, :3] = matrix_from_rotvec(rng.normal(0, 0.5, (30, 3)))
    dst = src.copy()
    dst[:, :3, 3] = src[:, :3, 3] @ a_p[:3, :3].T + a_p[:3, 3]
    dst[:, :3, :3] = a_o @ src[:, :3, :3]
    cal = fit(src, dst)
    np.testing.assert_allclose(cal.a_p, a_p, atol=1e-12)
    np.testing.assert_allclose(cal.a_o, a_o, atol=1e-12)
    np.testing.assert_allclose(cal.apply(src[4]), dst[4], atol=1e-12)


def test_orientation_fit_is_the_least_squares_solution_and_projects_to_a_rotation() -> None:
    rng = np.random.default_rng(1)
    src = matrix_from_rotvec(rng.normal(0, 0.7, (50, 3)))
    dst = matrix_from_rotvec([0.05, 0.0, -0.02]) @ src + rng.normal(0, 0.01, (50, 3, 3))
    raw = fit_orientation(src, dst)
    # Normal equations of min Σ‖A·S − D‖²: the gradient vanishes at the fit.
    np.testing.assert_allclose(np.einsum("nij,nkj->ik", raw @ src - dst, src), 0.0, atol=1e-9)
    rot = nearest_rotation(raw)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) > 0


def test_fit_refuses_pairs_that_cannot_determine_it() -> None:
    with pytest.raises(CalibrationError, match="at least"):
        fit_position(np.zeros((3, 3)), np.zeros((3, 3)))
    flat = np.column_stack([np.arange(10.0), np.arange(10.0) ** 2, np.zeros(10)])
    with pytest.raises(CalibrationError, match="coplanar"):
        fit_position(flat, flat)
    with pytest.raises(CalibrationError, match="same shape"):
        fit(np.zeros((10, 4, 4)), np.zeros((9, 4, 4)))
