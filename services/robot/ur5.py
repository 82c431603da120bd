"""The UR5 backend: two UR5 arms through ur_rtde, the servo loop in its own process, the cell's devices.

    robot = UR5Robot(UR5Settings(hosts={"left": "192.168.1.11", "right": "192.168.1.12"}))
    with robot:                         # devices opened, servo process started, watchdogs armed
        robot.begin_episode()           # grippers open, both arms to their home joints at home_speed
        ...                             # observe / act at 10 Hz (services.robot.runtime)

`act` (after the safety clamps of services.robot.robot) hands the joint targets to the servo process
(services.robot.servo_loop: servoJ at servo_hz on the monotonic clock, RTDE watchdog, stall hold,
servoStop + stopScript in `finally`) and the gripper openings to the gripper board. `observe` reads the
servo process's state block (actual joints, protective and emergency stop) and the devices
(services.robot.peripherals). A protective stop is surfaced in the observation; the runtime then holds and
ends the episode, and nothing moves until a person clears it on the pendant and the agent restarts.

Limits far below the hardware's, in the servo loop (whatever the policy asks): joints at most
max_joint_speed_rad_s (1.5 rad/s; a UR5 joint turns at up to 3.14 rad/s) accelerating at most
max_joint_accel_rad_s2 (8 rad/s²), homing at 0.3 rad/s (a tenth of the joints' maximum), servoStop
decelerating at 2 m/s² (ur_rtde's default is 10). The policy-facing clamps (services.robot.safety: tip
0.35 m/s and 2.5 rad/s, joint steps) apply before, as on the twin; a command faster than the servo loop's
caps is followed late, never fast.

`rtde_factory` makes the interfaces (default: the ur_rtde package); it is called in the servo process, so
it must be picklable (a module-level object): tests pass a fake controller's factory.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import queue
import time
from dataclasses import dataclass, field, replace

import numpy as np

from services.common.config import limits
from services.robot import servo_loop
from services.robot.peripherals import HardwarePeripherals, PeripheralSettings
from services.robot.robot import ARMS, Observation, ObservationSpec, Robot, RobotError, Sent
from services.robot.safety import SafetyLimits
from services.robot.servo_loop import ServoConfig

log = logging.getLogger("m2r.robot.ur5")

# Home joints (rad) of each arm: the demonstrator's home tip poses on the simulated layout's bases
# (services.sim.demonstrator.home_tip_poses through home_joint_angles). A real cell configures its own.
HOME_Q_RAD = {
    "left": (-0.7443, -1.6734, 1.6979, -1.5953, -1.5708, -2.3151),
    "right": (-0.5106, -1.7282, 2.5765, -0.8483, 0.4493, -1.5708),
}


class URRTDEFactory:
    """The real interfaces (ur_rtde 1.6.5). Picklable: it holds nothing."""

    def control(self, host: str):
        import rtde_control

        return rtde_control.RTDEControlInterface(host)

    def receive(self, host: str):
        import rtde_receive

        return rtde_receive.RTDEReceiveInterface(host)


@dataclass
class UR5Settings:
    hosts: dict[str, str] = field(default_factory=lambda: {"left": "192.168.1.11", "right": "192.168.1.12"})
    servo_hz: float = field(default=125.0, metadata=limits(min=10.0, max=500.0))
    lookahead_s: float = field(default=0.1, metadata=limits(min=0.03, max=0.2))
    gain: float = field(default=300.0, metadata=limits(min=100.0, max=2000.0))
    home_speed_rad_s: float = field(default=0.3, metadata=limits(min=0.01, max=1.0))
    # The servo loop's own joint speed cap, under half a UR5 joint's 3.14 rad/s; the policy-facing step
    # limit (SafetyLimits.max_joint_step_rad × control rate) applies too, whichever is lower.
    max_joint_speed_rad_s: float = field(default=1.5, metadata=limits(min=0.05, max=3.0))
    max_joint_accel_rad_s2: float = field(default=8.0, metadata=limits(min=0.1, max=20.0))
    watchdog_min_hz: float = field(default=10.0, metadata=limits(min=1.0, max=500.0))
    stop_decel: float = field(default=2.0, metadata=limits(min=0.1, max=10.0))
    connect_timeout_s: float = field(default=20.0, metadata=limits(min=0.5, max=300.0))
    home_timeout_s: float = field(default=60.0, metadata=limits(min=1.0, max=600.0))
    home_tolerance_rad: float = field(default=0.01, metadata=limits(min=1e-4, max=0.2))
    # at rest: the joints moved no more than this between two reads of fresh servo ticks
    home_still_rad: float = field(default=1e-4, metadata=limits(min=1e-6, max=0.01))
    home_q_rad: dict[str, list[float]] = field(
        default_factory=lambda: {arm: list(q) for arm, q in HOME_Q_RAD.items()}
    )
    devices: PeripheralSettings = field(default_factory=PeripheralSettings)


class UR5Robot(Robot):
    name = "ur5"

    def __init__(
        self,
        settings: UR5Settings | None = None,
        *,
        control_hz: float = 10.0,
        limits: SafetyLimits | None = None,
        robot_model: str = "ur5",
        rtde_factory=None,
        peripherals=None,
    ) -> None:
        super().__init__(limits=limits, robot_model=robot_model)
        self.settings = settings or UR5Settings()
        missing = set(ARMS) - set(self.settings.hosts)
        if missing:
            raise RobotError(f"ur5: no controller host for the {', '.join(sorted(missing))} arm")
        self.control_hz = control_hz
        self.rtde_factory = rtde_factory if rtde_factory is not None else URRTDEFactory()
        self._peripherals_given = peripherals
        self.peripherals = None
        self._ctx = mp.get_context("spawn")
        self._proc = None
        self._stop = None
        self._errors = None
        self._target = None
        self._state = None
        self._seq = 0
        self._grip_m = dict.fromkeys(ARMS, self.limits.gripper_max_m)
        self._stalls_seen = 0
        self.servo_errors: list[str] = []

    @property
    def observation_spec(self) -> ObservationSpec:
        """At the devices' F/T rate and this robot's control rate, keeping at least a control period of
        F/T samples (a version's F/T history averages each period: services.robot.runtime.WrenchInput)."""
        rate = self.settings.devices.wrench_hz
        base = super().observation_spec
        window = max(base.wrench_window, math.ceil(rate / self.control_hz))
        return replace(base, wrench_rate_hz=rate, wrench_window=window, control_hz=self.control_hz)

    def servo_config(self) -> ServoConfig:
        s = self.settings
        return ServoConfig(
            servo_hz=s.servo_hz,
            control_period_s=1.0 / self.control_hz,
            stall_periods=self.limits.stall_periods,
            lookahead_s=s.lookahead_s,
            gain=s.gain,
            max_joint_speed_rad_s=min(
                s.max_joint_speed_rad_s, self.limits.max_joint_step_rad * self.control_hz
            ),
            max_joint_accel_rad_s2=s.max_joint_accel_rad_s2,
            home_speed_rad_s=s.home_speed_rad_s,
            watchdog_min_hz=s.watchdog_min_hz,
            stop_decel=s.stop_decel,
        )

    def now_ns(self) -> int:
        return time.monotonic_ns()

    # -- life cycle --------------------------------------------------------------------------------------
    def _connect(self) -> None:
        self.peripherals = (
            self._peripherals_given
            if self._peripherals_given is not None
            else HardwarePeripherals(self.settings.devices, window=self.observation_spec.wrench_window)
        )
        self.peripherals.open()
        try:
            self._start_servo()
        except BaseException:
            self.peripherals.close()
            raise

    def _start_servo(self) -> None:
        ctx = self._ctx
        self._target = ctx.Array("d", servo_loop.TARGET_SIZE)
        self._state = ctx.Array("d", servo_loop.STATE_SIZE)
        self._stop = ctx.Event()
        self._errors = ctx.Queue()
        self._seq = 0
        hosts = {arm: self.settings.hosts[arm] for arm in ARMS}
        self._proc = ctx.Process(
            target=servo_loop.run,
            name="m2r-ur5-servo",
            args=(
                self.rtde_factory,
                hosts,
                self.servo_config(),
                self._target,
                self._state,
                self._stop,
                self._errors,
                os.getpid(),
            ),
            daemon=True,
        )
        self._proc.start()
        deadline = time.monotonic() + self.settings.connect_timeout_s
        while self._block(self._state)[servo_loop.S_READY] < 1.0:
            if not self._proc.is_alive() or time.monotonic() > deadline:
                why = self._drain_errors() or "no answer"
                self._stop_servo()
                raise RobotError(f"ur5: the servo process could not connect to {hosts}: {why}")
            time.sleep(0.01)
        self._stalls_seen = 0
        log.info("ur5: servo loop up at %.0f Hz, watchdogs armed (%s)", self.settings.servo_hz, hosts)

    def _disconnect(self) -> None:
        try:
            self._stop_servo()
        finally:
            if self.peripherals is not None:
                self.peripherals.close()
                self.peripherals = None

    def _stop_servo(self) -> None:
        if self._proc is None:
            return
        self._stop.set()
        self._proc.join(5.0)
        if self._proc.is_alive():
            log.error("ur5: servo process did not stop in 5 s; terminating it")
            self._proc.terminate()  # SIGTERM: it leaves through servoStop/stopScript
            self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()  # the watchdogs stop the arms
            self._proc.join(2.0)
        errors = self._drain_errors()
        if errors:
            log.warning("ur5: servo process said: %s", errors)
        self._proc = None

    def _drain_errors(self) -> str:
        if self._errors is None:
            return ""
        while True:
            try:
                self.servo_errors.append(self._errors.get_nowait())
            except (queue.Empty, OSError, ValueError):
                break
        return "; ".join(self.servo_errors)

    # -- episodes ---------------------------------------------------------------------------------------
    def _begin_episode(self, seed: int | None) -> None:
        """Grippers open, both arms to their home joints (the seed is the twin's business; a person sets
        the bottle on a real table)."""
        s = self.settings
        self._grip_m = dict.fromkeys(ARMS, self.limits.gripper_max_m)
        self.peripherals.command_grippers(dict(self._grip_m))
        home = {arm: np.asarray(s.home_q_rad[arm], dtype=float) for arm in ARMS}
        self._write_target(home, servo_loop.MODE_HOME)
        deadline = time.monotonic() + s.home_timeout_s
        before, before_tick = None, -1.0
        while True:
            state = self._checked_state()
            q = np.concatenate([state[servo_loop.S_Q[arm]] for arm in ARMS])
            err = float(np.max(np.abs(q - np.concatenate([home[arm] for arm in ARMS]))))
            ref_err = max(float(np.max(np.abs(state[servo_loop.S_REF[arm]] - home[arm]))) for arm in ARMS)
            # Home means there and at rest: the joints lag the reference, and an episode whose first
            # observation is taken while they still creep would start from a state that is already gone.
            tick = state[servo_loop.S_TICKS]
            still = (
                before is not None
                and tick > before_tick
                and float(np.max(np.abs(q - before))) <= s.home_still_rad
            )
            if err <= s.home_tolerance_rad and ref_err <= 1e-9 and still:
                break
            if tick > before_tick:
                before, before_tick = q, tick
            if self._stopped(state):
                raise RobotError("ur5: a protective or emergency stop interrupted the move home")
            if time.monotonic() > deadline:
                raise RobotError(f"ur5: arms not home after {s.home_timeout_s:.0f} s (off by {err:.3f} rad)")
            time.sleep(0.02)
        self._write_target(home, servo_loop.MODE_HOLD)

    def end_episode(self) -> None:
        """Stop servoing towards targets: hold where the arms are (no stall counted between episodes)."""
        state = self._checked_state()
        self._write_target({arm: state[servo_loop.S_REF[arm]] for arm in ARMS}, servo_loop.MODE_HOLD)

    # -- reading and commanding -----------------------------------------------------------------------
    @staticmethod
    def _block(array) -> np.ndarray:
        with array.get_lock():
            return np.frombuffer(array.get_obj(), dtype=np.float64).copy()

    def _checked_state(self) -> np.ndarray:
        if self._proc is None or not self._proc.is_alive():
            why = self._drain_errors() or "it exited"
            raise RobotError(f"ur5: the servo process is not running ({why})")
        return self._block(self._state)

    @staticmethod
    def _stopped(state: np.ndarray) -> bool:
        return bool(state[servo_loop.S_ESTOP]) or any(state[servo_loop.S_PSTOP[a]] for a in ARMS)

    def _read(self) -> Observation:
        state = self._checked_state()
        stalls = int(state[servo_loop.S_STALLS])
        if stalls > self._stalls_seen:
            self.interventions.count(["stalled_policy"] * (stalls - self._stalls_seen))
            self._stalls_seen = stalls
        dev = self.peripherals.snapshot()
        q = {arm: state[servo_loop.S_Q[arm]].copy() for arm in ARMS}
        faults = [f"{arm} arm protective stop" for arm in ARMS if state[servo_loop.S_PSTOP[arm]]]
        if state[servo_loop.S_ESTOP]:
            faults.append("emergency stop")
        return Observation(
            stamp_ns=int(state[servo_loop.S_STAMP] * 1e9),
            views=dev.views,
            views_stamp_ns=dev.views_stamp_ns,
            q_rad=q,
            state7={arm: self.tip_state7(q[arm], self._grip_m[arm]) for arm in ARMS},
            gripper_gap_m={arm: self._gap(dev.gripper_gap_m, arm) for arm in ARMS},
            wrench=dev.wrench,
            wrench_stamp_ns=dev.wrench_stamp_ns,
            protective_stop=bool(faults),
            fault=", ".join(faults),
        )

    def _gap(self, measured: dict[str, float], arm: str) -> float:
        """The measured opening; the commanded one until the gripper board has reported."""
        value = measured.get(arm, float("nan"))
        return float(value) if np.isfinite(value) else self._grip_m[arm]

    def _write_target(self, q: dict[str, np.ndarray], mode: float) -> None:
        self._seq += 1
        with self._target.get_lock():
            view = np.frombuffer(self._target.get_obj(), dtype=np.float64)
            for arm in ARMS:
                view[servo_loop.T_Q[arm]] = q[arm]
            view[servo_loop.T_MODE] = mode
            view[servo_loop.T_STAMP] = time.monotonic()
            view[servo_loop.T_SEQ] = self._seq

    def _send(self, sent: Sent) -> None:
        self._checked_state()
        self._write_target(sent.q_rad, servo_loop.MODE_SERVO)
        self._grip_m = {arm: float(sent.target7[arm][6]) for arm in ARMS}
        self.peripherals.command_grippers(dict(self._grip_m))

    def servo_counters(self) -> dict[str, int]:
        state = self._block(self._state) if self._state is not None else np.zeros(servo_loop.STATE_SIZE)
        return {
            "servo_ticks": int(state[servo_loop.S_TICKS]),
            "servo_overruns": int(state[servo_loop.S_OVERRUNS]),
            "servo_stalls": int(state[servo_loop.S_STALLS]),
        }
