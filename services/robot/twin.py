"""The twin backend: the robot variant of the MuJoCo world (services/sim), stepped at a fixed dt.

Each `act` advances the simulation by one control period (1/control_hz): the command goes through the
sim's servoL path (services.sim.servo.CartesianServo: joint servos tracking a straight joint-space segment
to the new joint command over the period, velocity fed forward, like a UR controller executing servoL),
the grippers get their opening commands, and physics runs at its own 500 Hz. The IK is solved once, by the
safety layer (Robot.act → safety.resolve_step: the same ik_tip_nearest seeded by the last joint command
that CartesianServo.command uses, plus the joint-limit and joint-step checks that shorten a step or make
an arm hold). The F/T sensors are read at every physics step (500 Hz, the master rig's rate) with the same
Gaussian noise as the sim rig's sensors.
`observe` renders the two 256×256 global views the head camera would give (the paper's crops).

An episode starts from a seed exactly as a demonstration with that seed did (services.sim.rig): the bottle
pose and cap torque of `episode_setup(seed)` and the demonstrator's home tip poses for that seed. The sim
world stays reachable as `.world` for the success detectors of the evaluation (ground truth the real
robot does not have); `on_tick` callbacks run every `tick_s` of simulated time (the detectors' rate).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from services.kinematics.tool import GRIPPER_OPEN_MAX_M
from services.robot.robot import ARMS, Observation, Robot, RobotError, Sent, WrenchRing
from services.robot.safety import SafetyLimits

log = logging.getLogger("m2r.robot.twin")

FT_FORCE_NOISE_N = 0.03  # services.sim.rig.RigConfig's sensor noise, so the twin reads like the rig
FT_TORQUE_NOISE_NM = 0.0015
SETTLE_S = 0.1  # the world settles (bottle on the table) before an episode's first observation


class TwinRobot(Robot):
    name = "twin"

    def __init__(
        self,
        bottle: str = "A",
        *,
        control_hz: float = 10.0,
        render: bool = True,
        limits: SafetyLimits | None = None,
        robot_model: str = "ur5",
        wrench_window: int = 64,
        tick_s: float = 0.01,
    ) -> None:
        super().__init__(limits=limits, robot_model=robot_model)
        if control_hz <= 0:
            raise ValueError(f"control_hz must be positive, got {control_hz}")
        self.bottle = bottle
        self.control_hz = control_hz
        self.render = render
        self.wrench_window = wrench_window
        self.tick_s = tick_s
        self.world = None
        self.on_tick: list[Callable[[], None]] = []
        self.seed: int | None = None
        self._renderer = None
        self._servos: dict = {}
        self._grip_m = dict.fromkeys(ARMS, GRIPPER_OPEN_MAX_M)
        self._wrench = WrenchRing(wrench_window)
        self._noise = np.random.default_rng(0)

    @property
    def observation_spec(self):
        from dataclasses import replace

        return replace(super().observation_spec, wrench_window=self.wrench_window, control_hz=self.control_hz)

    @property
    def period_s(self) -> float:
        return 1.0 / self.control_hz

    def now_ns(self) -> int:
        return self.world.time_ns if self.world is not None else 0

    # -- life cycle --------------------------------------------------------------------------------------
    def _connect(self) -> None:
        from services.sim.scene import SceneConfig
        from services.sim.world import SimWorld

        self.world = SimWorld(SceneConfig(variant="robot", bottle=self.bottle, robot=self.robot_model))
        if self.render:
            import mujoco

            from services.sim.render import StereoRenderer

            try:
                self._renderer = StereoRenderer(self.world.model)
            except (RuntimeError, mujoco.FatalError) as e:  # no GL context could be made
                raise RobotError(f"twin: cannot render the stereo views (MUJOCO_GL=egl?): {e}") from e
        self._begin_episode(0)

    def _disconnect(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.world = None
        self._servos = {}

    def _begin_episode(self, seed: int | None) -> None:
        from services.sim.demonstrator import home_tip_poses
        from services.sim.rig import episode_setup, home_joint_angles
        from services.sim.servo import CartesianServo

        w = self.world
        self.seed = 0 if seed is None else int(seed)
        setup = episode_setup(self.seed, w)
        home = home_tip_poses(np.random.default_rng([self.seed, 1]))  # the demonstration's own draw
        w.reset(setup, home_joint_angles(w, home), gripper_open_m=GRIPPER_OPEN_MAX_M)
        self._servos = {arm: CartesianServo(w, arm, period_s=self.period_s) for arm in ARMS}
        self._grip_m = dict.fromkeys(ARMS, GRIPPER_OPEN_MAX_M)
        self._noise = np.random.default_rng([self.seed, 2])
        self._wrench.fill(self._read_wrench(), w.time_ns)
        self._advance(SETTLE_S)
        self.setup = setup

    # -- reading --------------------------------------------------------------------------------------
    def _read_wrench(self) -> np.ndarray:
        row = []
        for arm in ARMS:
            force, torque = self.world.wrench_ft(arm)
            row.extend(force + self._noise.normal(0.0, FT_FORCE_NOISE_N, 3))
            row.extend(torque + self._noise.normal(0.0, FT_TORQUE_NOISE_NM, 3))
        return np.asarray(row)

    def _read(self) -> Observation:
        w = self.world
        if self._renderer is not None:
            left, right = self._renderer.render(w.data)
        else:
            shape = self.observation_spec.image_shape
            left, right = np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)
        q = {arm: w.joint_angles_rad(arm) for arm in ARMS}
        return Observation(
            stamp_ns=w.time_ns,
            views={"left": left, "right": right},
            views_stamp_ns=w.time_ns,
            q_rad=q,
            state7={arm: self.tip_state7(q[arm], self._grip_m[arm]) for arm in ARMS},
            gripper_gap_m={arm: w.gripper_gap_m(arm) for arm in ARMS},
            wrench=self._wrench.window(),
            wrench_stamp_ns=self._wrench.stamp_ns,
        )

    # -- commanding ------------------------------------------------------------------------------------
    def _send(self, sent: Sent) -> None:
        w = self.world
        for arm in ARMS:
            self._servos[arm].command_joints(sent.q_rad[arm])
            self._grip_m[arm] = float(sent.target7[arm][6])
            w.set_gripper(arm, self._grip_m[arm])
        self._advance(self.period_s)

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
