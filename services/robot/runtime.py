"""The policy runner: the paper's policy structure driving any Robot at a fixed control rate (10 Hz).

One control step, in order:

    observation  robot.observe(): stereo 256² views, joint/tip state, F/T window (robot clock stamps)
    transition   SubtaskTracker.update (services.robot.transitions): GraspBottle → GraspCap → Rotate → done
    checks       protective stop → hold and end the episode; an observation older than
                 max_observation_age_s → hold ("stale_observation"); in a subtask whose networks read
                 the F/T rows, F/T rows that old → hold ("stale_wrench": a silent sensor)
    views        each eye JPEG-encoded and decoded to the version's global size exactly as the training
                 data was (master agent: JPEG q90; trainer.dataset.episode.decode_view), the arms painted
                 out where the version's profile masks them (trainer.dataset.arm_mask), floats in [0, 1]
    inference    trainer.policy.Policy.act(subtask, views, state7 of the acting arm, F/T rows of
                 WrenchInput): per the version's routing, gaze MDN → fovea crops → GraspBottle: global
                 net; GraspCap: the classifier picks the global or local net each step; Rotate: the force
                 net on the F/T rows (ablations route otherwise, see trainer.policy_spec)
    command      target = state7 + Δ (services.kinematics.state.apply_action7) for the acting arm, the other
                 arm holds; while the acting gripper's fingers are stopped by the object in a grasp
                 subtask, only its gripper Δ (transitions.holds_still: the arm holds still as it grips,
                 counted in grip_held_steps); in close_deadband's subtasks (GraspCap) a gripper Δ closing
                 less than the dead band while the fingers are free is sent as none (transitions.gripper_step,
                 counted in deadband_steps); a NaN/inf or wrong-shape Δ → hold
                 ("invalid_action"); a step whose inference outlasted stall_periods control periods on the
                 robot's clock → hold ("stalled_policy"); robot.act clamps the rest (services.robot.safety)
    pacing       with a wall period: the next step starts on the monotonic clock's next period boundary
                 (an overrun is counted and the schedule restarts); without: as fast as the robot steps
                 (the twin in evaluation; its clock is simulated time)

Inference time (Policy.act alone) and the whole step's time are measured with perf_counter_ns per step.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.kinematics.state import apply_action7
from services.robot import safety
from services.robot.robot import ARMS, EYES, Command, Observation, Robot, Sent
from services.robot.transitions import (
    ACTING_ARM,
    SUBTASKS,
    SubtaskTracker,
    Transition,
    TransitionRule,
    gripper_step,
    holds_still,
)

log = logging.getLogger("m2r.robot.runtime")

JPEG_QUALITY = 90  # services.master.encode.JPEG_QUALITY: what the demonstrations' frames went through


@dataclass
class LoadedPolicy:
    """A verified, loaded version ready to run: the inference chain and what the runtime needs of it."""

    version: str
    policy: object  # trainer.policy.Policy
    view_size: int  # px of the view the policy takes (trainer.profiles)
    wrench_window: int
    ablation: str
    profile: str
    arms: dict[str, str]  # subtask → acting arm
    model_version: object = field(repr=False, default=None)  # trainer.registry.store.ModelVersion
    wrench_history: int = 0  # control periods of mean F/T before the raw window (trainer.profiles)
    arm_mask: object = None  # trainer.dataset.arm_mask.ArmMask the version's views were masked with
    # the subtasks whose networks read the F/T rows (the paper's: Rotate's force net)
    wrench_subtasks: tuple[str, ...] = ("Rotate",)
    view_sizes: dict[str, int] = field(default_factory=dict)  # subtask → its own view px, where not view_size

    @classmethod
    def from_model_version(
        cls, mv, device: str = "cpu", subtasks: tuple[str, ...] = SUBTASKS
    ) -> LoadedPolicy:
        """Build the networks of a loaded ModelVersion (ConfigError/RegistryError when it cannot run
        `subtasks`: a version trained with `m2r train --subtask GraspBottle` runs GraspBottle only)."""
        from services.common.errors import ConfigError
        from trainer.policy import Policy

        policy = Policy(mv, device=device)
        config = mv.config
        missing = [s for s in subtasks if s not in policy.subtasks]
        if missing:
            raise ConfigError(f"{mv.path}: version {mv.version} has no policy for {', '.join(missing)}")
        ablations = {spec.get("ablation", "none") for spec in policy.subtasks.values()}
        return cls(
            version=mv.version,
            policy=policy,
            view_size=policy.view_size,
            wrench_window=int(config.get("wrench_window", 0)),
            ablation=ablations.pop() if len(ablations) == 1 else "mixed",
            profile=str(config.get("profile", mv.provenance.profile)),
            arms={s: spec.get("arm", ACTING_ARM[s]) for s, spec in policy.subtasks.items()},
            model_version=mv,
            wrench_history=int(config.get("wrench_history", 0)),
            arm_mask=_arm_mask(mv, config),
            wrench_subtasks=tuple(s for s, spec in policy.subtasks.items() if spec.get("uses_wrench")),
            view_sizes={s: policy.view_size_for(s) for s in policy.subtasks},
        )

    def check_robot(self, spec, period_s: float) -> None:
        """ConfigError when a robot with observation spec `spec` cannot feed this version at period_s."""
        WrenchInput.for_policy(self, spec, period_s)

    def view_size_for(self, subtask: str) -> int:
        """px of the view `subtask`'s networks take (trainer.profiles.Profile.subtask_views)."""
        return self.view_sizes.get(subtask, self.view_size)

    def mask_for(self, subtask: str):
        """The arm mask the version's `subtask` views go through, None when they are not masked."""
        mask = self.arm_mask
        return mask if mask is not None and mask.applies_to(subtask) else None


def _arm_mask(mv, config: dict):
    """The version's arm mask (trainer.dataset.arm_mask), a ConfigError when its config holds a bad one."""
    from services.common.errors import ConfigError
    from trainer.dataset.arm_mask import ArmMask

    try:
        return ArmMask.from_config(config.get("arm_mask"))
    except (ValueError, TypeError, AttributeError) as e:
        raise ConfigError(f"{mv.path}: config.json has a bad arm_mask: {e}") from None


@dataclass
class StepRecord:
    step: int
    stamp_ns: int  # the observation's
    subtask: str
    route: str  # the net that acted ("global", "local", "force", "no_gaze"), "" when none ran
    p_local: float | None
    gaze: np.ndarray | None  # (E, 2) normalised image coordinates (trainer.batch), None without gaze
    action7: np.ndarray | None  # the policy's raw Δ
    sent: Sent
    inference_ms: float  # Policy.act
    step_ms: float  # from the observation to the command sent
    observation: Observation = field(repr=False)
    transition: Transition | None = None  # the transition this step's observation triggered


@dataclass
class EpisodeResult:
    outcome: str  # "done", "timeout", "stopped", "protective_stop", "max_steps"
    steps: int
    transitions: list[Transition]
    reached: str  # the subtask the episode ended in (DONE when finished)
    inference_ms: list[float]
    step_ms: list[float]
    holds: dict[str, int]
    overruns: int
    inference_subtasks: list[str] = field(default_factory=list)  # the subtask of each inference_ms
    step_subtasks: list[str] = field(default_factory=list)  # the subtask of each step_ms
    grip_held_steps: int = 0  # steps whose arm held still while its gripper gripped (transitions.grip_hold)
    deadband_steps: int = 0  # steps whose small closing was not sent (transitions.close_deadband)


class WrenchInput:
    """The F/T rows a version reads, built from observations as its training data was
    (trainer.dataset.steps): the mean wrench of each of the last `history` control periods, oldest first
    (before an episode's first step: its first period; a period without a new sample: the latest
    sample), then the last `window` raw samples (0: all the observation holds). One per episode, called
    once every control period (holds too, as training has a row for every period): it keeps the periods
    it has seen."""

    def __init__(self, window: int, history: int, period_rows: int) -> None:
        self.window, self.history, self.period_rows = window, history, max(1, period_rows)
        self._past: deque[np.ndarray] = deque(maxlen=max(1, history))
        self._stamp_ns: int | None = None  # of the newest row at the previous call

    @classmethod
    def for_policy(cls, policy: LoadedPolicy, spec, period_s: float) -> WrenchInput:
        """For `policy` on a robot with observation spec `spec`; ConfigError when the robot keeps fewer
        F/T rows than one control period or the raw window needs."""
        from services.common.errors import ConfigError

        period_rows = round(spec.wrench_rate_hz * period_s)
        need = max(policy.wrench_window, period_rows if policy.wrench_history else 0)
        if need > spec.wrench_window:
            raise ConfigError(
                f"version {policy.version} reads {need} F/T samples per step; the robot keeps "
                f"{spec.wrench_window} (wrench_window)"
            )
        return cls(policy.wrench_window, policy.wrench_history, period_rows)

    def __call__(self, wrench: np.ndarray, stamp_ns: int | None = None) -> np.ndarray:
        """(rows, 12) newest last, the newest row's `stamp_ns` → (history + window, 12)."""
        raw = wrench[-self.window :] if self.window else wrench
        if not self.history:
            return raw
        silent = stamp_ns is not None and stamp_ns == self._stamp_ns
        self._stamp_ns = stamp_ns
        # a silent sensor's ring is frozen: its period mean is an old period's, training takes the latest
        mean = wrench[-1] if silent else wrench[-self.period_rows :].mean(axis=0)
        if not self._past:
            self._past.extend([mean] * self.history)
        else:
            self._past.append(mean)
        return np.concatenate([np.stack(self._past), raw])


def view_tensor(obs: Observation, size: int, quality: int = JPEG_QUALITY, arm_mask=None):
    """(E, 3, size, size) float32 in [0, 1]: each eye through JPEG and the training decoder, then, with an
    `arm_mask` (trainer.dataset.arm_mask.ArmMask), the arms painted out at the observed joint angles."""
    import simplejpeg
    import torch

    from trainer.dataset.episode import decode_view

    out = np.empty((len(EYES), 3, size, size), np.uint8)  # contiguous CHW: decode_view may return a view
    for i, eye in enumerate(EYES):
        rgb = np.ascontiguousarray(obs.views[eye])
        out[i] = decode_view(simplejpeg.encode_jpeg(rgb, quality=quality, colorspace="RGB"), size)
    if arm_mask is not None:
        q = np.stack([obs.q_rad[arm] for arm in ARMS])[None]
        state7 = np.stack([obs.state7[arm] for arm in ARMS])[None]
        out = arm_mask.apply(out[None], q, state7)[0]
    return torch.from_numpy(out).float().div_(255.0)


class LatencyWindow:
    """Recent per-step latencies (ms) for the status message; thread-safe for readers."""

    def __init__(self, n: int = 600) -> None:
        self._values: deque[float] = deque(maxlen=n)
        self._lock = threading.Lock()

    def add(self, ms: float) -> None:
        with self._lock:
            self._values.append(ms)

    def percentiles(self) -> tuple[float, float]:
        with self._lock:
            values = list(self._values)
        if not values:
            return 0.0, 0.0
        p50, p99 = np.percentile(values, [50, 99])
        return float(p50), float(p99)


class PolicyRuntime:
    """Runs episodes of one loaded policy on one robot. Swapping policies is the caller's business,
    between episodes (`policy` is read once per episode)."""

    def __init__(
        self,
        robot: Robot,
        policy: LoadedPolicy,
        *,
        rule: TransitionRule | None = None,
        control_hz: float = 10.0,
        wall_period_s: float | None = None,
        max_steps: int | None = None,
        last_subtask: str | None = None,
    ) -> None:
        """`last_subtask`: end each episode when that subtask ends (None: run the whole task)."""
        self.robot = robot
        self.last_subtask = last_subtask
        self.policy = policy
        self.rule = rule or TransitionRule()
        self.period_s = 1.0 / control_hz
        # a version the robot cannot feed fails here, before any episode begins (ConfigError)
        policy.check_robot(robot.observation_spec, self.period_s)
        self.wall_period_s = wall_period_s  # None: as fast as the robot steps (the twin in evaluation)
        self.max_steps = max_steps
        self.latency = LatencyWindow()  # whole steps
        self.inference = LatencyWindow()  # Policy.act
        self.subtask = SUBTASKS[0]
        self.mode = "idle"  # "running", "holding", "protective_stop", "idle"
        self.hold_reason = ""
        self.steps_total = 0

    def run_episode(
        self,
        *,
        stop: threading.Event | None = None,
        on_step: Callable[[StepRecord], None] | None = None,
        on_transition: Callable[[Transition], None] | None = None,
    ) -> EpisodeResult:
        policy, robot = self.policy, self.robot
        tracker = SubtaskTracker(self.rule, self.period_s)
        inference, inference_subtasks, step_times, step_subtasks = [], [], [], []
        holds: dict[str, int] = {}
        overruns = grip_held = deadband = 0
        outcome = "done"
        self.mode, self.subtask = "running", tracker.subtask
        next_ns = time.monotonic_ns()
        wrench_input = WrenchInput.for_policy(policy, robot.observation_spec, self.period_s)
        obs = robot.observe()
        step = 0
        while True:
            transition = None
            if step > 0:
                transition = tracker.update(obs.state7, obs.gripper_gap_m)
                if transition is not None:
                    log.info(
                        "%s ended (%s) at %.1f s → %s",
                        transition.ended,
                        transition.reason,
                        transition.at_s,
                        transition.next,
                    )
                    if on_transition is not None:
                        on_transition(transition)
                    if tracker.done or transition.ended == self.last_subtask:
                        outcome = "timeout" if transition.reason == "timeout" else "done"
                        break
            self.subtask = subtask = tracker.subtask
            if stop is not None and stop.is_set():
                outcome = "stopped"
                break
            if self.max_steps is not None and step >= self.max_steps:
                outcome = "max_steps"
                break
            t0 = time.perf_counter_ns()
            if obs.protective_stop:
                sent = robot.hold("protective_stop")
                self._note_hold(holds, "protective_stop")
                self.mode, self.hold_reason = "protective_stop", obs.fault or "protective stop"
                log.error("protective stop (%s): episode ended; a person must clear it", obs.fault)
                outcome = "protective_stop"
                self._record(on_step, step, obs, subtask, None, sent, 0.0, t0, transition)
                break
            action, infer_ms = None, 0.0
            # every control period adds its row to the F/T history, a held one too (as in training)
            window = wrench_input(obs.wrench, obs.wrench_stamp_ns)
            if safety.is_stale(min(obs.stamp_ns, obs.views_stamp_ns), robot.now_ns(), robot.limits):
                sent = robot.hold("stale_observation")
            elif subtask in policy.wrench_subtasks and safety.is_stale(
                obs.wrench_stamp_ns, robot.now_ns(), robot.limits
            ):
                if self.hold_reason != "stale_wrench":
                    log.warning("%s: the F/T rows its networks read stopped coming: holding", subtask)
                sent = robot.hold("stale_wrench")  # frozen forces would steer the force net blind
            else:
                arm = policy.arms.get(subtask, ACTING_ARM[subtask])
                views = view_tensor(obs, policy.view_size_for(subtask), arm_mask=policy.mask_for(subtask))
                t1 = time.perf_counter_ns()
                action = policy.policy.act(subtask, views, obs.state7[arm], window)
                infer_ms = (time.perf_counter_ns() - t1) / 1e6
                inference.append(infer_ms)
                inference_subtasks.append(subtask)
                self.inference.add(infer_ms)
                late = safety.is_stalled(obs.stamp_ns, robot.now_ns(), self.period_s, robot.limits)
                if safety.invalid_vector(action.action7, (7,)):
                    sent = robot.hold("invalid_action")
                elif late:
                    sent = robot.hold("stalled_policy")
                else:
                    delta = action.action7.copy()
                    command_m, gap_m = obs.state7[arm][6], obs.gripper_gap_m[arm]
                    sent_grip = gripper_step(subtask, float(delta[6]), command_m, gap_m, self.rule)
                    if sent_grip != delta[6]:
                        deadband += 1
                        delta[6] = sent_grip
                    if holds_still(subtask, command_m, gap_m, self.rule):
                        delta[:6] = 0.0  # grip without pushing (delta is this step's own copy)
                        grip_held += 1
                    sent = robot.act(Command({arm: apply_action7(obs.state7[arm], delta)}))
            if sent.held:
                self._note_hold(holds, sent.hold_reason)
                self.mode, self.hold_reason = "holding", sent.hold_reason
            else:
                self.mode, self.hold_reason = "running", ""
            step_ms = self._record(on_step, step, obs, subtask, action, sent, infer_ms, t0, transition)
            step_times.append(step_ms)
            step_subtasks.append(subtask)
            self.latency.add(step_ms)
            step += 1
            self.steps_total += 1
            if self.wall_period_s is not None:
                next_ns += int(self.wall_period_s * 1e9)
                wait_ns = next_ns - time.monotonic_ns()
                if wait_ns > 0:
                    (stop.wait if stop is not None else time.sleep)(wait_ns / 1e9)
                else:
                    overruns += 1
                    next_ns = time.monotonic_ns()
            obs = robot.observe()
        if outcome != "protective_stop":
            self.mode, self.hold_reason = "idle", ""
        return EpisodeResult(
            outcome=outcome,
            steps=step,
            transitions=list(tracker.history),
            reached=tracker.subtask,
            inference_ms=inference,
            inference_subtasks=inference_subtasks,
            step_ms=step_times,
            step_subtasks=step_subtasks,
            holds=holds,
            overruns=overruns,
            grip_held_steps=grip_held,
            deadband_steps=deadband,
        )

    @staticmethod
    def _note_hold(holds: dict[str, int], reason: str) -> None:
        holds[reason] = holds.get(reason, 0) + 1

    @staticmethod
    def _record(on_step, step, obs, subtask, action, sent, infer_ms, t0_ns, transition) -> float:
        step_ms = (time.perf_counter_ns() - t0_ns) / 1e6
        if on_step is not None:
            on_step(
                StepRecord(
                    step=step,
                    stamp_ns=obs.stamp_ns,
                    subtask=subtask,
                    route=action.route if action is not None else "",
                    p_local=action.p_local if action is not None else None,
                    gaze=action.gaze if action is not None else None,
                    action7=np.asarray(action.action7) if action is not None else None,
                    sent=sent,
                    inference_ms=infer_ms,
                    step_ms=step_ms,
                    observation=obs,
                    transition=transition,
                )
            )
        return step_ms
