"""Evaluation in the twin, scored as the paper scores its robot (Sec. "Test setup", Table III, Fig. 8).

    starts = trial_starts(loaded, home, bottle="A", trials=50, seed=0)  # services.robot.starts
    evaluation = evaluate(loaded, EvalConfig(bottle="A"), starts)
    evaluation.result          # m2r.v1.EvaluationResult;  to_json() / to_markdown()

Initial poses as in the paper, from the version's validation episodes, else seeded draws from the bottle
region (services/robot/starts.py).

Each trial: the twin from that start, the runtime (services.robot.runtime) at 10 Hz until the subtask rule
(services.robot.transitions) says done or a budget runs out; the sim's detectors (services.sim.detectors)
judge each subtask the moment the robot moves on from it (a subtask never reached fails as "not
reached"). Success is cumulative, as in the paper: a subtask succeeds in a trial only if it and every
earlier one did. The cumulative success of the last subtask carries a 95 % Wilson score interval.

Per subtask (`handoff`, `m2r eval --from Rotate`): the subtasks before the hand-over are driven by the
demonstration of the trial's seed through the same runtime (services.robot.ceiling.Handoff), the learned
policy takes over at the hand-over subtask, and only the subtasks from it on are scored, cumulatively from
it; a trial whose demonstration part failed (the runtime ceiling: ~8 %) is left out and counted.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from m2r.v1 import robot_pb2
from services.robot.runtime import EpisodeResult, LoadedPolicy, PolicyRuntime
from services.robot.starts import TrialStart
from services.robot.transitions import SUBTASK_ENUM, SUBTASKS, TransitionRule

log = logging.getLogger("m2r.robot.eval")

Z95 = 1.959963984540054
# The paper's Table III (DA-force, 18 trials each): cumulative success per subtask.
PAPER_CUMULATIVE = {
    "A": (1.0, 0.944, 0.833),
    "B": (1.0, 0.944, 0.778),
    "C": (0.889, 0.778, 0.778),
}
PAPER_TRIALS = 18


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion; (0, 1) for no trials."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def percentiles_ms(values: list[float]) -> tuple[float, float]:
    if not values:
        return 0.0, 0.0
    p50, p99 = np.percentile(values, [50, 99])
    return float(p50), float(p99)


def reason_category(reason: str) -> str:
    """A failure reason without its measurements, so equal failures count together."""
    return re.sub(r"-?\d+(?:\.\d+)?", "#", reason)


# -- where trials start -------------------------------------------------------------------------------


# -- running trials -----------------------------------------------------------------------------------


GAZES = ("policy", "oracle")


@dataclass
class EvalConfig:
    bottle: str = "A"
    seed: int = 0
    rule: TransitionRule = field(default_factory=TransitionRule)
    control_hz: float = 10.0
    limits: object = None  # services.robot.safety.SafetyLimits (None: the defaults)
    record_dir: Path | None = None
    until: str = SUBTASKS[-1]  # trials end when this subtask ends; later ones are not scored
    handoff: str = SUBTASKS[0]  # the learned policy acts from this subtask on; the demonstration before
    gaze: str = "policy"  # "oracle": foveae where the demonstrator looks (services.robot.oracle_gaze)

    def __post_init__(self) -> None:
        from services.common.errors import ConfigError

        if SUBTASKS.index(self.handoff) > SUBTASKS.index(self.until):
            raise ConfigError(f"the hand-over subtask {self.handoff} comes after {self.until}")
        if self.gaze not in GAZES:
            raise ConfigError(f"gaze {self.gaze!r}: one of {', '.join(GAZES)}")

    @property
    def subtasks(self) -> tuple[str, ...]:
        """The subtasks scored: the task's, from `handoff` up to `until`."""
        return SUBTASKS[SUBTASKS.index(self.handoff) : SUBTASKS.index(self.until) + 1]


@dataclass
class TrialResult:
    index: int
    seed: int
    source: str
    episode_uid: str
    success: dict[str, bool]
    cumulative: dict[str, bool]
    reasons: dict[str, str]
    failure: str  # "<subtask>: <reason>" of the first failed subtask, "" when every subtask succeeded
    outcome: str  # the runtime's: "done", "timeout", ...
    steps: int
    transitions: list[dict]
    cap_angle_deg: float
    max_tilt_deg: float
    interventions: dict[str, int]
    repeat: int = 0  # TrialStart.repeat
    handed_over: bool = True  # every subtask before the hand-over succeeded (always, without one)
    physics_warnings: dict[str, int] = field(default_factory=dict)  # MuJoCo's, non-zero counters only
    grip_held_steps: int = 0  # steps whose arm held still as it gripped (services.robot.transitions)
    deadband_steps: int = 0  # steps whose small closing was not sent (services.robot.transitions)
    grasp_off_axis_mm: float | None = None  # the right tip from the bottle's axis as GraspBottle ended


@dataclass
class Evaluation:
    result: robot_pb2.EvaluationResult
    trials: list[TrialResult]
    step_ms: list[float]
    profile: str
    starts_source: str
    ceiling: dict | None = None
    handoff: str = SUBTASKS[0]
    not_handed_over: int = 0  # trials left out: the demonstration failed before the hand-over
    gaze: str = "policy"

    def to_dict(self) -> dict:
        from google.protobuf import json_format

        out = json_format.MessageToDict(
            self.result, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
        )
        p50, p99 = percentiles_ms(self.step_ms)
        out["step_p50_ms"], out["step_p99_ms"] = p50, p99
        out["profile"] = self.profile
        out["initial_poses"] = self.starts_source
        out["trial_results"] = [asdict(t) for t in self.trials]
        out["handoff"], out["not_handed_over"] = self.handoff, self.not_handed_over
        out["gaze"] = self.gaze
        if self.ceiling is not None:
            out["ceiling"] = self.ceiling
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    def to_markdown(self) -> str:
        return markdown_table(self)


def run_trial(
    index: int, start: TrialStart, robot, runtime: PolicyRuntime, writer=None, subtasks=SUBTASKS
) -> tuple[TrialResult, EpisodeResult]:
    """One trial on a connected TwinRobot (`writer`: a RolloutWriter, or None), scoring `subtasks`."""
    from services.sim.detectors import TaskMonitor

    before = robot.interventions.snapshot()
    robot.repeat = start.repeat
    robot.begin_episode(start.seed)
    monitor = TaskMonitor(robot.world)
    robot.on_tick = [monitor.update]
    trial_writer = writer.trial(index, start.seed, robot) if writer is not None else None
    judged: list[str] = []
    timed_out: set[str] = set()

    def on_transition(t) -> None:
        monitor.end(t.ended)
        judged.append(t.ended)
        if t.reason == "timeout":
            timed_out.add(t.ended)
        if trial_writer is not None:
            trial_writer.transition(t)

    result = runtime.run_episode(
        on_step=trial_writer.step if trial_writer is not None else None, on_transition=on_transition
    )
    if result.reached in subtasks and result.reached not in judged:
        monitor.end(result.reached)  # stopped mid-subtask (max steps): judged as it stands
    robot.on_tick = []
    o = monitor.outcome
    before_scored = SUBTASKS[: SUBTASKS.index(subtasks[0])]  # driven by the demonstration, if any
    handed_over = all(o.success[s] for s in before_scored)
    cumulative, ok = dict(o.success), True
    for s in SUBTASKS[len(before_scored) :]:  # cumulative from the first scored subtask
        ok = ok and o.success[s]
        cumulative[s] = ok
    reasons = dict(o.reason)
    for s in timed_out:
        if not o.success[s]:
            reasons[s] = f"{reasons[s]} (time budget)"
    warnings = {k: v for k, v in robot.world.warning_counts().items() if v}
    first_fail = next((s for s in subtasks if not o.success[s]), None)
    unstable = robot.world.instability()
    if first_fail and unstable:  # MuJoCo reset the state mid-trial: what the detector saw after is moot
        reasons[first_fail] = unstable
    failure = f"{first_fail}: {reasons[first_fail]}" if first_fail else ""
    if trial_writer is not None:  # the scored subtasks' success: those after --until were never tried
        trial_writer.finish(cumulative[subtasks[-1]])
    after = robot.interventions.snapshot()
    return TrialResult(
        index=index,
        seed=start.seed,
        source=start.source,
        episode_uid=start.episode_uid,
        success=dict(o.success),
        cumulative=cumulative,
        reasons=reasons,
        failure=failure,
        outcome=result.outcome,
        steps=result.steps,
        transitions=[asdict(t) for t in result.transitions],
        cap_angle_deg=math.degrees(o.cap_angle_rad),
        max_tilt_deg=math.degrees(o.max_tilt_rad),
        interventions={k: v - before.get(k, 0) for k, v in after.items() if v - before.get(k, 0)},
        repeat=start.repeat,
        handed_over=handed_over,
        physics_warnings=warnings,
        grip_held_steps=result.grip_held_steps,
        deadband_steps=result.deadband_steps,
        grasp_off_axis_mm=None if o.grasp_off_axis_m is None else round(1e3 * o.grasp_off_axis_m, 1),
    ), result


def evaluate(
    loaded: LoadedPolicy,
    config: EvalConfig,
    starts: list[TrialStart],
    *,
    progress: Callable[[TrialResult], None] | None = None,
) -> Evaluation:
    from services.robot.twin import TwinRobot

    writer = None
    if config.record_dir is not None:
        from services.robot.record import RolloutWriter

        writer = RolloutWriter(config.record_dir, policy_version=loaded.version, bottle=config.bottle)
    trials: list[TrialResult] = []
    inference, steps = [], []
    try:
        with (
            TwinRobot(config.bottle, control_hz=config.control_hz, limits=config.limits) as robot,
            _demonstrations(config) as demos,
        ):
            runtime = PolicyRuntime(
                robot, loaded, rule=config.rule, control_hz=config.control_hz, last_subtask=config.until
            )
            learned = loaded.policy
            if config.gaze == "oracle":
                from services.robot.oracle_gaze import OracleGaze

                learned = OracleGaze(learned, robot)
                runtime.policy = replace(loaded, policy=learned)
            if demos is not None:
                from services.robot.ceiling import Handoff  # ceiling imports this module
            for i, start in enumerate(starts):
                if demos is not None:
                    oracle = demos.oracle(demos.record(start.seed))
                    runtime.policy = replace(loaded, policy=Handoff(oracle, learned, config.handoff))
                trial, run = run_trial(i, start, robot, runtime, writer, config.subtasks)
                trials.append(trial)
                acted = zip(run.inference_ms, run.inference_subtasks, strict=True)
                stepped = zip(run.step_ms, run.step_subtasks, strict=True)
                # the policy's steps, not the demonstration's before a hand-over
                inference.extend(ms for ms, s in acted if s in config.subtasks)
                steps.extend(ms for ms, s in stepped if s in config.subtasks)
                if progress is not None:
                    progress(trial)
    finally:
        if writer is not None:
            writer.close()
    sources = Counter(s.source for s in starts)
    distinct = len({s.seed for s in starts if s.source == "validation"})
    how = (
        f"{sources['validation']} from {distinct} validation episodes of the policy"
        if sources["validation"]
        else "seeded draws from the bottle region of services/sim/layout.py"
    )
    scored = [t for t in trials if t.handed_over]
    return Evaluation(
        result=summarize(
            loaded.version, config.bottle, loaded.ablation, config.seed, scored, inference, config.subtasks
        ),
        trials=trials,
        step_ms=steps,
        profile=loaded.profile,
        starts_source=how,
        handoff=config.handoff,
        not_handed_over=len(trials) - len(scored),
        gaze=config.gaze,
    )


def _demonstrations(config: EvalConfig):
    """A DemonstrationSource when the evaluation hands over past the first subtask, else nothing."""
    import contextlib

    if config.handoff == SUBTASKS[0]:
        return contextlib.nullcontext()
    from services.robot.ceiling import DemonstrationSource

    return DemonstrationSource(config.bottle, 1.0 / config.control_hz)


def summarize(
    version: str,
    bottle: str,
    ablation: str,
    seed: int,
    trials: list[TrialResult],
    inference_ms: list[float],
    subtasks: tuple[str, ...] = SUBTASKS,
) -> robot_pb2.EvaluationResult:
    n = len(trials)
    result = robot_pb2.EvaluationResult(
        policy_version=version,
        bottle=bottle,
        ablation="" if ablation == "none" else ablation,
        seed=seed,
        trials=n,
    )
    for s in subtasks:
        result.subtasks.append(
            robot_pb2.SubtaskResult(
                subtask=SUBTASK_ENUM[s], successes=sum(t.cumulative[s] for t in trials), trials=n
            )
        )
    wins = sum(t.cumulative[subtasks[-1]] for t in trials)
    result.cumulative_success = wins / n if n else 0.0
    result.ci95_low, result.ci95_high = wilson_interval(wins, n)
    failures = Counter(reason_category(t.failure) for t in trials if t.failure)
    result.failure_reasons.update(dict(failures))
    result.inference_p50_ms, result.inference_p99_ms = percentiles_ms(inference_ms)
    return result


# -- the report ---------------------------------------------------------------------------------------


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def markdown_table(ev: Evaluation) -> str:
    r = ev.result
    n = r.trials
    names = {v: k for k, v in SUBTASK_ENUM.items()}
    cum = {names[s.subtask]: (s.successes / n if n else 0.0) for s in r.subtasks}
    scored = list(cum)  # the task's subtasks from the hand-over up to where the trials ended
    ablation = r.ablation or "DA-force (full model)"
    lines = [
        f"## Evaluation of {r.policy_version} on bottle {r.bottle} ({ablation}), {n} trials, seed {r.seed}",
        "",
        "Cumulative success rate per subtask (a subtask counts only if it and every earlier one succeeded).",
        "",
    ]
    if ev.handoff != SUBTASKS[0]:
        lines += [
            f"From {ev.handoff} on: the subtasks before it were driven by each trial's demonstration through "
            f"this runtime, and success is cumulative from {ev.handoff}; {ev.not_handed_over} trial(s) left "
            "out because the demonstration failed before the hand-over. The ceiling and paper rows are "
            "the whole task's.",
            "",
        ]
    if ev.gaze == "oracle":
        lines += [
            "Oracle gaze: every step's foveae were cut at the demonstrator's fixation target as the twin's "
            "cameras see it (no gaze MDN error); the rest of each chain is the policy's.",
            "",
        ]
    first = SUBTASKS.index(scored[0]) if scored else 0
    lines += [
        "| Bottle index | " + " | ".join(scored) + " |",
        "|---" * (len(scored) + 1) + "|",
        f"| {r.bottle} — {r.policy_version}, {n} trials | " + " | ".join(_pct(cum[s]) for s in scored) + " |",
    ]
    if ev.ceiling is not None:
        c = ev.ceiling
        for key, label in (
            ("runtime", "demonstrations through this runtime"),
            ("twin_replay", "calibrated replay on the twin"),
            ("master", "scripted demonstrator"),
        ):
            lines.append(
                f"| {r.bottle} — ceiling: {label}, {c['trials']} trials | "
                + " | ".join(_pct(c[key][s]) for s in scored)
                + " |"
            )
    if r.bottle in PAPER_CUMULATIVE:
        paper = PAPER_CUMULATIVE[r.bottle]
        lines.append(
            f"| {r.bottle} — paper, DA-force, {PAPER_TRIALS} trials | "
            + " | ".join(_pct(p) for p in paper[first : first + len(scored)])
            + " |"
        )
    step50, step99 = percentiles_ms(ev.step_ms)
    lines += [
        "",
        f"**Cumulative success:** {_pct(r.cumulative_success)} "
        f"(95 % Wilson interval {_pct(r.ci95_low)} – {_pct(r.ci95_high)}).",
        "",
        f"**Inference per control step** (Policy.act, profile {ev.profile}): "
        f"p50 {r.inference_p50_ms:.2f} ms, p99 {r.inference_p99_ms:.2f} ms; whole step with view encoding "
        f"and safety: p50 {step50:.2f} ms, p99 {step99:.2f} ms.",
        "",
        f"**Initial bottle poses:** {ev.starts_source}.",
        "",
    ]
    if r.failure_reasons:
        lines += ["**Failure reasons** (first failed subtask):", ""]
        for reason, count in sorted(r.failure_reasons.items(), key=lambda kv: (-kv[1], kv[0])):
            lines.append(f"- {reason}: {count}")
        lines.append("")
    return "\n".join(lines)
