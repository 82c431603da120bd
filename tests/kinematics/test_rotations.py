"""Rotation conversions: round trips, the angles near 0 and π, gimbal lock, and the wrapping rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.kinematics.errors import KinematicsInputError
from services.kinematics.rotations import (
    matrix_from_pose,
    matrix_from_rotvec,
    matrix_from_rpy,
    pose_from_matrix,
    rotvec_from_matrix,
    rpy_from_matrix,
    wrap_angle,
)

PI = math.pi
unit_vectors = (
    st.lists(st.floats(-1, 1), min_size=3, max_size=3)
    .map(np.array)
    .filter(lambda v: np.linalg.norm(v) > 0.1)
    .map(lambda v: v / np.linalg.norm(v))
)
# Angles bunched at the hard places: 0, the series switch-over, and π.
angles = st.one_of(
    st.floats(0.0, PI),
    st.sampled_from([0.0, 1e-12, 1e-8, 9.9e-5, 1e-4, 1.01e-4, PI / 2, PI - 1e-4, PI - 1e-8, PI - 1e-12, PI]),
)


def expm_skew(v: np.ndarray) -> np.ndarray:
    """exp([v]×) by scaling and squaring a Taylor series, independent of Rodrigues' formula."""
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / 2**8
    out, term = np.eye(3), np.eye(3)
    for n in range(1, 20):
        term = term @ k / n
        out = out + term
    for _ in range(8):
        out = out @ out
    return out


def elementary(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out = np.eye(3)
    out[i, i], out[i, j], out[j, i], out[j, j] = c, -s, s, c
    return out


@settings(max_examples=300, deadline=None)
@given(axis=unit_vectors, angle=angles)
def test_rotvec_round_trip_near_zero_and_pi(axis, angle):
    rotvec = axis * angle
    rot = matrix_from_rotvec(rotvec)
    np.testing.assert_allclose(rot, expm_skew(rotvec), atol=1e-13)
    back = rotvec_from_matrix(rot)
    assert np.linalg.norm(back) <= PI + 1e-15
    np.testing.assert_allclose(matrix_from_rotvec(back), rot, atol=1e-14)
    if angle < PI - 1e-6:  # at π, +axis and −axis are the same rotation
        np.testing.assert_allclose(back, rotvec, atol=1e-12)


def test_rotvec_of_a_half_turn_and_of_identity():
    half_turn = np.diag([1.0, -1.0, -1.0])  # π about x: the gripper-down orientation's core
    np.testing.assert_allclose(np.abs(rotvec_from_matrix(half_turn)), [PI, 0.0, 0.0], atol=1e-15)
    np.testing.assert_array_equal(rotvec_from_matrix(np.eye(3)), np.zeros(3))
    # Larger than π is given back as the shorter rotation about the opposite axis.
    np.testing.assert_allclose(
        rotvec_from_matrix(matrix_from_rotvec([0, 0, 4.0])), [0, 0, 4.0 - 2 * PI], atol=1e-14
    )


@settings(max_examples=200, deadline=None)
@given(
    roll=st.floats(-PI + 1e-9, PI),
    pitch=st.floats(-PI / 2 + 1e-6, PI / 2 - 1e-6),
    yaw=st.floats(-PI + 1e-9, PI),
)
def test_rpy_is_extrinsic_xyz_and_round_trips(roll, pitch, yaw):
    rot = matrix_from_rpy([roll, pitch, yaw])
    np.testing.assert_allclose(
        rot, elementary(2, yaw) @ elementary(1, pitch) @ elementary(0, roll), atol=1e-15
    )
    np.testing.assert_allclose(rpy_from_matrix(rot), [roll, pitch, yaw], atol=1e-9)


@pytest.mark.parametrize("pitch", [PI / 2, -PI / 2, PI / 2 - 1e-9, -PI / 2 + 1e-13])
def test_rpy_rebuilds_the_matrix_at_gimbal_lock(pitch):
    rot = matrix_from_rpy([0.7, pitch, -2.0])
    rpy = rpy_from_matrix(rot)
    assert abs(rpy[1]) <= PI / 2 + 1e-15
    np.testing.assert_allclose(matrix_from_rpy(rpy), rot, atol=1e-14)


def test_wrap_angle_keeps_pi_and_maps_minus_pi_to_pi():
    np.testing.assert_allclose(
        wrap_angle([0.0, PI, -PI, 3 * PI, -3 * PI, 2 * PI, 3.1 + 0.1, -4.0]),
        [0.0, PI, PI, PI, PI, 0.0, 3.2 - 2 * PI, -4.0 + 2 * PI],
        atol=1e-15,
    )
    wrapped = wrap_angle(np.linspace(-20, 20, 1001))
    assert np.all(wrapped > -PI) and np.all(wrapped <= PI)


@settings(max_examples=300, deadline=None)
@given(
    turns=st.integers(-5, 5),
    offset=st.one_of(st.floats(-1e-12, 1e-12), st.sampled_from([0.0, 4e-16, -4e-16, 1e-17, -1e-17])),
)
def test_wrap_angle_at_odd_multiples_of_pi(turns, offset):
    angle = (2 * turns + 1) * PI + offset
    wrapped = float(wrap_angle(angle))
    assert -PI < wrapped <= PI
    assert abs(math.remainder(wrapped - angle, 2 * PI)) < 1e-11


def test_pose_vector_round_trips_in_batches():
    rng = np.random.default_rng(5)
    poses = np.concatenate([rng.uniform(-1, 1, (4, 2, 3)), rng.uniform(-1.8, 1.8, (4, 2, 3))], axis=-1)
    transforms = matrix_from_pose(poses)
    assert transforms.shape == (4, 2, 4, 4)
    np.testing.assert_array_equal(transforms[..., 3, :], np.broadcast_to([0, 0, 0, 1.0], (4, 2, 4)))
    np.testing.assert_allclose(pose_from_matrix(transforms), poses, atol=1e-13)
    np.testing.assert_allclose(transforms[1, 0, :3, :3], matrix_from_rotvec(poses[1, 0, 3:]), atol=0)


def test_bad_shapes_and_values_are_refused_by_name():
    with pytest.raises(KinematicsInputError, match=r"rotvec_rad must have shape \(\.\.\., 3\)"):
        matrix_from_rotvec([1.0, 2.0])
    with pytest.raises(KinematicsInputError, match="pose holds NaN"):
        matrix_from_pose([0, 0, 0, 0, float("nan"), 0])
    with pytest.raises(KinematicsInputError, match="rot"):
        rpy_from_matrix(np.eye(4))
