"""Forward kinematics against values worked out by hand and an independent product-of-exponentials model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.kinematics.dh import UR5, UR5E, table
from services.kinematics.errors import KinematicsInputError
from services.kinematics.fk import fk_flange, fk_tip, jacobian, joint_frames
from services.kinematics.tool import GRIPPER_TIP_FROM_FLANGE_M

PI = math.pi
joint_vectors = st.lists(st.floats(-2 * PI, 2 * PI), min_size=6, max_size=6).map(np.array)


def poe_flange(q: np.ndarray, robot) -> np.ndarray:
    """base_from_flange by products of exponentials; axes and points read off the zero pose by hand."""
    d1, d4, d5, d6 = robot.d_m[0], robot.d_m[3], robot.d_m[4], robot.d_m[5]
    a2, a3 = robot.a_m[1], robot.a_m[2]
    down, back = (0.0, 0.0, -1.0), (0.0, -1.0, 0.0)  # at q = 0, axes 2, 3, 4, 6 point along −y
    axes = [(0.0, 0.0, 1.0), back, back, back, down, back]
    points = [
        (0.0, 0.0, 0.0),
        (0.0, 0.0, d1),
        (a2, 0.0, d1),
        (a2 + a3, 0.0, d1),
        (a2 + a3, -d4, d1),
        (a2 + a3, -d4, d1 - d5),
    ]
    home = np.array(
        [[1.0, 0.0, 0.0, a2 + a3], [0.0, 0.0, -1.0, -(d4 + d6)], [0.0, 1.0, 0.0, d1 - d5], [0, 0, 0, 1.0]]
    )
    out = np.eye(4)
    for w, p, angle in zip(axes, points, q, strict=True):
        w, p = np.array(w), np.array(p)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        rot = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
        screw = np.eye(4)
        screw[:3, :3], screw[:3, 3] = rot, (np.eye(3) - rot) @ p  # rotation about the line through p
        out = out @ screw
    return out @ home


def test_dh_tables_hold_the_published_values():
    assert UR5.d_m == (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
    assert UR5.a_m == (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
    assert UR5E.d_m == (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
    assert UR5E.a_m == (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
    assert table("UR5e") is UR5E


def test_ur5_zero_pose_by_hand():
    expected = np.array(
        [
            [1.0, 0.0, 0.0, -0.425 - 0.39225],
            [0.0, 0.0, -1.0, -(0.10915 + 0.0823)],
            [0.0, 1.0, 0.0, 0.089159 - 0.09465],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    np.testing.assert_allclose(fk_flange(np.zeros(6)), expected, atol=1e-12)


@pytest.mark.parametrize(
    ("q", "xyz", "rot"),
    [
        # Shoulder lifted by −π/2: the upper arm and forearm point straight up.
        (
            [0, -PI / 2, 0, 0, 0, 0],
            [-0.09465, -0.19145, 0.089159 + 0.81725],
            [[0, 1, 0], [0, 0, -1], [-1, 0, 0]],
        ),
        # Base turned by π/2: the zero pose rotated about z, (x, y) → (−y, x).
        ([PI / 2, 0, 0, 0, 0, 0], [0.19145, -0.81725, -0.005491], [[0, 0, 1], [1, 0, 0], [0, 1, 0]]),
        # Wrist 2 by π/2 turns the last two links about −z through the wrist-1 point.
        (
            [0, 0, 0, 0, PI / 2, 0],
            [-0.81725 - 0.0823, -0.10915, -0.005491],
            [[0, 0, -1], [-1, 0, 0], [0, 1, 0]],
        ),
    ],
)
def test_ur5_hand_derived_configurations(q, xyz, rot):
    base_from_flange = fk_flange(np.array(q))
    np.testing.assert_allclose(base_from_flange[:3, 3], xyz, atol=1e-9)
    np.testing.assert_allclose(base_from_flange[:3, :3], rot, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(q=joint_vectors, robot=st.sampled_from([UR5, UR5E]))
def test_fk_matches_product_of_exponentials(q, robot):
    np.testing.assert_allclose(fk_flange(q, robot), poe_flange(q, robot), atol=1e-12)


def test_batches_match_single_evaluations():
    rng = np.random.default_rng(3)
    q = rng.uniform(-PI, PI, size=(3, 4, 6))
    batch = fk_tip(q)
    assert batch.shape == (3, 4, 4, 4)
    for i in range(3):
        for j in range(4):
            np.testing.assert_allclose(batch[i, j], fk_tip(q[i, j]), atol=1e-15)
    assert jacobian(q).shape == (3, 4, 6, 6)


def test_joint_frames_chain_the_links():
    q = np.array([0.3, -1.1, 1.4, -0.7, 1.2, 0.4])
    frames = joint_frames(q)
    assert len(frames) == 7
    np.testing.assert_array_equal(frames[0], np.eye(4))
    np.testing.assert_allclose(frames[6], fk_flange(q), atol=1e-15)
    # Joint 6 turns the flange about frames[5]'s z: the flange origin lies d6 along it.
    np.testing.assert_allclose(frames[6][:3, 3] - frames[5][:3, 3], UR5.d_m[5] * frames[5][:3, 2], atol=1e-12)
    # Joints 2, 3, 4 are parallel.
    for i in (2, 3):
        np.testing.assert_allclose(frames[i][:3, 2], frames[1][:3, 2], atol=1e-12)


def test_tip_lies_along_the_flange_z_axis():
    q = np.array([0.5, -1.0, 1.0, -1.5, -1.5, 0.2])
    flange, tip = fk_flange(q), fk_tip(q)
    np.testing.assert_allclose(tip[:3, :3], flange[:3, :3], atol=0)
    np.testing.assert_allclose(
        tip[:3, 3] - flange[:3, 3], GRIPPER_TIP_FROM_FLANGE_M * flange[:3, 2], atol=1e-15
    )
    np.testing.assert_allclose(fk_tip(q, tip_from_flange_m=0.0), flange, atol=0)


@settings(max_examples=50, deadline=None)
@given(q=joint_vectors, tip_m=st.sampled_from([0.0, GRIPPER_TIP_FROM_FLANGE_M]))
def test_jacobian_matches_finite_differences(q, tip_m):
    h = 1e-6
    j = jacobian(q, UR5, tip_m)
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        plus, minus = fk_tip(q + dq, UR5, tip_m), fk_tip(q - dq, UR5, tip_m)
        np.testing.assert_allclose(j[:3, i], (plus[:3, 3] - minus[:3, 3]) / (2 * h), atol=1e-8)
        # dR · Rᵀ = [ω]× for a small joint step.
        w = (plus[:3, :3] - minus[:3, :3]) / (2 * h) @ fk_tip(q, UR5, tip_m)[:3, :3].T
        np.testing.assert_allclose(j[3:, i], [w[2, 1], w[0, 2], w[1, 0]], atol=1e-8)


@pytest.mark.parametrize(
    ("q", "needle"),
    [([0.0] * 5, "shape"), ([0, 0, 0, float("nan"), 0, 0], "NaN"), (["a"] * 6, "numbers")],
)
def test_bad_joint_vectors_are_refused_by_name(q, needle):
    with pytest.raises(KinematicsInputError, match=needle) as err:
        fk_flange(q)
    assert "q_rad" in str(err.value)
    assert isinstance(err.value, ValueError)


def test_robot_by_name_and_unknown_name():
    q = np.array([0.1, -0.4, 0.6, 0.2, 0.9, -0.3])
    np.testing.assert_array_equal(fk_flange(q, "ur5e"), fk_flange(q, UR5E))
    with pytest.raises(KinematicsInputError, match="ur10"):
        fk_flange(q, "ur10")
    with pytest.raises(KinematicsInputError, match="tip_from_flange_m"):
        fk_tip(q, UR5, float("inf"))
