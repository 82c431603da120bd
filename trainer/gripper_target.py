"""What a subtask's action nets predict for the gripper: its Δ, as the paper's nets do ("delta"), or the
opening to command next ("target"; ours, per subtask: Profile.gripper_targets; no profile uses it).

Why try it (cpu profile, GraspCap, 120 demonstrations): the demonstrator hovers 30 mm above the cap,
pre-closes, descends, then closes, so the gripper's Δ is 0 on most of the local net's steps and -6..-9 mm
on a few. A regression of that Δ from the fovea predicted a small closing (-1..-3 mm) on every step from
the hand-over on, and the robot, adding it up, closed its fingers on the cap's rim 10-20 mm above the
demonstrator's grasp. An opening to command does not add up. Measured (GraspCap from the hand-over, 50
trials, Δ / target on the same split): 8/17, 10/10 and, on 240 demonstrations, 22/8: the target traded
grasps on the rim for time-outs beside the cap, and the spread between runs outweighs it.

The training target's slot 6 becomes state[6] + Δ[6] (the commanded opening of the next step); the robot
turns a prediction back into a Δ against the opening it commands now (trainer.policy). Only the gripper:
the pose stays a Δ (the master's kinematic gap in position is what the paper keeps out of the local net).
"""

from __future__ import annotations

import numpy as np

GRIPPER_MODES = ("delta", "target")
GRIPPER = 6  # the gripper's slot in the 7-D state and action


def check_mode(mode: str) -> str:
    if mode not in GRIPPER_MODES:
        raise ValueError(f"unknown gripper mode {mode!r}; known: {', '.join(GRIPPER_MODES)}")
    return mode


def network_target(state7: np.ndarray, action7: np.ndarray, mode: str) -> np.ndarray:
    """(..., 7) raw state and Δ action → what the nets learn (a copy; the Δ itself for "delta")."""
    out = np.array(action7, dtype=np.float64, copy=True)
    if check_mode(mode) == "target":
        out[..., GRIPPER] += np.asarray(state7, dtype=np.float64)[..., GRIPPER]
    return out


def action_from_target(state7: np.ndarray, predicted7: np.ndarray, mode: str) -> np.ndarray:
    """The inverse on the robot: a net's raw (denormalised) output → the Δ action from state7."""
    out = np.array(predicted7, dtype=np.float64, copy=True)
    if check_mode(mode) == "target":
        out[..., GRIPPER] -= np.asarray(state7, dtype=np.float64)[..., GRIPPER]
    return out
