"""Closed-form inverse kinematics of the UR family (the 8-solution derivation for its geometry).

Geometry used (standard DH, UR tables): joints 2, 3, 4 are parallel, so the arm works in a plane that sits
d4 from the base axis; the wrist point o5 = p_flange − d6·z_flange lies in that plane. So
  q1 from  o5 · z1 = d4                         (2 branches: shoulder left/right),
  q5 from  p_flange · z1 = d4 + d6·cos q5        (2 branches: wrist up/down),
  q6 from  x6 · z1 = s5·c6,  y6 · z1 = −s5·s6,
  q2, q3, q4 from the planar 2-link arm reaching o4 inside frame 1   (2 branches: elbow up/down),
with z1 = (sin q1, −cos q1, 0) the direction of the parallel axes. Each solution is then polished by Newton
steps on the geometric Jacobian.

A pose that is singular on any branch raises SingularPoseError, even where other branches are regular:
there the solutions form a continuum or merge, and a robot should not be sent through it.

Tolerance: every returned solution satisfies ‖p_fk − p‖ ≤ IK_TOLERANCE m and the angle of R_fkᵀ·R is
≤ IK_TOLERANCE rad (checked, not assumed). A configuration counts as singular when the sine that vanishes
there (sin q5 for the wrist, sin q3 for the elbow, sin of the shoulder angle) is below SINGULAR_SIN_TOL.
"""

from __future__ import annotations

import math

import numpy as np

from services.kinematics.dh import UR5, DHTable
from services.kinematics.errors import (
    KinematicsError,
    KinematicsInputError,
    SingularPoseError,
    UnreachablePoseError,
)
from services.kinematics.fk import as_table, check_q, fk_flange, jacobian, link_transforms
from services.kinematics.rotations import rotvec_from_matrix, wrap_angle
from services.kinematics.tool import GRIPPER_TIP_FROM_FLANGE_M, tip_from_flange
from services.kinematics.validate import rigid_transform

IK_TOLERANCE = 1e-9  # m and rad: the most a returned solution's FK may miss the asked pose by
SINGULAR_SIN_TOL = 1e-6  # |sin| of the vanishing angle below which a configuration is singular
REACH_SLACK_M = 1e-9  # a pose this far beyond a workspace boundary is taken as on it (rounding), not beyond
_NEWTON_STEPS = 3
_UR_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


def _check_ur_geometry(robot: DHTable) -> None:
    d, a, alpha = robot.as_arrays()
    if (
        np.max(np.abs(alpha - _UR_ALPHA)) > 1e-12
        or np.any(a[[0, 3, 4, 5]] != 0.0)
        or np.any(d[[1, 2]] != 0.0)
        or a[1] == 0.0
        or a[2] == 0.0
        or d[5] == 0.0
    ):
        raise KinematicsError(f"closed-form IK needs the UR geometry; table {robot.name!r} does not have it")


def _solve(base_from_flange: np.ndarray, robot: DHTable) -> list[np.ndarray]:
    """All analytic solutions, unpolished, in the order shoulder ±, wrist ±, elbow ±.

    Raises SingularPoseError when any branch is singular (there the set of solutions is a continuum, or
    two branches merge), and UnreachablePoseError when no branch reaches the pose.
    """
    d, a, _ = robot.as_arrays()
    d4, d6, a2, a3 = d[3], d[5], a[1], a[2]
    t = base_from_flange
    x6, y6, p6 = t[:3, 0], t[:3, 1], t[:3, 3]
    p5 = p6 - d6 * t[:3, 2]

    radius = math.hypot(p5[0], p5[1])
    if radius < abs(d4) - REACH_SLACK_M or radius == 0.0:
        raise UnreachablePoseError(
            f"pose unreachable: the wrist centre is {radius:.4f} m from the base axis, inside the shoulder "
            f"offset d4 = {abs(d4):.4f} m that the arm cannot come closer than"
        )
    shoulder = math.acos(min(1.0, d4 / radius))
    if math.sin(shoulder) < SINGULAR_SIN_TOL:
        raise SingularPoseError(
            "pose is singular: shoulder singularity (the wrist centre lies on the shoulder cylinder of "
            f"radius d4 = {abs(d4):.4f} m, where q1's two branches merge)"
        )
    phi = math.atan2(p5[1], p5[0])

    reach_out, reach_in = abs(a2) + abs(a3), abs(abs(a2) - abs(a3))
    found: list[np.ndarray] = []
    misses_m: list[float] = []  # signed distance past the outer (> 0) or inner (< 0) reach, per branch
    for q1 in (phi + shoulder + math.pi / 2, phi - shoulder + math.pi / 2):
        s1, c1 = math.sin(q1), math.cos(q1)
        c5 = np.clip((p6[0] * s1 - p6[1] * c1 - d4) / d6, -1.0, 1.0)
        if math.sqrt(1.0 - c5 * c5) < SINGULAR_SIN_TOL:
            raise SingularPoseError(
                f"pose is singular: wrist singularity (sin q5 = {math.sqrt(1.0 - c5 * c5):.1e} on the "
                f"shoulder branch q1 = {float(wrap_angle(q1)):.4f} rad: axes 4 and 6 align, so q4 and q6 "
                "are not unique)"
            )
        for q5 in (math.acos(c5), -math.acos(c5)):
            s5 = math.sin(q5)
            q6 = math.atan2((-y6[0] * s1 + y6[1] * c1) / s5, (x6[0] * s1 - x6[1] * c1) / s5)
            links = link_transforms([q1, 0.0, 0.0, 0.0, q5, q6], robot)
            link1_from_link4 = (
                _rigid_inverse(links[0]) @ t @ _rigid_inverse(links[5]) @ _rigid_inverse(links[4])
            )
            px, py = link1_from_link4[0, 3], link1_from_link4[1, 3]
            rho = math.hypot(px, py)  # shoulder (joint 2) → wrist (joint 4) in the arm plane
            if rho > reach_out + REACH_SLACK_M:
                misses_m.append(rho - reach_out)
                continue
            if rho < reach_in - REACH_SLACK_M:
                misses_m.append(rho - reach_in)
                continue
            c3 = np.clip((rho * rho - a2 * a2 - a3 * a3) / (2.0 * a2 * a3), -1.0, 1.0)
            if math.sqrt(1.0 - c3 * c3) < SINGULAR_SIN_TOL:
                raise SingularPoseError(
                    "pose is singular: elbow singularity (the arm is fully "
                    f"{'stretched' if c3 > 0 else 'folded'}: shoulder-to-wrist distance {rho:.4f} m, where "
                    "the elbow branches merge)"
                )
            q234 = math.atan2(link1_from_link4[1, 0], link1_from_link4[0, 0])
            for q3 in (math.acos(c3), -math.acos(c3)):
                q2 = math.atan2(py, px) - math.atan2(a3 * math.sin(q3), a2 + a3 * c3)
                found.append(np.array([q1, q2, q3, q234 - q2 - q3, q5, q6]))
    if not found:
        worst_m = min(misses_m, key=abs)
        if worst_m > 0:
            raise UnreachablePoseError(
                f"pose unreachable: the wrist (joint 4) would be {reach_out + worst_m:.4f} m from the "
                f"shoulder (joint 2), beyond the arm's reach |a2| + |a3| = {reach_out:.4f} m "
                f"by {worst_m:.4f} m"
            )
        raise UnreachablePoseError(
            f"pose unreachable: the wrist (joint 4) would be {reach_in + worst_m:.4f} m from the shoulder "
            f"(joint 2), closer than the folded arm's ||a2| − |a3|| = {reach_in:.4f} m"
        )
    return found


def _rigid_inverse(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def _residual(q: np.ndarray, base_from_flange: np.ndarray, robot: DHTable) -> np.ndarray:
    """[position error (m), rotation error (rad, base frame)] of FK(q) against the target."""
    got = fk_flange(q, robot)
    err_rot = rotvec_from_matrix(base_from_flange[:3, :3] @ got[:3, :3].T)
    return np.concatenate([base_from_flange[:3, 3] - got[:3, 3], err_rot])


def _polish(q: np.ndarray, base_from_flange: np.ndarray, robot: DHTable) -> np.ndarray:
    """Newton steps on the Jacobian, then a check that the solution meets IK_TOLERANCE."""
    q = q.copy()
    for _ in range(_NEWTON_STEPS):
        err = _residual(q, base_from_flange, robot)
        if np.max(np.abs(err)) < 1e-13:
            break
        q = q + np.linalg.lstsq(jacobian(q, robot), err, rcond=None)[0]
    err = _residual(q, base_from_flange, robot)
    miss_m, miss_rad = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
    if not (np.all(np.isfinite(q)) and miss_m <= IK_TOLERANCE and miss_rad <= IK_TOLERANCE):
        raise SingularPoseError(
            f"IK solution {np.round(q, 6).tolist()} misses the pose by {miss_m:.1e} m / {miss_rad:.1e} rad "
            f"(tolerance {IK_TOLERANCE:.0e}): the pose is numerically too close to a singularity"
        )
    return q


def _shift_into_limits(q: np.ndarray, target: np.ndarray, robot: DHTable) -> np.ndarray | None:
    """Each joint moved by multiples of 2π to be nearest `target` within the robot's limits; None if a
    joint has no such value."""
    out = np.empty(6)
    for j in range(6):
        k0 = round((target[j] - q[j]) / (2.0 * math.pi))
        # k0 first, so that a tie (q = π against a target of 0) keeps the value as given.
        options = [q[j] + 2.0 * math.pi * k for k in (k0, k0 - 1, k0 + 1, k0 - 2, k0 + 2)]
        inside = [v for v in options if robot.q_min_rad[j] <= v <= robot.q_max_rad[j]]
        if not inside:
            return None
        out[j] = min(inside, key=lambda v, j=j: abs(v - target[j]))
    return out


def _no_solution_in_limits(robot: DHTable) -> UnreachablePoseError:
    return UnreachablePoseError(f"pose unreachable: no IK solution lies within {robot.name}'s joint limits")


def ik_all(base_from_flange, robot: DHTable | str = UR5) -> list[np.ndarray]:
    """Every joint solution (up to 8, each (6,) rad) that puts the flange at base_from_flange.

    Order: shoulder ±, wrist ±, elbow ±. Angles are wrapped to (-π, π] (shifted by 2π only where a joint's
    limits need it); solutions outside the limits are left out. Raises SingularPoseError when the pose is
    singular on any branch (or, as a guard, when a solution cannot be polished to IK_TOLERANCE),
    UnreachablePoseError when no solution exists.
    """
    robot = as_table(robot)
    _check_ur_geometry(robot)
    target = rigid_transform(base_from_flange, "base_from_flange")
    solutions = []
    for q in _solve(target, robot):
        q = _shift_into_limits(wrap_angle(_polish(q, target, robot)), np.zeros(6), robot)
        if q is not None:
            solutions.append(q)
    if not solutions:
        raise _no_solution_in_limits(robot)
    return solutions


def ik_nearest(base_from_flange, q_seed, robot: DHTable | str = UR5) -> np.ndarray:
    """The joint solution (6,) rad nearest q_seed (Euclidean in joint space), each joint shifted by 2π
    multiples to be nearest the seed within the limits.

    Raises as ik_all does. A pose singular on a branch far from the seed raises too: near a singularity
    the branches are not told apart safely, and a robot should not be sent there.
    """
    robot = as_table(robot)
    _check_ur_geometry(robot)
    target = rigid_transform(base_from_flange, "base_from_flange")
    seed = check_q(q_seed, "q_seed")
    if seed.shape != (6,):
        raise KinematicsInputError(f"q_seed must have shape (6,), got {seed.shape}")
    best: tuple[float, np.ndarray] | None = None
    for q in _solve(target, robot):
        shifted = _shift_into_limits(q, seed, robot)
        if shifted is None:
            continue
        dist = float(np.linalg.norm(shifted - seed))
        if best is None or dist < best[0]:
            best = (dist, shifted)
    if best is None:
        raise _no_solution_in_limits(robot)
    return _polish(best[1], target, robot)


def _flange_target(base_from_tip, tip_from_flange_m: float) -> np.ndarray:
    return rigid_transform(base_from_tip, "base_from_tip") @ tip_from_flange(tip_from_flange_m)


def ik_tip_all(
    base_from_tip, robot: DHTable | str = UR5, tip_from_flange_m: float = GRIPPER_TIP_FROM_FLANGE_M
) -> list[np.ndarray]:
    """ik_all for a gripper-tip pose (the tip sits tip_from_flange_m along the flange z axis)."""
    return ik_all(_flange_target(base_from_tip, tip_from_flange_m), robot)


def ik_tip_nearest(
    base_from_tip,
    q_seed,
    robot: DHTable | str = UR5,
    tip_from_flange_m: float = GRIPPER_TIP_FROM_FLANGE_M,
) -> np.ndarray:
    """ik_nearest for a gripper-tip pose."""
    return ik_nearest(_flange_target(base_from_tip, tip_from_flange_m), q_seed, robot)
