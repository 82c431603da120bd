"""servoL for the simulated arms: tip-pose targets → IK nearest the last command → joint servo references.

Like a UR controller executing servoL, each control tick (default 100 Hz) solves the arm's closed-form IK
for the commanded tip pose, seeded by the previous joint command so the arm never jumps branch, and the
joint servos then track a straight line in joint space from the previous command to the new one over the
tick, with its velocity fed forward. Used by both variants: on the master the same servos stand for the
demonstrator's hand moving the passive, gravity-balanced master (see demonstrator.py).
"""

from __future__ import annotations

import numpy as np

from services.kinematics.dh import table
from services.kinematics.errors import KinematicsError
from services.kinematics.ik import ik_tip_nearest
from services.sim.world import SimWorld

# A joint command further than this from the previous one in one tick is refused as a branch flip.
MAX_JOINT_STEP_RAD = 0.35


class ServoError(RuntimeError):
    """A commanded pose cannot be executed (unreachable, singular or a jump across IK branches)."""


class JointSegment:
    """Straight-line joint references between two ticks, sampled at physics rate."""

    def __init__(self, q_rad: np.ndarray, t_s: float) -> None:
        self.q_from = self.q_to = np.asarray(q_rad, dtype=float).copy()
        self.t_from, self.duration_s = t_s, 1.0

    def retarget(self, q_to_rad: np.ndarray, t_s: float, duration_s: float) -> None:
        self.q_from = self.position_at(t_s)
        self.q_to = np.asarray(q_to_rad, dtype=float).copy()
        self.t_from, self.duration_s = t_s, duration_s

    def position_at(self, t_s: float) -> np.ndarray:
        """q_ref at time t_s (a new array): at(t_s)[0] without the velocity."""
        s = (t_s - self.t_from) / self.duration_s
        if s >= 1.0:
            return self.q_to.copy()
        return self.q_from + max(s, 0.0) * (self.q_to - self.q_from)

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(q_ref, qdot_ref) at time t_s; holds q_to after the segment ends."""
        s = (t_s - self.t_from) / self.duration_s
        if s >= 1.0:
            return self.q_to.copy(), np.zeros_like(self.q_to)
        s = max(s, 0.0)
        velocity = (self.q_to - self.q_from) / self.duration_s
        return self.q_from + s * (self.q_to - self.q_from), velocity


class CartesianServo:
    """One arm's servoL: command(world_from_tip) at each control tick, apply() at each physics step."""

    def __init__(self, world: SimWorld, arm: str, period_s: float = 0.01) -> None:
        self.world, self.arm, self.period_s = world, arm, period_s
        self.robot = table(world.config.robot)
        self.base_from_world = np.linalg.inv(world.world_from_base(arm))
        self.segment = JointSegment(world.joint_angles_rad(arm), world.time_s)
        self._last_pose: np.ndarray | None = None
        self.q_command = world.joint_angles_rad(arm)

    def command_joints(self, q_rad: np.ndarray) -> None:
        """Move to joint angles over the next tick (replay of joint-space commands)."""
        self.q_command = np.asarray(q_rad, dtype=float).copy()
        self.segment.retarget(self.q_command, self.world.time_s, self.period_s)

    def command(self, world_from_tip: np.ndarray) -> np.ndarray:
        """Move the tip to this pose over the next tick; returns the joint command."""
        if self._last_pose is not None and np.array_equal(world_from_tip, self._last_pose):
            self.segment.retarget(self.q_command, self.world.time_s, self.period_s)
            return self.q_command.copy()
        try:
            q = ik_tip_nearest(self.base_from_world @ world_from_tip, self.q_command, self.robot)
        except KinematicsError as err:
            raise ServoError(f"{self.arm} arm cannot reach the commanded tip pose: {err}") from err
        step = float(np.max(np.abs(q - self.q_command)))
        if step > MAX_JOINT_STEP_RAD:
            raise ServoError(f"{self.arm} arm: IK jumped {step:.2f} rad in one tick (branch flip), refused")
        self._last_pose = np.array(world_from_tip, copy=True)
        self.command_joints(q)
        return q.copy()

    def apply(self) -> None:
        """Set the joint servo references for the current physics step."""
        q_ref, qdot_ref = self.segment.at(self.world.time_s)
        self.world.set_joint_targets(self.arm, q_ref, qdot_ref)
