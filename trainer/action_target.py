"""What a subtask's action nets learn to predict, and how the robot turns a prediction back into a step.

Two choices per subtask, both "delta" (the paper's) unless the profile says otherwise:

    gripper  "delta": the gripper's Δ to the next step.
             "target" (ours, Profile.gripper_targets): the opening to command next; the robot turns it back
             into a Δ against the opening it commands now.
    pose     "delta": the pose's Δ to the next step (position and the state frame's angles).
             "goal" (ours, Profile.pose_targets): the offset from this step's pose to the pose the subtask
             ends in (GraspCap: the grasp, held while the fingers close), or to the pose
             Profile.goal_horizon_s later when that comes first; the robot moves along it at most
             `goal_step_m` per step, and onto it once it is closer than that.

Why try the gripper target (cpu profile, GraspCap, 120 demonstrations): the demonstrator hovers 30 mm above
the cap, pre-closes, descends, then closes, so the gripper's Δ is 0 on most of the local net's steps and
-6..-9 mm on a few. A regression of that Δ from the fovea predicted a small closing (-1..-3 mm) on every
step from the hand-over on, and the robot, adding it up, closed its fingers on the cap's rim 10-20 mm above
the demonstrator's grasp. An opening to command does not add up. Measured (GraspCap from the hand-over, 50
trials, Δ / target on the same split): 8/17, 10/10 and, on 240 demonstrations, 22/8: the target traded
grasps on the rim for time-outs beside the cap, and the spread between runs outweighs it.

Why try the goal (GraspCap): the demonstrator's hand stops, waits, speeds up and slows down along
min-jerk segments, so the same view and state precede a fast step in one demonstration and a pause in
another, and a regression of the per-step Δ learns their mean: steps of 2-3 mm where the hand moved 8-14
mm, and where a step's direction is uncertain, a shorter one. Where the grasp is, seen from a view and a
state, has one answer whatever the hand's timing was; the speed becomes the robot's (`goal_step_m`).

The target keeps the 7-D layout, so normalisation, losses and state noise (trainer.dataset.augment) are
unchanged: a perturbed state keeps the same next state and the same goal, each a Δ from the new state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from services.kinematics.state import action7

GRIPPER_MODES = ("delta", "target")
POSE_MODES = ("delta", "goal")
GRIPPER = 6  # the gripper's slot in the 7-D state and action
POSE = slice(0, 6)
DEFAULT_GOAL_STEP_M = 0.01


@dataclass(frozen=True)
class ActionTarget:
    gripper: str = "delta"
    pose: str = "delta"
    goal_step_m: float = DEFAULT_GOAL_STEP_M  # "goal": the most the tip moves towards it in one step
    goal_horizon_s: float | None = None  # "goal": the pose this far ahead, or the subtask's last (None)

    def __post_init__(self) -> None:
        if self.gripper not in GRIPPER_MODES:
            raise ValueError(f"unknown gripper mode {self.gripper!r}; known: {', '.join(GRIPPER_MODES)}")
        if self.pose not in POSE_MODES:
            raise ValueError(f"unknown pose mode {self.pose!r}; known: {', '.join(POSE_MODES)}")
        if not self.goal_step_m > 0:
            raise ValueError(f"the goal step must be positive, got {self.goal_step_m} m")
        if self.goal_horizon_s is not None and not self.goal_horizon_s > 0:
            raise ValueError(f"the goal horizon must be positive, got {self.goal_horizon_s} s")

    @property
    def learnt(self) -> tuple[str, str, float | None]:
        """What the nets learn (the goal step is the robot's speed, not something learnt)."""
        return self.gripper, self.pose, self.goal_horizon_s if self.pose == "goal" else None

    def network_target(self, state7: np.ndarray, delta7: np.ndarray, goal7: np.ndarray | None) -> np.ndarray:
        """(..., 7) raw state, Δ to the next step and offset to the subtask's last pose (needed for "goal")
        → what the nets learn (a copy)."""
        out = np.array(delta7, dtype=np.float64, copy=True)
        if self.gripper == "target":
            out[..., GRIPPER] += np.asarray(state7, dtype=np.float64)[..., GRIPPER]
        if self.pose == "goal":
            if goal7 is None:
                raise ValueError("a goal target needs the offset to the subtask's last pose")
            out[..., POSE] = np.asarray(goal7, dtype=np.float64)[..., POSE]
        return out

    def step(self, state7: np.ndarray, predicted7: np.ndarray) -> np.ndarray:
        """The inverse on the robot: a net's raw (denormalised) output for one state → the Δ action."""
        out = np.array(predicted7, dtype=np.float64, copy=True)
        if self.gripper == "target":
            out[..., GRIPPER] -= np.asarray(state7, dtype=np.float64)[..., GRIPPER]
        if self.pose == "goal":
            distance = np.linalg.norm(out[..., :3], axis=-1, keepdims=True)
            out[..., POSE] *= np.minimum(1.0, self.goal_step_m / np.maximum(distance, 1e-12))
        return out

    def config(self) -> dict[str, Any]:
        """What a policy version records of it (trainer.policy)."""
        return {
            "gripper": self.gripper,
            "pose": self.pose,
            "goal_step_m": self.goal_step_m,
            "goal_horizon_s": self.goal_horizon_s,
        }

    @classmethod
    def from_config(cls, spec: dict[str, Any]) -> ActionTarget:
        """From a version's subtask entry; versions from before a choice existed predict its Δ."""
        return cls(
            spec.get("gripper", "delta"),
            spec.get("pose", "delta"),
            spec.get("goal_step_m", DEFAULT_GOAL_STEP_M),
            spec.get("goal_horizon_s"),
        )


def goal_offsets(state7: np.ndarray, last7: np.ndarray) -> np.ndarray:
    """(N, 7) states and the state each is headed for ((7,) or (N, 7)) → the offsets, angles wrapped."""
    state = np.asarray(state7, dtype=np.float64)
    return action7(state, np.broadcast_to(np.asarray(last7, dtype=np.float64), state.shape))
