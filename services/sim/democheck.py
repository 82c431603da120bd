"""demo-check: run the scripted demonstrator (and optionally its replay on the twin) and score success.

Episode i of a run with seed S uses episode seed S·100000 + i, so runs with different seeds never share
an episode. The robot variant first runs the simulated calibration session on the master rig, then for
each episode records the master demonstration and replays it through the calibrated twin.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from services.common.task import SUBTASKS
from services.sim.calibration_session import calibrate
from services.sim.demonstrator import DemoConfig
from services.sim.detectors import TaskOutcome
from services.sim.recording import record
from services.sim.replay import TwinReplayer
from services.sim.rig import RigConfig, SimRig

SEED_STRIDE = 100_000


@dataclass(frozen=True)
class DemoCheckConfig:
    bottle: str = "A"
    episodes: int = 50
    seed: int = 0
    variant: str = "master"  # "master": the demonstrations; "robot": their calibrated replay on the twin
    ft_adaptation: bool = True
    calibrated: bool = True
    calibration_waypoints: int = 40


@dataclass
class DemoCheckReport:
    config: DemoCheckConfig
    outcomes: list[TaskOutcome] = field(default_factory=list)
    master_outcomes: list[TaskOutcome] = field(default_factory=list)
    calibration: dict | None = None

    @staticmethod
    def _rates(outcomes: list[TaskOutcome]) -> tuple[dict[str, float], dict[str, float]]:
        n = max(1, len(outcomes))
        per = {s: sum(o.success[s] for o in outcomes) / n for s in SUBTASKS}
        cum = {s: sum(o.cumulative()[s] for o in outcomes) / n for s in SUBTASKS}
        return per, cum

    def to_dict(self) -> dict:
        per, cum = self._rates(self.outcomes)
        c = self.config
        out = {
            "bottle": c.bottle,
            "variant": c.variant,
            "episodes": len(self.outcomes),
            "seed": c.seed,
            "ft_adaptation": c.ft_adaptation,
            "calibrated": c.calibrated if c.variant == "robot" else None,
            "success": per,
            "cumulative": cum,
            "failures": [
                {
                    "episode": i,
                    "seed": c.seed * SEED_STRIDE + i,
                    "subtask": next(s for s in SUBTASKS if not o.success[s]),
                    "reason": o.reason[next(s for s in SUBTASKS if not o.success[s])],
                }
                for i, o in enumerate(self.outcomes)
                if not all(o.success.values())
            ],
        }
        if c.variant == "robot":
            out["master_cumulative"] = self._rates(self.master_outcomes)[1]
            out["calibration"] = self.calibration
        return out


def run(config: DemoCheckConfig, progress: Callable[[], None] | None = None) -> DemoCheckReport:
    rig = SimRig(
        RigConfig(bottle=config.bottle, render=False, demo=DemoConfig(adapt_to_ft=config.ft_adaptation))
    )
    report = DemoCheckReport(config)
    twin = None
    if config.variant == "robot":
        cal = calibrate(rig, config.calibration_waypoints, seed=config.seed)
        report.calibration = {
            "pairs": cal.pairs,
            "mean_error_before_m": cal.error_before_m,
            "mean_error_before_z_m": cal.error_before_z_m,
            "mean_error_after_m": cal.error_after_m,
        }
        twin = TwinReplayer(config.bottle, cal.calibration if config.calibrated else None, rig.config.robot)
    for i in range(config.episodes):
        seed = config.seed * SEED_STRIDE + i
        recording = record(rig.episode(seed), seed)
        report.master_outcomes.append(recording.outcome)
        report.outcomes.append(twin.replay(recording) if twin is not None else recording.outcome)
        if progress is not None:
            progress()
    return report
