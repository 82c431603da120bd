"""Closed-form IK: FK(IK(pose)) = pose, every branch found, the nearest-seed choice, and the failures."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from services.kinematics.dh import UR5, UR5E
from services.kinematics.errors import (
    KinematicsError,
    KinematicsInputError,
    SingularPoseError,
    UnreachablePoseError,
)
from services.kinematics.fk import fk_flange, fk_tip, jacobian
from services.kinematics.ik import IK_TOLERANCE, ik_all, ik_nearest, ik_tip_all, ik_tip_nearest
from services.kinematics.rotations import matrix_from_pose

PI = math.pi
joint_vectors = st.lists(st.floats(-PI, PI), min_size=6, max_size=6).map(np.array)


def angle_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Largest per-joint difference, as angles (2π apart counts as equal)."""
    return float(np.max(np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))))


def regular(q: np.ndarray, robot=UR5) -> bool:
    """Well away from every singularity: the Jacobian's smallest singular value is not small."""
    return float(np.linalg.svd(jacobian(q, robot), compute_uv=False)[-1]) > 1e-2


def assert_reaches(q: np.ndarray, target: np.ndarray, robot=UR5) -> None:
    got = fk_flange(q, robot)
    assert np.all(np.isfinite(q))
    assert np.linalg.norm(got[:3, 3] - target[:3, 3]) <= IK_TOLERANCE
    # ‖ΔR‖ bounds the rotation angle: ‖R1 − R2‖_F = 2√2·sin(θ/2).
    assert np.linalg.norm(got[:3, :3] - target[:3, :3]) <= IK_TOLERANCE


@settings(max_examples=150, deadline=None)
@given(q=joint_vectors, robot=st.sampled_from([UR5, UR5E]))
def test_every_solution_reaches_the_pose_and_the_original_is_among_them(q, robot):
    assume(regular(q, robot))
    target = fk_flange(q, robot)
    solutions = ik_all(target, robot)
    assert 1 <= len(solutions) <= 8
    for sol in solutions:
        assert sol.shape == (6,)
        assert np.all(sol > -PI) and np.all(sol <= PI)
        assert_reaches(sol, target, robot)
    assert min(angle_gap(sol, q) for sol in solutions) < 1e-8
    # The branches are distinct configurations.
    for i, a in enumerate(solutions):
        for b in solutions[i + 1 :]:
            assert angle_gap(a, b) > 1e-6


EIGHT_WAY_Q = np.array([0.4, -1.6, 1.3, -1.4, -1.5, 0.6])  # a configuration whose pose all 8 branches reach


def test_a_regular_pose_has_all_eight_solutions():
    q = EIGHT_WAY_Q
    solutions = ik_all(fk_flange(q))
    assert len(solutions) == 8
    assert len({tuple(np.round(np.sign(s[[4, 2]]))) for s in solutions}) == 4  # wrist ± × elbow ±


@settings(max_examples=100, deadline=None)
@given(q=joint_vectors, noise=st.lists(st.floats(-1e-3, 1e-3), min_size=6, max_size=6).map(np.array))
def test_ik_nearest_returns_the_seeds_solution(q, noise):
    assume(regular(q))
    target = fk_flange(q)
    # Only when the seed is clearly nearer q's branch than any other branch.
    others = [s for s in ik_all(target) if angle_gap(s, q) > 1e-8]
    assume(all(np.linalg.norm(np.angle(np.exp(1j * (s - q)))) > 0.05 for s in others))
    got = ik_nearest(target, q + noise)
    np.testing.assert_allclose(got, q, atol=1e-8)
    assert_reaches(got, target)


def test_ik_nearest_shifts_joints_by_two_pi_towards_the_seed():
    q = np.array([-2.5, -1.2, 1.3, -1.7, -1.4, 2.9])
    turns = np.array([2 * PI, 0, 0, 2 * PI, 0, -2 * PI])
    got = ik_nearest(fk_flange(q), q + turns + 0.01)
    np.testing.assert_allclose(got, q + turns, atol=1e-8)
    # A seed whose shifted joint would leave the ±2π limits gets the nearest value inside them.
    got = ik_nearest(fk_flange(q), q + np.array([0, 0, 0, -2 * PI, 0, 0]))
    np.testing.assert_allclose(got, q, atol=1e-8)
    assert np.all(np.abs(got) <= 2 * PI)


def test_tip_variants_use_the_gripper_tip():
    q = np.array([1.1, -0.9, 1.7, -2.2, -1.5, 0.3])
    base_from_tip = fk_tip(q)
    assert min(angle_gap(s, q) for s in ik_tip_all(base_from_tip)) < 1e-8
    np.testing.assert_allclose(ik_tip_nearest(base_from_tip, q + 0.01), q, atol=1e-8)
    longer = fk_tip(q, UR5, 0.25)
    np.testing.assert_allclose(ik_tip_nearest(longer, q, UR5, 0.25), q, atol=1e-8)
    # The same pose read as a flange pose needs other joints.
    assert min(angle_gap(s, q) for s in ik_all(base_from_tip)) > 1e-3


def test_a_pose_two_metres_away_is_unreachable_with_distances():
    target = matrix_from_pose([2.0, 0.0, 0.3, PI, 0.0, 0.0])
    with pytest.raises(UnreachablePoseError, match=r"beyond the arm's reach \|a2\| \+ \|a3\| = 0\.8173 m"):
        ik_all(target)
    with pytest.raises(UnreachablePoseError):
        ik_nearest(target, np.zeros(6))


def test_a_wrist_centre_on_the_base_axis_is_unreachable():
    target = matrix_from_pose([0.0, 0.0, 0.4 + UR5.d_m[5], 0.0, 0.0, 0.0])  # flange z up, wrist on z axis
    with pytest.raises(UnreachablePoseError, match="base axis"):
        ik_all(target)


def shoulder_singular_q() -> list[float]:
    """q4 puts the wrist centre straight above joint 2: in-plane offset a2·c2 + a3·c23 + d5·s234 = 0."""
    q2, q3 = -PI / 2 - 0.3, 0.6
    a2, a3, d5 = UR5.a_m[1], UR5.a_m[2], UR5.d_m[4]
    q234 = math.asin(-(a2 * math.cos(q2) + a3 * math.cos(q2 + q3)) / d5)
    return [0.3, q2, q3, q234 - q2 - q3, 1.0, 0.4]


@pytest.mark.parametrize(
    ("q", "which"),
    [
        ([0.3, -1.2, 1.1, -1.5, 0.0, 0.4], "wrist"),  # q5 = 0: axes 4 and 6 aligned
        ([0.3, -1.2, 1.1, -1.5, PI, 0.4], "wrist"),
        ([0.3, -1.2, 0.0, -1.5, 1.0, 0.4], "elbow"),  # arm fully stretched
        (shoulder_singular_q(), "shoulder"),
    ],
)
def test_singular_poses_say_which_singularity(q, which):
    target = fk_flange(np.array(q))
    with pytest.raises(SingularPoseError, match=which):
        ik_all(target)
    with pytest.raises(SingularPoseError, match=which):
        ik_nearest(target, np.array(q))


@settings(max_examples=200, deadline=None)
@given(
    xyz=st.lists(st.floats(-1.2, 1.2), min_size=3, max_size=3),
    rotvec=st.lists(st.floats(-PI, PI), min_size=3, max_size=3),
)
def test_arbitrary_poses_give_solutions_or_a_kinematics_error_never_nan(xyz, rotvec):
    target = matrix_from_pose(xyz + rotvec)
    try:
        solutions = ik_all(target)
    except (UnreachablePoseError, SingularPoseError):
        return
    assert solutions
    for sol in solutions:
        assert_reaches(sol, target)


def test_joint_limits_filter_and_shift_the_solutions():
    q = EIGHT_WAY_Q
    target = fk_flange(q)
    elbow_up_only = dataclasses.replace(UR5, q_min_rad=(-PI, -PI, 0.0, -PI, -PI, -PI), q_max_rad=(PI,) * 6)
    solutions = ik_all(target, elbow_up_only)
    assert len(solutions) == 4 and all(s[2] >= 0.0 for s in solutions)
    positive_base = dataclasses.replace(UR5, q_min_rad=(0.0,) + (-2 * PI,) * 5, q_max_rad=(2 * PI,) * 6)
    assert all(0.0 <= s[0] <= 2 * PI for s in ik_all(target, positive_base))
    no_room = dataclasses.replace(UR5, q_min_rad=(3.0,) + (-2 * PI,) * 5, q_max_rad=(3.01,) + (2 * PI,) * 5)
    with pytest.raises(UnreachablePoseError, match="joint limits"):
        ik_all(target, no_room)


@pytest.mark.parametrize(
    ("pose", "needle"),
    [
        (np.eye(3), r"shape \(\.\.\., 4, 4\)"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "not a rotation"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "not a rotation"),
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "bottom row"),
    ],
)
def test_bad_poses_are_refused_by_name(pose, needle):
    with pytest.raises(KinematicsInputError, match=needle) as err:
        ik_all(pose)
    assert "base_from_flange" in str(err.value)
    with pytest.raises(KinematicsInputError, match="base_from_tip"):
        ik_tip_all(pose)


def test_bad_seed_and_non_ur_geometry_are_refused():
    target = fk_flange(np.array([0.4, -1.2, 1.3, -1.7, -1.4, 0.6]))
    with pytest.raises(KinematicsInputError, match="q_seed"):
        ik_nearest(target, np.zeros(5))
    with pytest.raises(KinematicsInputError, match="q_seed"):
        ik_nearest(target, np.zeros((2, 6)))
    puma_like = dataclasses.replace(UR5, name="other", a_m=(0.1, -0.425, -0.39225, 0.0, 0.0, 0.0))
    with pytest.raises(KinematicsError, match="UR geometry"):
        ik_all(target, puma_like)
