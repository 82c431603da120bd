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

Physics runs in blocks (a period's 50 steps): the servo controls of every step of the block are computed at
once (the servos' straight joint segments are known for the period) and its F/T noise taken from rows drawn
ahead; the steps run in C through SimWorld.step_sensed, which returns the sensor readings after each step,
in one piece, or in pieces ending at each `tick_s` while `on_tick` has callbacks (a callback that commands a
servo is followed from the next step). Bit for bit what stepping one at a time with CartesianServo.apply and
a sensor read after each step gives (tests/robot/test_twin_physics.py).

An episode starts from a seed exactly as a demonstration with that seed did (services.sim.rig): the bottle
pose and cap torque of `episode_setup(seed)` and the demonstrator's home tip poses for that seed. The sim
world stays reachable as `.world` for the success detectors of the evaluation (ground truth the real
robot does not have); `on_tick` callbacks run every `tick_s` of simulated time (the detectors' rate).
"""

from __future__ import annotations

import logging
import operator
from collections.abc import Callable

import numpy as np

from services.kinematics.tool import GRIPPER_OPEN_MAX_M
from services.robot.robot import ARMS, Observation, Robot, RobotError, Sent, WrenchRing
from services.robot.safety import SafetyLimits

log = logging.getLogger("m2r.robot.twin")

FT_FORCE_NOISE_N = 0.03  # services.sim.rig.RigConfig's sensor noise, so the twin reads like the rig
FT_TORQUE_NOISE_NM = 0.0015
# per wrench channel (trainer.batch.WRENCH_CHANNELS: per arm force xyz then torque xyz)
FT_NOISE_SD = np.tile(np.repeat([FT_FORCE_NOISE_N, FT_TORQUE_NOISE_NM], 3), len(ARMS))
BLOCK_STEPS = 500  # at most this many steps get their controls and noise at once (one step_sensed call)
NOISE_AHEAD_ROWS = 1000  # F/T noise rows drawn at once (20 control periods)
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
        # which trial from the same seed this is: 0 starts the arms where the seed's demonstration did and
        # draws its sensor noise; a later one draws the arms' home jitter and the noise afresh, so an
        # evaluation that uses a start again runs another trial, not the same one (deterministic physics)
        self.repeat = 0
        self._renderer = None
        self._servos: dict = {}
        self._grip_m = dict.fromkeys(ARMS, GRIPPER_OPEN_MAX_M)
        self._wrench = WrenchRing(wrench_window)
        self._reseed_noise([0])
        self._ft_adr = np.zeros(0, int)  # sensordata addresses of the 12 wrench channels
        self._ft_all = False  # they are all of sensordata, in order
        self._servo_actuators = np.zeros(0, int)  # the servos' joint actuators, in self._servos order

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
        arms = self.world.arms
        self._ft_adr = np.concatenate(
            [
                np.r_[a.ft_force_adr : a.ft_force_adr + 3, a.ft_torque_adr : a.ft_torque_adr + 3]
                for a in map(arms.get, ARMS)
            ]
        )
        self._ft_all = np.array_equal(self._ft_adr, np.arange(self.world.model.nsensordata))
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
        extra = [self.repeat] if self.repeat else []
        home = home_tip_poses(np.random.default_rng([self.seed, 1, *extra]))  # repeat 0: the demo's own draw
        w.reset(setup, home_joint_angles(w, home), gripper_open_m=GRIPPER_OPEN_MAX_M)
        self._servos = {arm: CartesianServo(w, arm, period_s=self.period_s) for arm in ARMS}
        self._servo_actuators = np.concatenate([w.arms[arm].actuators for arm in self._servos])
        self._grip_m = dict.fromkeys(ARMS, GRIPPER_OPEN_MAX_M)
        self._reseed_noise([self.seed, 2, *extra])
        self._wrench.fill(self._read_wrench(), w.time_ns)
        self._advance(SETTLE_S)
        self.setup = setup

    # -- reading --------------------------------------------------------------------------------------
    def _read_wrench(self) -> np.ndarray:
        """One noisy F/T row now (the noise drawn channel by channel, as the blocks draw it)."""
        return self.world.data.sensordata[self._ft_adr] + self._ft_noise(1)[0]

    def _read(self) -> Observation:
        w = self.world
        if self._renderer is not None:
            left, right = self._renderer.render(w.data)
        else:
            shape = self.observation_spec.image_shape
            left, right = np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)
        q = {arm: w.joint_angles_rad(arm) for arm in ARMS}
        # the twin's protective stop: the state diverged and MuJoCo put the whole scene back to its start,
        # so nothing it shows now follows from the commands sent
        fault = w.instability()
        return Observation(
            stamp_ns=w.time_ns,
            views={"left": left, "right": right},
            views_stamp_ns=w.time_ns,
            q_rad=q,
            state7={arm: self.tip_state7(q[arm], self._grip_m[arm]) for arm in ARMS},
            gripper_gap_m={arm: w.gripper_gap_m(arm) for arm in ARMS},
            wrench=self._wrench.window(),
            wrench_stamp_ns=self._wrench.stamp_ns,
            protective_stop=bool(fault),
            fault=fault,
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
        """Physics for `duration_s`: in blocks of at most BLOCK_STEPS steps whose servo controls and F/T
        noise are made at once, stepped in pieces that end at each `tick_s` while on_tick has callbacks."""
        w = self.world
        dt = w.model.opt.timestep
        steps = max(1, round(duration_s / dt))
        tick_steps = max(1, round(self.tick_s / dt))
        done = 0
        while done < steps:
            block = min(steps - done, BLOCK_STEPS)
            ctrl = self._servo_ctrl(block)
            noise = self._ft_noise(block)
            servos = self._servo_key() if self.on_tick else None
            at = 0
            while at < block:
                n = min(block - at, tick_steps - done % tick_steps) if self.on_tick else block - at
                self._physics(None if ctrl is None else ctrl[at : at + n], noise[at : at + n])
                at, done = at + n, done + n
                if done % tick_steps == 0 and self.on_tick:
                    for callback in self.on_tick:
                        callback()
                    if (
                        ctrl is not None
                        and at < block
                        and any(map(operator.is_not, self._servo_key(), servos))
                    ):
                        ctrl[at:] = self._servo_ctrl(block - at)  # a callback commanded a servo
                        servos = self._servo_key()

    def _ft_noise(self, n: int) -> np.ndarray:
        """(n, 12) F/T noise, the next n rows of normal(0.0, sd) drawn channel by channel (Generator.normal
        is loc + scale · standard_normal; the array-scale form of it is slower). Drawn NOISE_AHEAD_ROWS rows
        at a time: standard_normal fills its output from the generator's stream in order, so the rows are
        the values drawing n rows each time would give. Read-only (a view of the rows drawn ahead)."""
        at, ahead = self._noise_at, self._noise_ahead
        if at + n > len(ahead):
            z = self._noise.standard_normal((max(n, NOISE_AHEAD_ROWS) - (len(ahead) - at), len(FT_NOISE_SD)))
            z *= FT_NOISE_SD
            z += 0.0
            ahead = self._noise_ahead = np.concatenate([ahead[at:], z])
            at = 0
        self._noise_at = at + n
        return ahead[at : at + n]

    def _reseed_noise(self, seed: list[int]) -> None:
        self._noise = np.random.default_rng(seed)
        self._noise_ahead, self._noise_at = np.empty((0, len(FT_NOISE_SD))), 0

    def _physics(self, ctrl: np.ndarray | None, noise: np.ndarray) -> None:
        """len(noise) physics steps with these servo controls; the noisy F/T row after each into the ring."""
        w = self.world
        sensed = w.step_sensed(len(noise), ctrl, self._servo_actuators if ctrl is not None else None)
        rows = sensed if self._ft_all else sensed[:, self._ft_adr]  # step_sensed's own array: added in place
        rows += noise
        self._wrench.extend(rows, w.time_ns)

    def _servo_key(self) -> list:
        """What a servo command replaces (JointSegment.retarget assigns new arrays): compare with `is`."""
        return [x for s in self._servos.values() for x in (s.segment, s.segment.q_from, s.segment.q_to)]

    def _servo_ctrl(self, n: int) -> np.ndarray | None:
        """The joint controls CartesianServo.apply sets before each of the next n steps, (n, 6·arms) for
        self._servo_actuators (None without servos): JointSegment.at for the times of n steps at once, with
        the velocity fed forward as SimWorld.set_joint_targets feeds it."""
        if not self._servos:
            return None
        w = self.world
        segments = [servo.segment for servo in self._servos.values()]
        t = np.full(n, w.model.opt.timestep)
        t[0] = w.data.time
        t = np.add.accumulate(t)[:, None]  # data.time before each step, summed as mj_step sums it
        arms = tuple(self._servos)
        first = segments[0]
        if all(g.t_from == first.t_from and g.duration_s == first.duration_s for g in segments):
            # The usual block (every arm commanded at one time, for one period): one s for all arms, and
            # if no step falls before or past the segments, no clipping or holding. The same operations
            # on the same numbers as below, in fewer numpy calls (the twin's Python per control period).
            s = (t - first.t_from) / first.duration_s  # (n, 1)
            if s[0, 0] >= 0.0 and s[-1, 0] < 1.0:
                q_from = np.concatenate([g.q_from for g in segments])
                span = np.concatenate([g.q_to for g in segments]) - q_from
                q = (q_from + s * span).reshape(n, len(arms), -1)
                return w.joint_ctrl(arms, q, (span / first.duration_s).reshape(len(arms), -1)).reshape(n, -1)
        t_from = np.array([g.t_from for g in segments])
        duration = np.array([g.duration_s for g in segments])
        q_from = np.array([g.q_from for g in segments])  # (arms, joints)
        q_to = np.array([g.q_to for g in segments])
        s = (t - t_from) / duration  # (n, arms)
        if w.data.time < max(g.t_from for g in segments):  # one starts later (not made by command_joints)
            s = np.where(s < 0.0, 0.0, s)  # max(s, 0.0)
        ended = s >= 1.0  # those steps hold q_to with no velocity
        held = w.joint_ctrl(arms, q_to, np.zeros_like(q_to)) if ended.any() else None
        if held is not None and ended.all():
            return np.broadcast_to(held.reshape(-1), (n, held.size)).copy()
        span = q_to - q_from
        ctrl = w.joint_ctrl(arms, q_from + s[:, :, None] * span, span / duration[:, None])
        if held is not None:
            ctrl = np.where(ended[:, :, None], held, ctrl)
        return ctrl.reshape(n, -1)
