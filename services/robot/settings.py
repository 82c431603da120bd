"""Settings of `m2r robot` and `m2r eval` (the `[robot]` section). An example:

    [robot]
    robot_id = "robot-1"
    backend = "ur5"
    policy = "promoted"
    [robot.safety]
    max_step_m = 0.02
    [robot.safety.workspace.left]
    min_m = [-0.62, 0.04, 0.10]
    max_m = [-0.28, 0.49, 0.39]
    [robot.ur5]
    hosts = { left = "192.168.1.11", right = "192.168.1.12" }
    [robot.ur5.devices.grippers]
    port = "/dev/serial/by-id/usb-m2r_gripper-board-if00"

Defaults suit the simulated cell (services/sim/layout.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from services.common.config import limits
from services.common.errors import ConfigError
from services.robot.ur5 import UR5Settings


@dataclass
class BoxSettings:
    min_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _default_boxes() -> dict[str, BoxSettings]:
    from services.robot.safety import _default_boxes as boxes

    return {arm: BoxSettings(tuple(b.min_m), tuple(b.max_m)) for arm, b in boxes().items()}


@dataclass
class SafetySettings:
    """services.robot.safety.SafetyLimits, per control step unless named otherwise."""

    max_step_m: float = field(default=0.035, metadata=limits(min=1e-4, max=0.1))
    max_step_rad: float = field(default=0.25, metadata=limits(min=1e-4, max=0.5))
    max_gripper_step_m: float = field(default=0.03, metadata=limits(min=1e-4, max=0.085))
    gripper_min_m: float = field(default=0.0, metadata=limits(min=0.0, max=0.085))
    gripper_max_m: float = field(default=0.085, metadata=limits(min=0.001, max=0.2))
    max_joint_step_rad: float = field(default=0.25, metadata=limits(min=1e-3, max=0.3))
    max_observation_age_s: float = field(default=0.2, metadata=limits(min=0.01, max=5.0))
    stall_periods: float = field(default=2.0, metadata=limits(min=1.0, max=50.0))
    workspace: dict[str, BoxSettings] = field(default_factory=_default_boxes)

    def limits(self):
        from services.robot.safety import Box, SafetyLimits

        try:
            boxes = {arm: Box(tuple(b.min_m), tuple(b.max_m)) for arm, b in self.workspace.items()}
            return SafetyLimits(
                max_step_m=self.max_step_m,
                max_step_rad=self.max_step_rad,
                max_gripper_step_m=self.max_gripper_step_m,
                gripper_min_m=self.gripper_min_m,
                gripper_max_m=self.gripper_max_m,
                workspace=boxes,
                max_joint_step_rad=self.max_joint_step_rad,
                max_observation_age_s=self.max_observation_age_s,
                stall_periods=self.stall_periods,
            )
        except ValueError as e:
            raise ConfigError(f"robot.safety: {e}") from None


@dataclass
class TransitionSettings:
    """services.robot.transitions.TransitionRule."""

    grasp_bottle_budget_s: float = field(default=12.0, metadata=limits(min=0.1, max=600.0))
    grasp_cap_budget_s: float = field(default=20.0, metadata=limits(min=0.1, max=600.0))
    rotate_budget_s: float = field(default=40.0, metadata=limits(min=0.1, max=600.0))
    squeeze_m: float = field(default=0.002, metadata=limits(min=1e-4, max=0.05))
    min_object_m: float = field(default=0.005, metadata=limits(min=0.0, max=0.085))
    settle_m: float = field(default=0.0008, metadata=limits(min=1e-5, max=0.01))
    hold_steps: int = field(default=3, metadata=limits(min=1, max=100))
    rotate_done_deg: float = field(default=115.0, metadata=limits(min=1.0, max=720.0))
    # The grasp subtasks whose arm holds still while its fingers touch the object ([] for none).
    grip_hold: list[str] = field(default_factory=lambda: ["GraspBottle", "GraspCap"])
    # In these grasp subtasks a closing smaller than close_deadband_m per step is not sent ([] for none).
    close_deadband_m: float = field(default=0.001, metadata=limits(min=0.0, max=0.05))
    close_deadband: list[str] = field(default_factory=lambda: ["GraspCap"])

    def rule(self):
        from services.robot.transitions import TransitionRule

        try:
            return TransitionRule(
                budget_s={
                    "GraspBottle": self.grasp_bottle_budget_s,
                    "GraspCap": self.grasp_cap_budget_s,
                    "Rotate": self.rotate_budget_s,
                },
                squeeze_m=self.squeeze_m,
                min_object_m=self.min_object_m,
                settle_m=self.settle_m,
                hold_steps=self.hold_steps,
                rotate_done_rad=math.radians(self.rotate_done_deg),
                grip_hold=tuple(self.grip_hold),
                close_deadband_m=self.close_deadband_m,
                close_deadband=tuple(self.close_deadband),
            )
        except ValueError as e:
            raise ConfigError(f"robot.transitions: {e}") from None


@dataclass
class RobotSettings:
    robot_id: str = "robot-1"
    backend: Literal["twin", "ur5"] = "twin"
    # The policy to follow: "latest" (every newly announced version), "promoted" (the registry's alias,
    # re-read at each episode start) or a fixed version ("v0003").
    policy: str = "latest"
    policy_name: str = "bottle-cap"
    control_hz: float = field(default=10.0, metadata=limits(min=1.0, max=100.0))
    status_hz: float = field(default=1.0, metadata=limits(min=0.1, max=50.0))
    # The twin: bottle and the seed of the first episode; play at this multiple of real time (0: flat out).
    bottle: Literal["A", "B", "C"] = "A"
    seed: int = field(default=0, metadata=limits(min=0))
    pace: float = field(default=1.0, metadata=limits(min=0.0, max=100.0))
    # Between episodes, s (a person resets the bottle on a real table).
    episode_pause_s: float = field(default=1.0, metadata=limits(min=0.0, max=3600.0))
    # Where a `promoted`/`latest` alias is read (a registry directory; "" = M2R_HOME/models) and where
    # versions fetched over Zenoh are kept ("" = M2R_HOME/robot/models).
    registry: str = ""
    cache: str = ""
    fetch_timeout_s: float = field(default=10.0, metadata=limits(min=0.1, max=600.0))
    torch_threads: int = field(default=1, metadata=limits(min=1, max=256))
    device: str = "cpu"
    safety: SafetySettings = field(default_factory=SafetySettings)
    transitions: TransitionSettings = field(default_factory=TransitionSettings)
    ur5: UR5Settings = field(default_factory=UR5Settings)
