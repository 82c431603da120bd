"""The scripted demonstrator's ceiling: what imitation could reach at best from an evaluation's starts
(`m2r eval --ceiling`), the oracle that replays a demonstration through the robot's runtime, and the
hand-over from that oracle to a learned policy (`m2r eval --from SUBTASK`)."""

from __future__ import annotations

import sys

import numpy as np

from services.robot.evaluate import SUBTASKS, EvalConfig, run_trial
from services.robot.runtime import LoadedPolicy, PolicyRuntime
from services.robot.starts import TrialStart
from trainer.policy import Action

ORACLE = "oracle"  # the route its actions report


class DemonstrationOracle:
    """A 'policy' that knows the demonstration of the trial's seed: in each subtask, step k moves to where
    the demonstrator's acting arm was k + 1 control periods after the pedal began that subtask (its
    calibrated encoder state, what the networks learn from); in Rotate, past the demonstration's end, it
    repeats the demonstration's last regrasp-and-stroke until the subtask rule says the cap is open (going
    back to Rotate's first step would turn the wrist back with the fingers closed on the cap and drag it
    shut). The best a network could imitate, indexed by time; it runs through the robot's whole path
    (clamps, IK, the subtask rule)."""

    REGRASP_OPENING_M = 0.002  # the fingers opening by more than this in one period starts a regrasp

    def __init__(self, sequences: dict[str, list[np.ndarray]]) -> None:
        self.sequences = sequences
        self.steps: dict[str, int] = {}

    def act(self, subtask, view, state7, wrench=None) -> Action:
        from services.kinematics.state import action7

        k = self.steps.get(subtask, 0)
        self.steps[subtask] = k + 1
        seq = self.sequences.get(subtask) or [np.asarray(state7)]
        if subtask == "Rotate" and k + 1 >= len(seq):  # strokes on until the cap is open, as the demonstrator
            c0 = self.last_cycle_start(seq)
            return Action(action7(state7, seq[c0 + (k + 1 - len(seq)) % (len(seq) - c0)]), ORACLE, None, None)
        return Action(action7(state7, seq[min(k + 1, len(seq) - 1)]), ORACLE, None, None)

    @classmethod
    def last_cycle_start(cls, seq: list[np.ndarray]) -> int:
        """The index where the sequence's last regrasp begins (its gripper opens), else 0."""
        opening = np.flatnonzero(np.diff([float(s[6]) for s in seq]) > cls.REGRASP_OPENING_M)
        if not len(opening):
            return 0
        first = opening[-1]
        while first > 0 and first - 1 in opening:  # back to the first period of that opening
            first -= 1
        return int(first)


class Handoff:
    """The demonstration oracle before subtask `first`, the learned policy from it on: how `m2r eval --from`
    scores one subtask's networks on their own, starting from the states the demonstration leaves the
    robot in (a whole-task trial reaches Rotate only as often as GraspBottle and GraspCap both succeed)."""

    def __init__(self, oracle: DemonstrationOracle, policy, first: str) -> None:
        self.oracle, self.policy, self.first = oracle, policy, SUBTASKS.index(first)

    def act(self, subtask, view, state7, wrench=None) -> Action:
        if SUBTASKS.index(subtask) < self.first:
            return self.oracle.act(subtask, view, state7, wrench)
        return self.policy.act(subtask, view, state7, wrench)


class DemonstrationSource:
    """The scripted demonstrator's demonstration of any trial seed on a master rig, and the calibrated
    acting-arm states an oracle follows (the calibration fitted once, as a station's would be)."""

    def __init__(self, bottle: str, period_s: float, calibration_waypoints: int = 40) -> None:
        from services.sim.rig import RigConfig, SimRig

        self.period_s = period_s
        self.rig = SimRig(RigConfig(bottle=bottle, render=False))
        self.calibration_waypoints = calibration_waypoints
        self.calibration = None

    def __enter__(self) -> DemonstrationSource:
        from services.sim.calibration_session import calibrate

        self.rig.__enter__()
        try:
            self.calibration = calibrate(self.rig, self.calibration_waypoints, seed=0).calibration
        except BaseException:
            self.rig.__exit__(*sys.exc_info())  # `with` never reaches __exit__ when __enter__ raises
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.rig.__exit__(*exc)

    def record(self, seed: int):
        """The demonstration of `seed` (services.sim.recording.Recording)."""
        from services.sim.recording import record

        return record(self.rig.episode(seed), seed)

    def oracle(self, recording) -> DemonstrationOracle:
        robot = self.rig.config.robot
        return DemonstrationOracle(demonstration_sequences(recording, self.calibration, robot, self.period_s))


def demonstration_sequences(
    recording, calibration, robot: str, period_s: float
) -> dict[str, list[np.ndarray]]:
    """The acting arm's calibrated state7 every period_s from each subtask's pedal start to the next."""
    from services.kinematics.fk import fk_tip
    from services.kinematics.state import state7_from_tip
    from services.robot.transitions import ACTING_ARM

    starts = [(e.subtask, e.stamp_ns) for e in recording.events if e.kind == "start"]
    out = {}
    for i, (subtask, t0) in enumerate(starts):
        samples = recording.joints[ACTING_ARM[subtask]]
        stamps = np.array([j.stamp_ns for j in samples])
        t1 = starts[i + 1][1] if i + 1 < len(starts) else stamps[-1]
        idx = np.searchsorted(stamps, np.arange(t0, t1, int(period_s * 1e9)))
        seq = []
        for j in idx[idx < len(samples)]:
            js = samples[j]
            tip = calibration[ACTING_ARM[subtask]].apply(fk_tip(js.q_rad, robot))
            seq.append(state7_from_tip(tip, js.gripper_m))
        out[subtask] = seq
    return out


def demonstrator_ceiling(
    bottle: str,
    starts: list[TrialStart],
    config: EvalConfig | None = None,
    *,
    calibration_waypoints: int = 40,
    progress=None,
) -> dict:
    """What imitation could reach at best from these starts, cumulative success per subtask:

    master        the scripted demonstrator itself, on the master rig
    twin_replay   its demonstrations replayed on the twin through the fitted calibration at 100 Hz
                  (services.sim.replay: the paper's robot reproducing encoder values)
    runtime       its demonstrations as a DemonstrationOracle through this robot's runtime at the control
                  rate: the safety clamps, the IK, the subtask rule (no networks)

    `progress()` is called after each start.
    """
    from services.robot.twin import TwinRobot
    from services.sim.replay import TwinReplayer

    config = config or EvalConfig(bottle=bottle)
    rows: dict[str, list[dict[str, bool]]] = {"master": [], "twin_replay": [], "runtime": []}
    with (
        DemonstrationSource(bottle, 1.0 / config.control_hz, calibration_waypoints) as demos,
        TwinRobot(bottle, control_hz=config.control_hz, limits=config.limits, render=False) as robot,
    ):
        twin = TwinReplayer(bottle, demos.calibration, demos.rig.config.robot)
        for i, start in enumerate(starts):
            recording = demos.record(start.seed)
            rows["master"].append(recording.outcome.cumulative())
            rows["twin_replay"].append(twin.replay(recording).cumulative())
            oracle = LoadedPolicy("oracle", demos.oracle(recording), 32, 1, "none", "oracle", {})
            runtime = PolicyRuntime(robot, oracle, rule=config.rule, control_hz=config.control_hz)
            rows["runtime"].append(run_trial(i, start, robot, runtime)[0].cumulative)
            if progress is not None:
                progress()
    n = max(1, len(starts))
    out: dict = {"trials": len(starts)}
    for key, results in rows.items():
        out[key] = {s: sum(r[s] for r in results) / n for s in SUBTASKS}
    return out
