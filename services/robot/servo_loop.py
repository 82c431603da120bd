"""The UR5 servo process: both arms' ur_rtde interfaces, servoJ at the servo rate on the monotonic clock.

It runs in its own process (multiprocessing, spawn) so that nothing the agent does — inference, Zenoh,
garbage collection, a crash — can delay or stop the servo stream without the controllers noticing:

    parent (UR5Robot.act, 10 Hz)  ──target block──▶  this loop (servo_hz, e.g. 125 Hz on a CB3)
                                  ◀──state block───  actual joints, protective/emergency stop, counters

Every tick: read both arms' state (getActualQ, isProtectiveStopped, isEmergencyStopped), take the newest
target, move the servo reference along a straight joint-space segment from where it was to the target
over one control period, its velocity limited to max_joint_speed_rad_s (below the UR5's 3.14 rad/s) and
its acceleration to max_joint_accel_rad_s2 (braking in time: never faster than sqrt(2·a·distance) left),
send servoJ to both arms, kick both RTDE watchdogs, publish the state, sleep to the next tick of the
monotonic schedule (a late tick is counted and the schedule restarts from now).

Safety behaviour:
- The RTDE watchdog is armed at connect (setWatchdog(watchdog_min_hz)): if this process stops kicking it
  (killed, hung), each controller stops the arm on its own.
- No new target for stall_periods control periods (a stalled policy or a dead parent process) → the
  reference freezes where it is (hold position), counted as a stall event.
- The parent process gone (its pid no longer our parent) → stop.
- A protective or emergency stop on either arm → no servo commands until a person clears it; the state
  block says so and the reference follows the actual joints (no jump when it resumes).
- Leaving for any reason (stop request, SIGTERM, an exception): servoStop(stop_decel) and stopScript() on
  both arms, in `finally`, then the interfaces are disconnected.

Block layouts are the index constants below; floats, seconds on time.monotonic().
"""

from __future__ import annotations

import logging
import os
import signal
import time
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("m2r.robot.servo")

ARMS = ("left", "right")

# target block (parent → servo loop)
T_SEQ, T_STAMP, T_MODE = 0, 1, 2
T_Q = {"left": slice(3, 9), "right": slice(9, 15)}
TARGET_SIZE = 15
MODE_HOLD, MODE_SERVO, MODE_HOME = 0.0, 1.0, 2.0

# state block (servo loop → parent)
S_SEQ, S_STAMP, S_READY = 0, 1, 2
S_Q = {"left": slice(3, 9), "right": slice(9, 15)}
S_REF = {"left": slice(15, 21), "right": slice(21, 27)}
S_PSTOP = {"left": 27, "right": 28}
S_ESTOP = 29
S_HOLDING, S_STALLS, S_OVERRUNS, S_TICKS = 30, 31, 32, 33
S_SAFETY_MODE = {"left": 34, "right": 35}
STATE_SIZE = 36


@dataclass(frozen=True)
class ServoConfig:
    servo_hz: float = 125.0  # CB3: 125 Hz; e-series: up to 500 Hz
    control_period_s: float = 0.1  # how often the parent sends a target (10 Hz)
    stall_periods: float = 2.0
    lookahead_s: float = 0.1  # servoJ lookahead time, 0.03-0.2
    gain: float = 300.0  # servoJ proportional gain, 100-2000
    max_joint_speed_rad_s: float = 1.5
    max_joint_accel_rad_s2: float = 8.0
    home_speed_rad_s: float = 0.3
    watchdog_min_hz: float = 10.0
    stop_decel: float = 2.0  # servoStop(a): tool deceleration, m/s² (ur_rtde's default is 10)


class _Block:
    """Read/write a multiprocessing.Array('d') under its lock."""

    def __init__(self, array) -> None:
        self.array = array

    def read(self) -> np.ndarray:
        with self.array.get_lock():
            return np.frombuffer(self.array.get_obj(), dtype=np.float64).copy()

    def write(self, values: list[tuple[int | slice, object]]) -> None:
        with self.array.get_lock():
            view = np.frombuffer(self.array.get_obj(), dtype=np.float64)
            for index, value in values:
                view[index] = value


def _segment_point(q_from: np.ndarray, q_to: np.ndarray, s: float) -> np.ndarray:
    return q_from + min(max(s, 0.0), 1.0) * (q_to - q_from)


def limited_step(
    ref: np.ndarray, velocity: np.ndarray, desired: np.ndarray, dt: float, v_max: float, a_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """The reference one tick towards `desired` (new ref, new velocity) with |v| ≤ v_max, |Δv| ≤ a_max·dt
    and no faster than it can stop in the distance left, so it does not overshoot."""
    error = desired - ref
    v_brake = np.sqrt(2.0 * a_max * np.abs(error))
    v_want = np.clip(error / dt, -np.minimum(v_max, v_brake), np.minimum(v_max, v_brake))
    v = velocity + np.clip(v_want - velocity, -a_max * dt, a_max * dt)
    step = v * dt
    # never step past the desired point (the last tick of an approach)
    step = np.where(np.abs(step) > np.abs(error), error, step)
    return ref + step, step / dt


def run(factory, hosts: dict[str, str], config: ServoConfig, target, state, stop, errors, parent_pid) -> None:
    """The process's main function (see the module docstring). `factory` makes the ur_rtde interfaces."""
    signal.signal(signal.SIGTERM, lambda *_: stop.set())  # terminate() → leave through `finally`
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops us in order
    target_block, state_block = _Block(target), _Block(state)
    control: dict = {}
    receive: dict = {}
    try:
        for arm in ARMS:
            receive[arm] = factory.receive(hosts[arm])
            control[arm] = factory.control(hosts[arm])
            control[arm].setWatchdog(config.watchdog_min_hz)
        _loop(config, control, receive, target_block, state_block, stop, parent_pid)
    except Exception as e:  # the process boundary: report it to the parent, then stop the arms below
        errors.put(f"{type(e).__name__}: {e}")
    finally:
        for arm, c in control.items():
            for call, args in (("servoStop", (config.stop_decel,)), ("stopScript", ()), ("disconnect", ())):
                try:
                    getattr(c, call)(*args)
                except (RuntimeError, OSError, EOFError) as e:
                    errors.put(f"{arm} arm: {call} failed: {e}")
        for r in receive.values():
            try:
                r.disconnect()
            except (RuntimeError, OSError, EOFError) as e:
                errors.put(f"receive disconnect failed: {e}")


def _loop(config: ServoConfig, control, receive, target_block, state_block, stop, parent_pid) -> None:
    dt = 1.0 / config.servo_hz
    home_step = config.home_speed_rad_s * dt
    stall_s = config.stall_periods * config.control_period_s
    actual = {arm: np.asarray(receive[arm].getActualQ(), dtype=float) for arm in ARMS}
    ref = {arm: actual[arm].copy() for arm in ARMS}
    velocity = {arm: np.zeros(6) for arm in ARMS}
    seg_from = {arm: ref[arm].copy() for arm in ARMS}
    seg_to = {arm: ref[arm].copy() for arm in ARMS}
    seg_t0 = time.monotonic()
    last_seq = target_block.read()[T_SEQ]
    last_target_s = seg_t0
    holding = False
    stalls = overruns = ticks = 0
    state_block.write([(S_READY, 1.0)])
    next_s = time.monotonic()
    while not stop.is_set():
        if os.getppid() != parent_pid:
            raise RuntimeError("the robot agent process is gone")
        now = time.monotonic()
        t = target_block.read()
        mode = t[T_MODE]
        if t[T_SEQ] != last_seq:
            last_seq, last_target_s, seg_t0, holding = t[T_SEQ], now, now, False
            for arm in ARMS:
                seg_from[arm], seg_to[arm] = ref[arm].copy(), t[T_Q[arm]].copy()
        if mode == MODE_SERVO and not holding and now - last_target_s > stall_s:
            holding = True
            stalls += 1
            for arm in ARMS:
                seg_from[arm], seg_to[arm] = ref[arm].copy(), ref[arm].copy()
        pstop = {arm: bool(receive[arm].isProtectiveStopped()) for arm in ARMS}
        estop = any(bool(receive[arm].isEmergencyStopped()) for arm in ARMS)
        safety_mode = {arm: float(receive[arm].getSafetyMode()) for arm in ARMS}
        for arm in ARMS:
            actual[arm] = np.asarray(receive[arm].getActualQ(), dtype=float)
        if estop or any(pstop.values()):
            for arm in ARMS:  # no commands; the reference follows the arm so nothing jumps afterwards
                ref[arm] = actual[arm].copy()
                velocity[arm] = np.zeros(6)
                seg_from[arm] = seg_to[arm] = ref[arm].copy()
        else:
            for arm in ARMS:
                if mode == MODE_HOME:
                    ref[arm] = ref[arm] + np.clip(seg_to[arm] - ref[arm], -home_step, home_step)
                    velocity[arm] = np.zeros(6)
                elif mode == MODE_SERVO:
                    s = (now - seg_t0) / config.control_period_s
                    desired = _segment_point(seg_from[arm], seg_to[arm], s)
                    ref[arm], velocity[arm] = limited_step(
                        ref[arm],
                        velocity[arm],
                        desired,
                        dt,
                        config.max_joint_speed_rad_s,
                        config.max_joint_accel_rad_s2,
                    )
                else:
                    velocity[arm] = np.zeros(6)
                control[arm].servoJ(
                    [float(v) for v in ref[arm]], 0.0, 0.0, dt, config.lookahead_s, config.gain
                )
        for arm in ARMS:
            control[arm].kickWatchdog()
        ticks += 1
        values = [(S_STAMP, now), (S_ESTOP, float(estop)), (S_HOLDING, float(holding))]
        values += [(S_STALLS, stalls), (S_OVERRUNS, overruns), (S_TICKS, ticks), (S_SEQ, ticks)]
        for arm in ARMS:
            values += [(S_Q[arm], actual[arm]), (S_REF[arm], ref[arm])]
            values += [(S_PSTOP[arm], float(pstop[arm])), (S_SAFETY_MODE[arm], safety_mode[arm])]
        state_block.write(values)
        next_s += dt
        wait = next_s - time.monotonic()
        if wait > 0:
            stop.wait(wait)
        else:
            overruns += 1
            next_s = time.monotonic()
