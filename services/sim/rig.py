"""SimRig: the simulated master rig, a sample stream of typed, sim-time-stamped readings per episode.

A master-variant world with the scripted demonstrator at the handles. Each episode is drawn from its seed
(bottle pose, cap torque, the demonstrator's variation, sensor noise) and yields, in time order, what a
real rig would produce — encoders (with the master's deflection), grippers, both F/T sensors, gaze, stereo
frames, foot-pedal events — plus simulation-only ground truth (mocap tip poses, the global/local label)
and, last, the success detectors' verdicts. No transport here: the master agent publishes the samples.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from services.kinematics.ik import ik_tip_nearest
from services.sim.camera import EYES, StereoCamera
from services.sim.deflection import DeflectionModel
from services.sim.demonstrator import HOME_SEEDS_RAD, DemoConfig, Demonstrator, home_tip_poses
from services.sim.detectors import TaskMonitor
from services.sim.gaze import GazeModel, in_fovea
from services.sim.layout import ARMS
from services.sim.render import StereoRenderer
from services.sim.samples import (
    EpisodeEnd,
    GazeSample,
    JointSample,
    PedalEvent,
    Sample,
    StereoSample,
    TruthSample,
    WrenchSample,
)
from services.sim.scene import SceneConfig
from services.sim.servo import CartesianServo, ServoError
from services.sim.world import EpisodeSetup, SimWorld

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RigConfig:
    bottle: str = "A"
    robot: str = "ur5"
    encoder_hz: float = 100.0
    ft_hz: float = 500.0
    gaze_hz: float = 120.0
    stereo_hz: float = 10.0
    control_hz: float = 100.0
    render: bool = True
    full_frame: bool = False
    max_episode_s: float = 40.0
    ft_force_noise_n: float = 0.03  # per-sample Gaussian noise std of the F/T sensor
    ft_torque_noise_nm: float = 0.0015
    deflection: DeflectionModel = field(default_factory=DeflectionModel)
    demo: DemoConfig = field(default_factory=DemoConfig)


def episode_setup(seed: int, world: SimWorld) -> EpisodeSetup:
    """The episode's bottle pose and cap torque: a function of the seed alone, so a replay finds them."""
    return EpisodeSetup.draw(np.random.default_rng([seed, 0]), world.spec, world.config.layout.bottle_region)


def home_joint_angles(world: SimWorld, home: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Joint angles that put each tip at its home pose, on the elbow-up branch the demonstrator uses."""
    return {
        arm: ik_tip_nearest(
            np.linalg.inv(world.world_from_base(arm)) @ home[arm], HOME_SEEDS_RAD[arm], world.config.robot
        )
        for arm in ARMS
    }


class _Schedule:
    """Next due time (ns) per stream; a stream fires at the first step at or after its due time."""

    def __init__(self, rates_hz: dict[str, float]) -> None:
        self.period_ns = {name: round(1e9 / hz) for name, hz in rates_hz.items()}
        self.count = dict.fromkeys(rates_hz, 0)

    def due(self, name: str, now_ns: int) -> bool:
        if now_ns + 1 >= self.count[name] * self.period_ns[name]:  # +1 ns absorbs float rounding
            self.count[name] += 1
            return True
        return False


class SimRig:
    def __init__(self, config: RigConfig | None = None) -> None:
        self.config = config or RigConfig()
        self.world = SimWorld(
            SceneConfig(variant="master", bottle=self.config.bottle, robot=self.config.robot)
        )
        self.stereo = StereoCamera.from_layout(self.world.config.layout)
        self._renderer: StereoRenderer | None = None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> SimRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def encoders(self, arm: str) -> np.ndarray:
        """What the master's encoders read now: true angles plus the gravity deflection (rad)."""
        w = self.world
        return self.config.deflection.encoder_angles(w.joint_angles_rad(arm), w.gravity_torque_nm(arm))

    def episode(self, seed: int) -> Iterator[Sample]:
        """Run one demonstration and yield its samples in time order; the last is an EpisodeEnd."""
        cfg, w = self.config, self.world
        setup = episode_setup(seed, w)
        demo_rng, noise_rng = np.random.default_rng([seed, 1]), np.random.default_rng([seed, 2])
        home = home_tip_poses(demo_rng)
        w.reset(setup, home_joint_angles(w, home), gripper_open_m=0.085)
        period_s = 1.0 / cfg.control_hz
        servos = {arm: CartesianServo(w, arm, period_s) for arm in ARMS}
        demo = Demonstrator(w, demo_rng, home, cfg.demo, period_s)
        monitor = TaskMonitor(w)
        gaze = GazeModel(self.stereo, np.random.default_rng([seed, 3]))
        if cfg.render and self._renderer is None:
            self._renderer = StereoRenderer(w.model, full=cfg.full_frame)
        steps_per_tick = max(1, round(period_s / w.model.opt.timestep))
        schedule = _Schedule(
            {"encoders": cfg.encoder_hz, "ft": cfg.ft_hz, "gaze": cfg.gaze_hz, "stereo": cfg.stereo_hz}
        )
        active_arm, last_gaze = "right", None
        step = 0
        while w.time_s < cfg.max_episode_s:
            if step % steps_per_tick == 0:
                cmd = demo.tick()
                if cmd.done:
                    break
                try:
                    for arm in ARMS:
                        servos[arm].command(cmd.world_from_tip[arm])
                        w.set_gripper(arm, cmd.gripper_m[arm])
                except ServoError as err:
                    log.warning("episode %d stopped: %s", seed, err)
                    break
                active_arm = cmd.active_arm
                gaze.look_at(cmd.gaze_target_m, w.time_s)
                for subtask, kind in cmd.events:
                    yield PedalEvent(w.time_ns, subtask, kind)
                    if kind == "end":
                        monitor.end(subtask)
                monitor.update()
            for servo in servos.values():
                servo.apply()
            w.step()
            step += 1
            now = w.time_ns
            if schedule.due("ft", now):
                for arm in ARMS:
                    force, torque = w.wrench_ft(arm)
                    yield WrenchSample(
                        now,
                        arm,
                        force + noise_rng.normal(0, cfg.ft_force_noise_n, 3),
                        torque + noise_rng.normal(0, cfg.ft_torque_noise_nm, 3),
                    )
            if schedule.due("gaze", now):
                last_gaze = gaze.sample(w.time_s)
                yield GazeSample(now, last_gaze["left"].copy(), last_gaze["right"].copy())
            if schedule.due("encoders", now):
                for arm in ARMS:
                    yield JointSample(
                        now, arm, self.encoders(arm), w.gripper_command_m(arm), w.gripper_gap_m(arm)
                    )
                yield self._truth(now, active_arm, last_gaze)
            if schedule.due("stereo", now) and self._renderer is not None:
                left, right = self._renderer.render(w.data)
                yield StereoSample(now, left, right)
        yield EpisodeEnd(w.time_ns, monitor.outcome)

    def _truth(self, now_ns: int, active_arm: str, gaze_px: dict[str, np.ndarray] | None) -> TruthSample:
        w = self.world
        tips = {arm: w.world_from_tip(arm) for arm in ARMS}
        local = gaze_px is not None and all(
            in_fovea(self.stereo.project(eye, tips[active_arm][:3, 3]), gaze_px[eye]) for eye in EYES
        )
        return TruthSample(
            now_ns,
            tips,
            {arm: w.base_from_tip(arm) for arm in ARMS},
            active_arm,
            local,
            w.cap_angle_rad(),
            w.bottle_tilt_rad(),
        )
