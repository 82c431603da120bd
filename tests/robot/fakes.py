"""Test doubles for the runtime: a kinematic robot (no physics) and scripted policies.

KinematicRobot: joints jump to each command's joint solution; each gripper closes onto an object of a given
width (the measured opening never goes below it), as if both hands were at their objects; a clock the test
advances. ScriptedPolicy: a LoadedPolicy whose "networks" return a programmed Δ per subtask.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.robot.robot import ARMS, Observation, Robot, Sent, WrenchRing
from services.robot.runtime import LoadedPolicy
from services.robot.ur5 import HOME_Q_RAD


class KinematicRobot(Robot):
    name = "kinematic"

    def __init__(
        self, *, object_width_m: dict[str, float] | None = None, period_s: float = 0.1, **kw
    ) -> None:
        super().__init__(**kw)
        self.object_width_m = object_width_m or {"left": 0.0, "right": 0.0}
        self.period_s = period_s
        self.clock_ns = 0
        self.stale_by_ns = 0  # observations claim to be this much older than now
        self.wrench_stale_by_ns = 0  # the F/T rows alone: a sensor that went silent
        self.protective = False
        self.sent: list[Sent] = []

    def now_ns(self) -> int:
        return self.clock_ns

    def _connect(self) -> None:
        self._begin_episode(None)

    def _disconnect(self) -> None:
        pass

    def _begin_episode(self, seed) -> None:
        self.q = {arm: np.asarray(HOME_Q_RAD[arm], dtype=float) for arm in ARMS}
        self.grip = dict.fromkeys(ARMS, 0.085)
        self.sent = []

    def _read(self) -> Observation:
        ring = WrenchRing(16)
        ring.fill(np.zeros(12), self.clock_ns)
        gap = {arm: max(self.grip[arm], self.object_width_m[arm]) for arm in ARMS}
        return Observation(
            stamp_ns=self.clock_ns - self.stale_by_ns,
            views={eye: np.zeros((256, 256, 3), np.uint8) for eye in ARMS},
            views_stamp_ns=self.clock_ns - self.stale_by_ns,
            q_rad={arm: q.copy() for arm, q in self.q.items()},
            state7={arm: self.tip_state7(self.q[arm], self.grip[arm]) for arm in ARMS},
            gripper_gap_m=gap,
            wrench=ring.window(),
            wrench_stamp_ns=self.clock_ns - self.wrench_stale_by_ns,
            protective_stop=self.protective,
            fault="right arm protective stop" if self.protective else "",
        )

    def _send(self, sent: Sent) -> None:
        self.sent.append(sent)
        for arm in ARMS:
            self.q[arm] = sent.q_rad[arm].copy()
            self.grip[arm] = float(sent.target7[arm][6])
        self.clock_ns += int(self.period_s * 1e9)


@dataclass
class _Action:
    action7: np.ndarray
    route: str = "global"
    gaze: np.ndarray | None = None
    p_local: float | None = None


@dataclass
class ScriptedNet:
    """Stands in for trainer.policy.Policy: `script(subtask, state7, step)` gives the Δ."""

    script: Callable[[str, np.ndarray, int], np.ndarray]
    on_act: Callable[[], None] | None = None
    calls: list[str] = field(default_factory=list)

    def act(self, subtask, global_view, state7, wrench=None):
        self.calls.append(subtask)
        if self.on_act is not None:
            self.on_act()
        return _Action(np.asarray(self.script(subtask, np.asarray(state7), len(self.calls) - 1)))


def scripted_policy(script, on_act=None, version: str = "v0001") -> LoadedPolicy:
    return LoadedPolicy(
        version=version,
        policy=ScriptedNet(script, on_act),
        view_size=32,
        wrench_window=8,
        ablation="none",
        profile="test",
        arms={"GraspBottle": "right", "GraspCap": "left", "Rotate": "left"},
    )
