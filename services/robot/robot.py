"""The `Robot` interface: what the policy runtime drives, for the MuJoCo twin and the real UR5 pair alike.

    with TwinRobot(bottle="A") as robot:          # connect() ... disconnect(), also on errors
        robot.begin_episode(seed=3)                 # twin: the seed's bottle pose; UR5: arms to home
        obs = robot.observe()                       # Observation: stereo views, joint + tip state, F/T
        sent = robot.act(Command({"right": target7}))   # the command really sent, after the clamps

Specs (`observation_spec`, `action_spec`) are known while disconnected. A command holds, per arm, the
absolute target of the paper's 7-D state (x, y, z, roll, pitch, yaw in the arm's base frame; gripper
opening in m); an arm the command leaves out holds its last target. `act` applies the safety rules
(services.robot.safety) against the last command actually sent: invalid values are refused (hold), steps
are clamped, the workspace box is enforced, joint limits and IK failures make that arm hold. Every
intervention is counted by rule in `interventions`. Backends implement only the `_`-methods.

Frames and units: tip poses are base_from_tip of each arm (services.kinematics), state7 angles in rad,
gripper in m, wrench channels as trainer.batch.WRENCH_CHANNELS (left then right; N, N·m, sensor frame),
stamps in ns on the robot's own clock (the twin: simulated time; the UR5: CLOCK_MONOTONIC).
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from services.common.errors import M2RError
from services.kinematics.dh import table
from services.kinematics.fk import fk_tip
from services.kinematics.state import STATE7_NAMES, state7_from_tip
from services.robot import safety
from services.robot.safety import InterventionCounter, SafetyLimits
from trainer import batch as K

log = logging.getLogger("m2r.robot")

ARMS: tuple[str, ...] = ("left", "right")
EYES: tuple[str, ...] = ("left", "right")
WRENCH_CHANNELS: tuple[str, ...] = K.WRENCH_CHANNELS
GLOBAL_VIEW_PX = 256  # the paper's global view, per eye


class RobotError(M2RError):
    """The robot cannot do what was asked (not connected, a controller refused, a device is missing)."""


class NotConnectedError(RobotError):
    pass


@dataclass(frozen=True)
class ObservationSpec:
    """What `observe()` returns, known before connecting."""

    eyes: tuple[str, ...] = EYES
    image_shape: tuple[int, int, int] = (GLOBAL_VIEW_PX, GLOBAL_VIEW_PX, 3)  # H, W, RGB uint8
    arms: tuple[str, ...] = ARMS
    joints: int = 6
    state7_names: tuple[str, ...] = STATE7_NAMES
    wrench_channels: tuple[str, ...] = WRENCH_CHANNELS
    wrench_window: int = 64  # F/T samples kept, newest last
    wrench_rate_hz: float = 500.0
    control_hz: float = 10.0


@dataclass(frozen=True)
class ActionSpec:
    """What `act()` takes: per arm an absolute state7 target in that arm's base frame."""

    arms: tuple[str, ...] = ARMS
    state7_names: tuple[str, ...] = STATE7_NAMES
    limits: SafetyLimits = field(default_factory=SafetyLimits)


@dataclass
class Observation:
    """One reading of the whole robot; every array is the observation's own (never a backend buffer)."""

    stamp_ns: int  # when the joint state was read, robot clock
    views: dict[str, np.ndarray]  # eye → (H, W, 3) uint8 RGB global view
    views_stamp_ns: int
    q_rad: dict[str, np.ndarray]  # arm → (6,)
    state7: dict[str, np.ndarray]  # arm → (7,) measured tip (FK of q) + the gripper's commanded opening
    gripper_gap_m: dict[str, float]  # arm → measured opening
    wrench: np.ndarray  # (wrench_window, 12), newest last
    wrench_stamp_ns: int  # of the newest wrench row
    protective_stop: bool = False  # the controller stopped an arm; nothing moves until a person clears it
    fault: str = ""  # why, when protective_stop


@dataclass
class Command:
    """Targets for one control step: arm → (7,) absolute state7 (arms left out hold)."""

    target7: dict[str, np.ndarray]


@dataclass
class Sent:
    """What `act` really commanded: per arm the state7 target and its joint solution, and why it differs."""

    target7: dict[str, np.ndarray]
    q_rad: dict[str, np.ndarray]
    interventions: tuple[str, ...] = ()  # safety rules that changed this step (empty: sent as asked)
    held: bool = False  # every arm held its previous target (the command was refused or not possible)
    hold_reason: str = ""


class Robot(ABC):
    """The two-arm robot; subclasses provide `_connect`, `_disconnect`, `_begin_episode`, `_read`,
    `_send`, `now_ns`. Not thread-safe: one control loop drives it."""

    name = "robot"

    def __init__(self, *, limits: SafetyLimits | None = None, robot_model: str = "ur5") -> None:
        self.limits = limits or SafetyLimits()
        self.robot_model = robot_model
        self.dh = table(robot_model)
        self.interventions = InterventionCounter()
        self._connected = False
        self._last: Sent | None = None  # the last command sent (the reference for the step limits)
        self._seen: Observation | None = None  # the last observation returned in this episode

    # -- specs (known while disconnected) -------------------------------------------------------------
    @property
    def observation_spec(self) -> ObservationSpec:
        return ObservationSpec()

    @property
    def action_spec(self) -> ActionSpec:
        return ActionSpec(limits=self.limits)

    @property
    def is_connected(self) -> bool:
        return self._connected

    # -- life cycle ----------------------------------------------------------------------------------
    def connect(self) -> None:
        if self._connected:
            raise RobotError(f"{self.name}: already connected")
        self._connect()
        self._connected = True
        self._last = self._seen = None

    def disconnect(self) -> None:
        if not self._connected:
            return
        try:
            self._disconnect()
        finally:
            self._connected = False
            self._last = self._seen = None

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def begin_episode(self, seed: int | None = None) -> None:
        """Put the robot at its start: the twin resets its world from `seed`; the UR5 moves home."""
        self._require()
        self._begin_episode(seed)
        self._last = self._seen = None

    # -- the control step ----------------------------------------------------------------------------
    def observe(self) -> Observation:
        self._require()
        self._seen = self._read()
        return self._seen

    def act(self, command: Command) -> Sent:
        """Clamp `command` by the safety rules, send it, return what was sent."""
        self._require()
        previous = self._previous()
        reasons: list[str] = []
        if not isinstance(command, Command) or not isinstance(command.target7, Mapping):
            return self.hold("invalid_action")
        unknown = set(command.target7) - set(ARMS)
        if unknown:
            return self.hold("invalid_action")
        target7, q = {}, {}
        for arm in ARMS:
            prev7, prev_q = previous.target7[arm], previous.q_rad[arm]
            if arm not in command.target7:
                target7[arm], q[arm] = prev7, prev_q
                continue
            raw = command.target7[arm]
            problem = safety.invalid_vector(raw, (7,))
            if problem:
                log.debug("%s: %s arm target refused: %s", self.name, arm, problem)
                return self.hold("invalid_action")
            clamped, why = safety.clamp_target(prev7, np.asarray(raw, dtype=float), self.limits, arm)
            # The joints: IK nearest the last joint command; a step shortened or held (the gripper still
            # moves: it needs no IK) when a joint would jump or leave its limits or there is no solution.
            target7[arm], q[arm], failures = safety.resolve_step(prev7, clamped, prev_q, self.dh, self.limits)
            reasons.extend(why + failures)
        sent = Sent(target7, q, tuple(dict.fromkeys(reasons)))
        return self._dispatch(sent)

    def hold(self, reason: str) -> Sent:
        """Send the previous command again (every arm keeps its target) and count `reason`."""
        self._require()
        previous = self._previous()
        sent = Sent(
            {a: previous.target7[a].copy() for a in ARMS},
            {a: previous.q_rad[a].copy() for a in ARMS},
            (reason,),
            held=True,
            hold_reason=reason,
        )
        return self._dispatch(sent)

    def _dispatch(self, sent: Sent) -> Sent:
        self.interventions.count(sent.interventions)
        self._send(sent)
        self._last = Sent(
            {a: v.copy() for a, v in sent.target7.items()}, {a: v.copy() for a, v in sent.q_rad.items()}
        )
        return sent

    def _previous(self) -> Sent:
        """The last command sent; at an episode's start, the measured state (what holding means then):
        the one the caller last observed, so a hold or an untouched arm sends what the policy saw even while
        the arms still settle at home."""
        if self._last is None:
            obs = self._seen if self._seen is not None else self._read()
            self._last = Sent({a: obs.state7[a].copy() for a in ARMS}, {a: obs.q_rad[a].copy() for a in ARMS})
        return self._last

    @property
    def last_sent(self) -> Sent | None:
        return self._last

    def _require(self) -> None:
        if not self._connected:
            raise NotConnectedError(f"{self.name}: not connected (call connect() or use `with`)")

    def tip_state7(self, q_rad: np.ndarray, gripper_m: float) -> np.ndarray:
        """The state7 of joint angles: FK to the tip in the base frame, with the gripper opening."""
        return state7_from_tip(fk_tip(q_rad, self.dh), gripper_m)

    # -- what a backend provides ----------------------------------------------------------------------
    @abstractmethod
    def now_ns(self) -> int:
        """The robot's clock (the one observation stamps use), ns."""

    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _disconnect(self) -> None: ...

    @abstractmethod
    def _begin_episode(self, seed: int | None) -> None: ...

    @abstractmethod
    def _read(self) -> Observation: ...

    @abstractmethod
    def _send(self, sent: Sent) -> None:
        """Command these joint targets and gripper openings; the twin also advances one control period."""


class WrenchRing:
    """The newest `n` F/T rows (12 channels), oldest first on read; filled with the first row at start."""

    def __init__(self, n: int) -> None:
        if n < 1:
            raise ValueError(f"a wrench window needs at least one row, got {n}")
        self._rows = np.zeros((n, len(WRENCH_CHANNELS)))
        self._head = 0  # where the next row goes (= the oldest row)
        self.stamp_ns = 0

    def fill(self, row: np.ndarray, stamp_ns: int) -> None:
        self._rows[:] = row
        self._head = 0
        self.stamp_ns = stamp_ns

    def push(self, row: np.ndarray, stamp_ns: int) -> None:
        self._rows[self._head] = row
        self._head = (self._head + 1) % len(self._rows)
        self.stamp_ns = stamp_ns

    def extend(self, rows: np.ndarray, stamp_ns: int) -> None:
        """push() each of `rows` (k, 12) in order, the newest stamped `stamp_ns`: one write per slot."""
        k, n = len(rows), len(self._rows)
        if k == 0:
            return
        keep = min(k, n)  # older rows would be overwritten within this call
        first = (self._head + k - keep) % n
        split = min(keep, n - first)  # up to the ring's end, then from its start
        self._rows[first : first + split] = rows[k - keep : k - keep + split]
        self._rows[: keep - split] = rows[k - keep + split :]
        self._head = (self._head + k) % n
        self.stamp_ns = stamp_ns

    def window(self) -> np.ndarray:
        """(n, 12), a copy, newest last."""
        return np.roll(self._rows, -self._head, axis=0)
