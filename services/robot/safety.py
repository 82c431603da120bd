"""The safety rules, as pure functions: whatever a policy outputs, no command exceeds these limits.

Every rule has a name; a rule that changes or refuses a command reports its name, and the robot counts
it (InterventionCounter → RobotStatus.interventions):

    invalid_action          a NaN/inf or wrong-shape action or target: refused, every arm holds
    clamp_position_step     the tip moves at most max_step_m per control step (the vector is shortened)
    clamp_orientation_step  the tip turns at most max_step_rad per step (the rotation is shortened)
    clamp_gripper_step      the opening changes at most max_gripper_step_m per step
    clamp_gripper_range     the opening stays in [gripper_min_m, gripper_max_m]
    workspace               the tip stays inside the arm's workspace box (base frame)
    ik_failure              no joint solution for the target (unreachable, singular): the arm holds
    joint_limit             the solution nearest the last command leaves the joint limits: the arm holds
    joint_step              the solution is more than max_joint_step_rad from the last command on some
                            joint: the step is shortened (halved up to JOINT_STEP_HALVINGS times) until no
                            joint moves more; if even the shortest step jumps (an IK branch flip, a
                            singularity), the arm holds
    stale_observation       the observation is older than max_observation_age_s: hold
    stale_wrench            the F/T rows are that old, in a subtask whose networks read them: hold
    stalled_policy          no new command for stall_periods control periods: hold
    protective_stop         the controller stopped an arm: hold until a person clears it

Steps are measured from the last command actually sent (the servo reference), so a policy can neither
jump nor wind up. The orders of the rules matter and are fixed: range and workspace first, then the step
limits, so a target outside the box is first pulled in and then approached at the step speed; from inside
the box, every result stays inside (the box is convex, the step is a shortened segment).

Default workspace boxes are in each arm's base frame (UR base, DH frame 0) of the simulated layout
(services/sim/layout.py: bases at y = ±0.34 m, z = 0.76 m, yawed by π): they are the world boxes
    left   x 0.28..0.62, y -0.15..0.30, z 0.86..1.15 m (over the bottle, cap height ≈ 0.92-0.94 m)
    right  x 0.28..0.60, y -0.35..0.08, z 0.78..1.00 m (beside the bottle, grasp height ≈ 0.81 m)
with the table top at 0.75 m. A real cell sets its own in [robot.safety] (base frames of its arms).
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from services.kinematics.dh import DHTable
from services.kinematics.errors import KinematicsError
from services.kinematics.ik import ik_tip_nearest
from services.kinematics.rotations import (
    matrix_from_rotvec,
    matrix_from_rpy,
    rotvec_from_matrix,
    rpy_from_matrix,
)
from services.kinematics.state import tip_from_state7

RULES: tuple[str, ...] = (
    "invalid_action",
    "clamp_position_step",
    "clamp_orientation_step",
    "clamp_gripper_step",
    "clamp_gripper_range",
    "workspace",
    "ik_failure",
    "joint_limit",
    "joint_step",
    "stale_observation",
    "stale_wrench",
    "stalled_policy",
    "protective_stop",
)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in an arm's base frame, m."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        if (
            len(self.min_m) != 3
            or len(self.max_m) != 3
            or any(
                not (math.isfinite(lo) and math.isfinite(hi) and lo < hi)
                for lo, hi in zip(self.min_m, self.max_m, strict=True)
            )
        ):
            raise ValueError(f"a workspace box needs finite min < max on x, y, z; got {self}")

    def contains(self, p: np.ndarray, tol: float = 1e-9) -> bool:
        return bool(np.all(p >= np.asarray(self.min_m) - tol) and np.all(p <= np.asarray(self.max_m) + tol))

    def clip(self, p: np.ndarray) -> np.ndarray:
        return np.clip(p, self.min_m, self.max_m)


def _default_boxes() -> dict[str, Box]:
    return {
        "left": Box((-0.62, 0.04, 0.10), (-0.28, 0.49, 0.39)),
        "right": Box((-0.60, -0.42, 0.02), (-0.28, 0.01, 0.24)),
    }


TWO_PI = 2.0 * math.pi
JOINT_STEP_HALVINGS = 4
ROUNDING = 1e-12  # a step this close to its limit is at the limit (a clamped step re-checked is not clamped)


@dataclass(frozen=True)
class SafetyLimits:
    """Per control step (10 Hz by default) unless the name says otherwise."""

    # The scripted demonstrator's fastest per 0.1 s: 0.031 m, 0.39 rad (Rotate strokes), 0.026 m of
    # gripper, 0.39 rad on a joint. Its strokes run at ~65 % speed here; the UR5 backend's servo loop caps
    # the joints further (services.robot.ur5: 1.5 rad/s, 8 rad/s²).
    max_step_m: float = 0.035  # 0.35 m/s at 10 Hz
    max_step_rad: float = 0.25  # 2.5 rad/s
    max_gripper_step_m: float = 0.03  # 0.3 m/s
    gripper_min_m: float = 0.0
    gripper_max_m: float = 0.085
    workspace: dict[str, Box] = field(default_factory=_default_boxes)
    # UR5 joints turn ±2π; the elbow is kept off its self-collision range.
    joint_min_rad: tuple[float, ...] = (-TWO_PI, -TWO_PI, -2.9, -TWO_PI, -TWO_PI, -TWO_PI)
    joint_max_rad: tuple[float, ...] = (TWO_PI, TWO_PI, 2.9, TWO_PI, TWO_PI, TWO_PI)
    max_joint_step_rad: float = 0.25  # 2.5 rad/s at 10 Hz (a UR5 joint: 3.14 rad/s)
    max_observation_age_s: float = 0.2  # two control periods at 10 Hz
    stall_periods: float = 2.0

    def __post_init__(self) -> None:
        positive = ("max_step_m", "max_step_rad", "max_gripper_step_m", "max_joint_step_rad")
        for name in (*positive, "max_observation_age_s", "stall_periods"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"safety limit {name} must be a positive number, got {v}")
        if not self.gripper_min_m < self.gripper_max_m:
            raise ValueError("gripper_min_m must be below gripper_max_m")
        if len(self.joint_min_rad) != 6 or len(self.joint_max_rad) != 6:
            raise ValueError("joint limits need six values each")


# -- inputs ------------------------------------------------------------------------------------------


def invalid_vector(value: object, shape: tuple[int, ...]) -> str:
    """Why `value` is not a finite float array of `shape` ("" when it is)."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return f"not numeric ({type(value).__name__})"
    if a.shape != shape:
        return f"shape {a.shape}, expected {shape}"
    if not np.all(np.isfinite(a)):
        return "holds NaN or inf"
    return ""


# -- Cartesian clamps --------------------------------------------------------------------------------


def limit_rotation(r_from: np.ndarray, r_to: np.ndarray, max_rad: float) -> tuple[np.ndarray, bool]:
    """r_to, or the rotation max_rad of the way from r_from towards it (same axis); and whether clamped."""
    relative = rotvec_from_matrix(r_from.T @ r_to)
    angle = float(np.linalg.norm(relative))
    if angle <= max_rad + ROUNDING:
        return r_to, False
    return r_from @ matrix_from_rotvec(relative * (max_rad / angle)), True


def clamp_target(
    prev7: np.ndarray, target7: np.ndarray, limits: SafetyLimits, arm: str
) -> tuple[np.ndarray, list[str]]:
    """The target made safe against the previous command: (state7, names of the rules that acted).

    prev7 and target7 are finite (7,) state7 vectors (check with invalid_vector first)."""
    prev7 = np.asarray(prev7, dtype=float)
    out = np.array(target7, dtype=float)
    why: list[str] = []
    # Gripper: range, then step.
    g = float(np.clip(out[6], limits.gripper_min_m, limits.gripper_max_m))
    if g != out[6]:
        why.append("clamp_gripper_range")
    prev_g = float(np.clip(prev7[6], limits.gripper_min_m, limits.gripper_max_m))
    dg = g - prev_g
    if abs(dg) > limits.max_gripper_step_m + ROUNDING:
        g = prev_g + math.copysign(limits.max_gripper_step_m, dg)
        why.append("clamp_gripper_step")
    out[6] = g
    # Position: workspace box, then step.
    box = limits.workspace.get(arm)
    p = out[:3]
    if box is not None and not box.contains(p):
        p = box.clip(p)
        why.append("workspace")
    step = p - prev7[:3]
    dist = float(np.linalg.norm(step))
    if dist > limits.max_step_m + ROUNDING:
        p = prev7[:3] + step * (limits.max_step_m / dist)
        why.append("clamp_position_step")
    out[:3] = p
    # Orientation: step.
    r_prev = matrix_from_rpy(prev7[3:6])
    r, clamped = limit_rotation(r_prev, matrix_from_rpy(out[3:6]), limits.max_step_rad)
    if clamped:
        out[3:6] = rpy_from_matrix(r)
        why.append("clamp_orientation_step")
    return out, why


def rotation_angle(rpy_a: np.ndarray, rpy_b: np.ndarray) -> float:
    """Angle of the rotation between two roll/pitch/yaw orientations, rad."""
    return float(np.linalg.norm(rotvec_from_matrix(matrix_from_rpy(rpy_a).T @ matrix_from_rpy(rpy_b))))


# -- joints ------------------------------------------------------------------------------------------


def resolve_joints(
    base_from_tip: np.ndarray, q_prev: np.ndarray, robot: DHTable, limits: SafetyLimits
) -> tuple[np.ndarray, str]:
    """(q, "") — the IK solution nearest the last joint command — or (q_prev, rule) when the target has no
    solution (ik_failure), leaves the joint limits (joint_limit) or is a jump (joint_step)."""
    try:
        q = ik_tip_nearest(base_from_tip, q_prev, robot)
    except KinematicsError:
        return np.array(q_prev, dtype=float), "ik_failure"
    if np.any(q < np.asarray(limits.joint_min_rad)) or np.any(q > np.asarray(limits.joint_max_rad)):
        return np.array(q_prev, dtype=float), "joint_limit"
    if float(np.max(np.abs(q - q_prev))) > limits.max_joint_step_rad:
        return np.array(q_prev, dtype=float), "joint_step"
    return q, ""


def shorten_step(prev7: np.ndarray, target7: np.ndarray, fraction: float) -> np.ndarray:
    """The state `fraction` of the way from prev7 to target7: straight in position, along the shortest
    rotation in orientation; the gripper goes all the way (it needs no joints)."""
    out = np.array(target7, dtype=float)
    out[:3] = prev7[:3] + fraction * (target7[:3] - prev7[:3])
    r_prev = matrix_from_rpy(prev7[3:6])
    relative = rotvec_from_matrix(r_prev.T @ matrix_from_rpy(target7[3:6]))
    out[3:6] = rpy_from_matrix(r_prev @ matrix_from_rotvec(fraction * relative))
    return out


def resolve_step(
    prev7: np.ndarray, target7: np.ndarray, q_prev: np.ndarray, robot: DHTable, limits: SafetyLimits
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(state7 sent, joints, rules): the target's joint solution, the step shortened when a joint would
    move too far (joint_step), or prev7 and q_prev when there is no acceptable solution (the arm holds)."""
    q, why = resolve_joints(tip_from_state7(target7)[0], q_prev, robot, limits)
    if not why:
        return target7, q, []
    if why == "joint_step":
        for k in range(1, JOINT_STEP_HALVINGS + 1):
            shorter = shorten_step(prev7, target7, 0.5**k)
            q, again = resolve_joints(tip_from_state7(shorter)[0], q_prev, robot, limits)
            if not again:
                return shorter, q, ["joint_step"]
            if again != "joint_step":
                why = again
                break
    held = np.concatenate([prev7[:6], target7[6:]])
    return held, np.array(q_prev, dtype=float), [why]


def limit_joint_step(q_from: np.ndarray, q_to: np.ndarray, max_rad: float) -> np.ndarray:
    """q_to with each joint at most max_rad from q_from (the servo loop's rate limit)."""
    return np.asarray(q_from) + np.clip(np.asarray(q_to) - np.asarray(q_from), -max_rad, max_rad)


# -- time ---------------------------------------------------------------------------------------------


def is_stale(observation_ns: int, now_ns: int, limits: SafetyLimits) -> bool:
    """The observation is older than the limit (a camera or a reader that stopped delivering)."""
    return now_ns - observation_ns > limits.max_observation_age_s * 1e9


def is_stalled(last_command_ns: int, now_ns: int, period_s: float, limits: SafetyLimits) -> bool:
    """No command for stall_periods control periods (the policy or its process stopped)."""
    return now_ns - last_command_ns > limits.stall_periods * period_s * 1e9


# -- counting -----------------------------------------------------------------------------------------


class InterventionCounter:
    """How many times each rule acted (a rule acting on both arms in one step counts once). The control
    loop counts; the status thread reads snapshots."""

    def __init__(self) -> None:
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()

    def count(self, rules: Iterable[str]) -> None:
        rules = list(dict.fromkeys(rules))
        unknown = [r for r in rules if r not in RULES]
        if unknown:
            raise ValueError(f"unknown safety rule {unknown[0]!r}")
        with self._lock:
            for rule in rules:
                self._counts[rule] += 1

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def __getitem__(self, rule: str) -> int:
        return self._counts[rule]

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
