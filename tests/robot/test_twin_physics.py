"""The twin's block physics path (servo controls for a whole block, SimWorld.step_sensed, one noise draw per
block) against the per-step path it replaced (CartesianServo.apply, SimWorld.step, a per-sensor F/T read
with its own noise draws, WrenchRing.push, each step): bit for bit the same episode."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.robot.robot import ARMS, Command, WrenchRing
from services.robot.twin import FT_FORCE_NOISE_N, FT_TORQUE_NOISE_NM, TwinRobot

FULL = int(mujoco.mjtState.mjSTATE_INTEGRATION)


class PerStepTwin(TwinRobot):
    """The twin as it stepped before the block path: everything per physics step, in Python."""

    def _read_wrench(self) -> np.ndarray:
        row = []
        for arm in ARMS:
            force, torque = self.world.wrench_ft(arm)
            row.extend(force + self._noise.normal(0.0, FT_FORCE_NOISE_N, 3))
            row.extend(torque + self._noise.normal(0.0, FT_TORQUE_NOISE_NM, 3))
        return np.asarray(row)

    def _advance(self, duration_s: float) -> None:
        w = self.world
        steps = max(1, round(duration_s / w.model.opt.timestep))
        tick_steps = max(1, round(self.tick_s / w.model.opt.timestep))
        for i in range(steps):
            for servo in self._servos.values():
                servo.apply()
            w.step()
            self._wrench.push(self._read_wrench(), w.time_ns)
            if (i + 1) % tick_steps == 0:
                for callback in self.on_tick:
                    callback()


def _state(robot: TwinRobot) -> np.ndarray:
    m, d = robot.world.model, robot.world.data
    out = np.empty(mujoco.mj_stateSize(m, FULL))
    mujoco.mj_getState(m, d, out, FULL)
    return out


def _episode(robot: TwinRobot, seed: int, ticks: bool) -> list:
    """Both arms move (the left one down to the cap, closing its gripper, and back); returns what was
    observed and the ticks' readings."""
    seen: list = []
    robot.on_tick = (
        [lambda: seen.append(("tick", robot.world.time_ns, robot.world.cap_angle_rad()))] if ticks else []
    )
    robot.begin_episode(seed)
    obs = robot.observe()
    left, right = obs.state7["left"].copy(), obs.state7["right"].copy()
    for i in range(12):
        left[2] += -0.01 if i < 6 else 0.01
        left[6] = max(0.03, left[6] - 0.01)
        right[1] += 0.004
        robot.act(Command({"left": left.copy(), "right": right.copy()}))
        if i == 7:
            robot.act(Command({}))  # a hold: the segments end, the controls stay constant
        o = robot.observe()
        seen.append((o.stamp_ns, o.wrench, o.wrench_stamp_ns, o.q_rad, o.gripper_gap_m, _state(robot)))
    robot._advance(1.237)  # more than one block (BLOCK_STEPS), not a whole number of periods or ticks
    o = robot.observe()
    seen.append((o.wrench, o.wrench_stamp_ns, _state(robot), robot.world.warning_counts()))
    robot.on_tick = []
    return seen


def _same(a, b) -> None:
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _same(a[k], b[k])
    else:
        assert a == b


@pytest.mark.parametrize("ticks", [False, True])
def test_the_block_physics_path_equals_the_per_step_path(ticks: bool) -> None:
    with TwinRobot(render=False, wrench_window=80) as new, PerStepTwin(render=False, wrench_window=80) as old:
        for seed in (0, 5):
            _same(_episode(new, seed, ticks), _episode(old, seed, ticks))


# 50 steps: the segment's own (the one-s path); 60: past its end, the held rows too; "apart": the arms
# commanded one step apart (each its own s)
@pytest.mark.parametrize("n, apart", [(50, False), (60, False), (40, True)])
def test_servo_controls_for_a_block_equal_the_servos_per_step(n: int, apart: bool) -> None:
    with TwinRobot(render=False) as robot:
        w = robot.world
        for arm, servo in robot._servos.items():
            servo.command_joints(w.joint_angles_rad(arm) + 0.05 * (1 if arm == "left" else -1))
            if apart:
                w.data.time += w.model.opt.timestep
        block = robot._servo_ctrl(n)
        d = w.data
        t0 = d.time
        for i in range(n):
            for servo in robot._servos.values():
                servo.apply()
            assert np.array_equal(block[i], d.ctrl[robot._servo_actuators]), i
            d.time += w.model.opt.timestep
        d.time = t0


@pytest.mark.parametrize("k", [0, 1, 5, 7, 8, 19])
def test_wrench_ring_extend_equals_pushing_each_row(k: int) -> None:
    rng = np.random.default_rng(k)
    a, b = WrenchRing(7), WrenchRing(7)
    first = rng.standard_normal(12)
    a.fill(first, 1)
    b.fill(first, 1)
    for _ in range(3):
        rows = rng.standard_normal((k, 12))
        a.extend(rows, 99 + k)
        for row in rows:
            b.push(row, 99 + k)
        assert np.array_equal(a.window(), b.window()) and a.stamp_ns == b.stamp_ns


def test_a_tick_callback_that_commands_a_servo_is_followed_from_the_next_step() -> None:
    def run(robot: TwinRobot) -> list:
        robot.begin_episode(3)
        ticks = [0]

        def nudge() -> None:  # every third tick, the right arm gets a new joint target mid-period
            ticks[0] += 1
            if ticks[0] % 3 == 0:
                servo = robot._servos["right"]
                servo.command_joints(servo.q_command + 0.004)

        robot.on_tick = [nudge]
        for _ in range(4):
            robot.act(Command({}))
        robot.on_tick = []
        o = robot.observe()
        return [o.wrench, o.q_rad, _state(robot)]

    with TwinRobot(render=False) as new, PerStepTwin(render=False) as old:
        _same(run(new), run(old))
