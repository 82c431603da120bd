"""When the robot moves on to the next subtask: GraspBottle → GraspCap → Rotate → done.

In the demonstrations a foot pedal marks the subtask boundaries; the robot has no pedal, so it decides
from its own sensors, with the same signals on the twin and the UR5 (no simulator ground truth):

  grasped   the acting arm's gripper is blocked by an object: its commanded opening is at least
            `squeeze_m` below the measured opening (the fingers were stopped before reaching the command),
            the measured opening is at least `min_object_m` (not closed on nothing) and has settled (moved
            at most `settle_m` since the previous step).
  GraspBottle → GraspCap  the right gripper has been `grasped` for `hold_steps` consecutive steps.
  GraspCap → Rotate       the left gripper has been `grasped` for `hold_steps` consecutive steps.
  Rotate → done           the left wrist has turned the cap open by `rotate_done_rad`: the rotation of the
                          left tip about its own tool axis, summed over the steps in which the left gripper
                          is `grasped` (a regrasp with the fingers open does not count), in the opening
                          sense (`open_sign`: the tool z axis points down the bottle, and the cap opens
                          counter-clockwise seen from above, which is a negative turn about tool z).
  timeout                 a subtask that runs past its time budget ends the episode (a failure).

While it grasps, the arm holds still (`grip_hold`): in the subtasks listed there, a step whose acting
gripper is `blocked` (its fingers touch the object: the measured opening at least `squeeze_m` above the
command and at least `min_object_m`) sends the policy's gripper command with the arm's pose left where
it is (services.robot.runtime). The demonstrator stops before it closes its hand; a policy that closes
while still moving (it learnt approach and closing as one motion) would push the bottle over with the
fingers on it. GraspBottle alone (`m2r eval --until GraspBottle`, 50 trials from the bottle region,
three versions trained on the same demonstrations split three ways): 82, 52 and 68 % without it, 90,
82 and 92 % with it (bottles tilted: 8, 14 and 8 of 50 against 4, 7 and 0; docs/evaluation.md).

While it reaches for the cap, small closings are not sent (`close_deadband`): in the listed subtasks a
gripper Δ that closes by less than `close_deadband_m` in a step is sent as none while the fingers are
free (the measured opening within `settle_m` of the command; once they touch the cap, every closing
goes through, so the squeeze can deepen to a grasp). The demonstrator keeps its fingers open down to
the grasp and closes them there by 6-9 mm a step, so the gripper's Δ is 0 on most steps and large on a
few; a regression of it predicts a small closing on the steps before, which the robot added up until
the fingers met the cap's top (10-16 mm above the grasp on the versions measured). The whole task, 50
trials, one version (docs/evaluation.md, "Small closings held back"): 64 % without, 72 % with 1 mm
(no grasp on the rim left), 68 % with 2 mm, 38 % with 4 mm (the fingers then closed below the cap's
middle); 50, 60 and 56 % from the region starts (where 1 mm was chosen).

The rule is a pure function of consecutive observations (SubtaskTracker.update), tested on its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from m2r.v1 import events_pb2
from services.common.task import ACTING_ARM, GRASP_SUBTASKS, SUBTASKS, WIRE_NAMES
from services.kinematics.rotations import matrix_from_rpy, rotvec_from_matrix

SUBTASK_ENUM: dict[str, int] = {s: events_pb2.Subtask.Value(WIRE_NAMES[s]) for s in SUBTASKS}
DONE = "done"


@dataclass(frozen=True)
class TransitionRule:
    # Time budget per subtask, s. The demonstrator needs ~3, ~4 and 3-12 s; the robot turns its wrist at
    # most 2.5 rad/s (services.robot.safety), slower than the demonstrator's strokes, so Rotate gets more.
    budget_s: dict[str, float] = field(
        default_factory=lambda: {"GraspBottle": 12.0, "GraspCap": 20.0, "Rotate": 40.0}
    )
    squeeze_m: float = 0.002
    min_object_m: float = 0.005
    settle_m: float = 0.0008
    hold_steps: int = 3
    # The cap must turn ≥ 90°; the wrist's count misses the turn of the steps where a regrasp settles, so
    # it asks for more (the twin, the scripted demonstrator's trajectories: 100° ended 1 in 6 too early).
    rotate_done_rad: float = math.radians(115.0)
    open_sign: float = -1.0
    grip_hold: tuple[str, ...] = GRASP_SUBTASKS  # the subtasks whose arm holds still while it grips
    close_deadband_m: float = 0.001  # a smaller closing per step is not sent, in close_deadband's subtasks
    close_deadband: tuple[str, ...] = ("GraspCap",)

    def __post_init__(self) -> None:
        missing = set(SUBTASKS) - set(self.budget_s)
        if missing:
            raise ValueError(f"time budgets missing for {sorted(missing)}")
        if self.hold_steps < 1:
            raise ValueError("hold_steps must be at least 1")
        if not set(self.grip_hold) <= set(GRASP_SUBTASKS):
            raise ValueError(f"grip_hold: only {', '.join(GRASP_SUBTASKS)} end with a grasp")
        if not set(self.close_deadband) <= set(GRASP_SUBTASKS):
            raise ValueError(f"close_deadband: only {', '.join(GRASP_SUBTASKS)} reach for a grasp")
        if not 0.0 <= self.close_deadband_m <= 0.05:
            raise ValueError(f"close_deadband_m must be in [0, 0.05] m, not {self.close_deadband_m}")


@dataclass(frozen=True)
class Transition:
    ended: str  # the subtask that ended
    next: str  # the next subtask, or DONE
    reason: str  # "grasped", "rotated", "timeout"
    at_s: float  # time into the episode


def gripper_blocked(command_m: float, gap_m: float, rule: TransitionRule) -> bool:
    """The gripper's fingers are stopped by an object short of their command (see the module docstring)."""
    return gap_m >= rule.min_object_m and gap_m - command_m >= rule.squeeze_m


def gripper_grasped(
    command_m: float, gap_m: float, previous_gap_m: float | None, rule: TransitionRule
) -> bool:
    """The gripper holds an object: blocked, and its opening has settled (see the module docstring)."""
    settled = previous_gap_m is not None and abs(gap_m - previous_gap_m) <= rule.settle_m
    return settled and gripper_blocked(command_m, gap_m, rule)


def holds_still(subtask: str, command_m: float, gap_m: float, rule: TransitionRule) -> bool:
    """Whether the acting arm keeps its pose this step, only its gripper following the policy (grip_hold)."""
    return subtask in rule.grip_hold and gripper_blocked(command_m, gap_m, rule)


def gripper_step(subtask: str, delta_m: float, command_m: float, gap_m: float, rule: TransitionRule) -> float:
    """The gripper Δ to send: a closing below the dead band while the fingers are free is none
    (`close_deadband`); once they touch something, every closing goes through, so a grasp can deepen."""
    free = gap_m - command_m < rule.settle_m  # the fingers are where they were commanded
    if subtask in rule.close_deadband and free and -rule.close_deadband_m < delta_m < 0.0:
        return 0.0
    return delta_m


def tool_z_turn_rad(rpy_from: np.ndarray, rpy_to: np.ndarray) -> float:
    """The rotation between two tip orientations projected on the tool z axis, rad (right-handed)."""
    relative = matrix_from_rpy(rpy_from).T @ matrix_from_rpy(rpy_to)  # in the tool frame
    return float(rotvec_from_matrix(relative)[2])


class SubtaskTracker:
    """Follows one episode; `update(observation)` once per control step after the command went out."""

    def __init__(self, rule: TransitionRule | None = None, period_s: float = 0.1) -> None:
        self.rule = rule or TransitionRule()
        self.period_s = period_s
        self.subtask = SUBTASKS[0]
        self.steps = 0  # steps of the episode so far
        self.subtask_steps = 0
        self.grasped_steps = 0
        self.rotated_rad = 0.0
        self._previous = None  # the previous observation's (gap per arm, left rpy)
        self.history: list[Transition] = []

    @property
    def done(self) -> bool:
        return self.subtask == DONE

    @property
    def elapsed_s(self) -> float:
        return self.steps * self.period_s

    def update(self, state7: dict[str, np.ndarray], gap_m: dict[str, float]) -> Transition | None:
        """Feed the observation after a step (state7 and gripper gaps per arm); the transition it makes."""
        if self.done:
            return None
        rule = self.rule
        self.steps += 1
        self.subtask_steps += 1
        arm = ACTING_ARM[self.subtask]
        prev = self._previous
        grasped = gripper_grasped(
            float(state7[arm][6]), float(gap_m[arm]), None if prev is None else prev[0][arm], rule
        )
        self.grasped_steps = self.grasped_steps + 1 if grasped else 0
        if self.subtask == "Rotate" and grasped and prev is not None:
            self.rotated_rad += rule.open_sign * tool_z_turn_rad(prev[1], state7["left"][3:6])
        self._previous = ({a: float(g) for a, g in gap_m.items()}, np.array(state7["left"][3:6]))

        if self.subtask in GRASP_SUBTASKS and self.grasped_steps >= rule.hold_steps:
            return self._advance("grasped")
        if self.subtask == "Rotate" and self.rotated_rad >= rule.rotate_done_rad:
            return self._advance("rotated")
        if self.subtask_steps * self.period_s >= rule.budget_s[self.subtask] - 1e-9:
            return self._advance("timeout", finish=True)
        return None

    def _advance(self, reason: str, finish: bool = False) -> Transition:
        i = SUBTASKS.index(self.subtask)
        nxt = DONE if finish or i + 1 == len(SUBTASKS) else SUBTASKS[i + 1]
        t = Transition(self.subtask, nxt, reason, self.elapsed_s)
        self.history.append(t)
        self.subtask = nxt
        self.subtask_steps = 0
        self.grasped_steps = 0
        return t
