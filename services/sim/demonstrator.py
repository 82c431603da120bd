"""The scripted demonstrator: "the human" performing the bottle-cap task on the master rig.

It sees the true scene (with perception noise), moves each master handle along human-like paths and feels
the cap through the left F/T sensor:

- GraspBottle (right hand): a curved approach towards the bottle's side, a stop short of it with a small
  aiming error, a correction, the push in, a firm squeeze.
- GraspCap (left hand): the fingers opened fully (`cap_open_wide`; off: the cap's width plus 1 cm), over
  the cap from above, a stop 3 cm above it with a small error, a correction, the descent with the fingers
  still open (`cap_open_until_grasp`; off: pre-closed to a few millimetres of clearance per finger), which
  drifts sideways (`cap_drift_m`) until a stop just above the cap (`cap_check_height_m`), a last look and
  line-up, the rest of the descent, the closing at the grasp, a light squeeze. The drift gives the
  recordings states beside the cap at its height with the movement that corrects them, the states a
  learned policy that misses by a few millimetres finds itself in.
- Rotate: wrist strokes about the bottle axis with regrasps until the cap is open. With F/T adaptation on,
  the squeeze grows with the torque felt about the tool axis, the stroke slows under high torque, and the
  next stroke starts with the squeeze that worked; off, the squeeze stays at its light start value.

Every episode draws its own speed, paths, errors and stroke sizes from the seeded generator. The script is a
generator advanced once per control tick; it sets tip-pose and gripper commands, the gaze target and
foot-pedal events, which the rig turns into servo commands and samples.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from services.kinematics.tool import GRIPPER_OPEN_MAX_M
from services.sim.bottles import grasp_short_problem
from services.sim.motion import frame, interpolate, min_jerk, rotate_about_axis
from services.sim.world import SimWorld


@dataclass(frozen=True)
class DemoConfig:
    adapt_to_ft: bool = True
    speed: tuple[float, float] = (0.8, 1.25)  # per-episode speed factor (durations divide by it)
    perception_noise_m: float = 0.0007  # std of the demonstrator's estimate of a position
    aim_error_m: float = 0.004  # std of the error made before the corrective movement
    path_bulge_m: float = 0.03  # std of an approach path's sideways curvature
    cap_clearance_m: tuple[float, float] = (0.003, 0.005)  # per finger, when descending on the cap
    cap_check_height_m: float = 0.022  # GraspCap: the descent stops this far above the grasp to look again
    cap_drift_m: float = 0.005  # std of the sideways drift of the descent before that look (0: none)
    # GraspCap: the fingers stay as open as for the approach down to the grasp, so they close only there
    # (False: they pre-close to the descent's width 3 cm above the cap, a closing a policy learns to copy)
    cap_open_until_grasp: bool = True
    # GraspCap: the fingers open fully for the approach (with cap_open_until_grasp, down to the grasp), as
    # a person reaching for something small opens the hand wide; False: the cap's width plus 1 cm
    cap_open_wide: bool = True
    bottle_approach_deg: float = 35.0  # right hand's approach azimuth (world), ± jitter below
    bottle_approach_jitter_deg: float = 8.0
    # GraspBottle: the right tip stops this far short of the bottle's axis, along the approach, drawn
    # uniformly per episode (m; (0, 0): on the axis every time, the default). A robot that grasps short
    # meets GraspCap with its right hand off the axis, where demonstrations that always reach it have
    # taught the gaze MDN to look above the hand (docs/evaluation.md, "Where GraspCap's gaze looks").
    bottle_grasp_short_m: tuple[float, float] = (0.0, 0.0)
    bottle_squeeze_n: float = 20.0
    cap_squeeze_n: float = 8.0  # light starting squeeze on the cap
    adapt_gain_n_per_nm: float = 45.0  # extra squeeze per N·m felt about the tool axis
    adapt_slowdown_per_nm: float = 2.0  # stroke slows by 1 + this × torque
    ft_filter_s: float = 0.03  # the hand's reaction: first-order filter of the felt torque
    stroke_deg: tuple[float, float] = (42.0, 58.0)
    stroke_s: float = 0.9
    max_strokes: int = 6
    open_margin_deg: float = 10.0  # keeps turning until it sees the cap this far past 90°
    cap_angle_noise_deg: float = 2.0

    def __post_init__(self) -> None:
        problem = grasp_short_problem(self.bottle_grasp_short_m)
        if problem:
            raise ValueError(problem)


# Home tip poses (world): the left hand above the table pointing down, the right hand at its side.
LEFT_HOME_M = (0.40, 0.12, 1.02)
RIGHT_HOME_M = (0.42, -0.20, 0.88)
HOME_SEEDS_RAD = {
    "left": np.array([-0.75, -1.6, 1.69, -1.65, -1.57, -2.32]),
    "right": np.array([-0.51, -1.73, 2.58, -0.85, 0.45, -1.57]),
}


def home_tip_poses(rng: np.random.Generator | None = None, jitter_m: float = 0.01) -> dict[str, np.ndarray]:
    j = (lambda: rng.uniform(-jitter_m, jitter_m, 3)) if rng is not None else (lambda: np.zeros(3))
    right_dir = (math.cos(math.radians(35)), math.sin(math.radians(35)), 0.0)
    return {
        "left": frame(np.add(LEFT_HOME_M, j()), (1, 0, 0), (0, 0, -1)),
        "right": frame(np.add(RIGHT_HOME_M, j()), (0, 0, -1), right_dir),
    }


@dataclass
class Commands:
    """What the demonstrator wants this tick."""

    world_from_tip: dict[str, np.ndarray]
    gripper_m: dict[str, float]
    subtask: str
    active_arm: str
    gaze_target_m: np.ndarray
    events: list[tuple[str, str]] = field(default_factory=list)  # (subtask, "start" | "end")
    done: bool = False


class Demonstrator:
    def __init__(
        self,
        world: SimWorld,
        rng: np.random.Generator,
        home: dict[str, np.ndarray],
        config: DemoConfig | None = None,
        period_s: float = 0.01,
    ) -> None:
        self.world, self.rng, self.config, self.dt = world, rng, config or DemoConfig(), period_s
        self.speed = float(rng.uniform(*self.config.speed))
        self.grip_kp = world.config.gains.grip_kp_n_per_m
        self.cmd = Commands(
            world_from_tip={arm: pose.copy() for arm, pose in home.items()},
            gripper_m={"left": GRIPPER_OPEN_MAX_M, "right": GRIPPER_OPEN_MAX_M},
            subtask="GraspBottle",
            active_arm="right",
            gaze_target_m=self.world.bottle_grasp_point_m(),
        )
        self._felt_torque_nm = 0.0
        self._cap_grasp = np.eye(4)  # set by GraspCap, used by Rotate's regrasps
        self._cap_clearance = 0.0
        self._script = self._run()

    # --- the tick ------------------------------------------------------------------------------------

    def tick(self) -> Commands:
        """Advance one control tick; the returned commands own their arrays."""
        self.cmd.events = []
        self._feel()
        try:
            next(self._script)
        except StopIteration:
            self.cmd.done = True
        c = self.cmd
        return Commands(
            {a: p.copy() for a, p in c.world_from_tip.items()},
            dict(c.gripper_m),
            c.subtask,
            c.active_arm,
            c.gaze_target_m.copy(),
            list(c.events),
            c.done,
        )

    def _feel(self) -> None:
        torque_z = abs(float(self.world.wrench_ft("left")[1][2]))
        a = self.dt / (self.config.ft_filter_s + self.dt)
        self._felt_torque_nm += a * (torque_z - self._felt_torque_nm)

    # --- perception ----------------------------------------------------------------------------------

    def _noisy(self, point_m: np.ndarray, std_m: float) -> np.ndarray:
        return point_m + self.rng.normal(0.0, std_m, 3)

    def _seconds(self, base_s: float) -> float:
        return base_s / self.speed * float(self.rng.uniform(0.9, 1.1))

    # --- primitives (each yields once per tick) ------------------------------------------------------

    def _move(
        self, arm: str, target: np.ndarray, duration_s: float, bulge_m: np.ndarray | None = None
    ) -> Iterator[None]:
        start = self.cmd.world_from_tip[arm].copy()
        n = max(1, round(duration_s / self.dt))
        for k in range(1, n + 1):
            pose = interpolate(start, target, min_jerk(k / n))
            if bulge_m is not None:
                pose[:3, 3] += bulge_m * math.sin(math.pi * k / n)
            self.cmd.world_from_tip[arm] = pose
            yield

    def _grip(self, arm: str, opening_m: float, duration_s: float) -> Iterator[None]:
        start = self.cmd.gripper_m[arm]
        n = max(1, round(duration_s / self.dt))
        for k in range(1, n + 1):
            self.cmd.gripper_m[arm] = start + (opening_m - start) * min_jerk(k / n)
            yield

    def _wait(self, duration_s: float) -> Iterator[None]:
        for _ in range(max(1, round(duration_s / self.dt))):
            yield

    def _pedal(self, subtask: str, kind: str) -> None:
        self.cmd.events.append((subtask, kind))
        if kind == "start":
            self.cmd.subtask = subtask

    def _bulge(self, along: np.ndarray, toward: np.ndarray) -> np.ndarray:
        """A random sideways offset of a path, perpendicular to it and never towards the object ahead."""
        side = self.rng.normal(0.0, self.config.path_bulge_m, 3)
        side[2] = abs(side[2])  # hands arc over things, not under
        along = along / np.linalg.norm(along)
        side -= np.dot(side, along) * along
        toward = toward / np.linalg.norm(toward)
        return side - max(0.0, float(np.dot(side, toward))) * toward

    # --- the task ------------------------------------------------------------------------------------

    def _run(self) -> Iterator[None]:
        yield from self._wait(self._seconds(0.3))
        yield from self._grasp_bottle()
        if self.world.bottle_tilt_rad() > math.radians(25.0):
            return  # knocked the bottle over: a person would stop and reset the scene
        yield from self._grasp_cap()
        yield from self._rotate()
        yield from self._wait(0.3)

    def _bottle_approach_dir(self) -> np.ndarray:
        cfg, w = self.config, self.world
        az = math.radians(cfg.bottle_approach_deg + self.rng.uniform(-1, 1) * cfg.bottle_approach_jitter_deg)
        if w.spec.body_shape == "box":  # square bottle: face a side, not an edge
            yaw = math.atan2(w.world_from_bottle()[1, 0], w.world_from_bottle()[0, 0])
            az = yaw + round((az - yaw) / (math.pi / 2)) * (math.pi / 2)
        return np.array([math.cos(az), math.sin(az), 0.0])

    def _grasp_bottle(self) -> Iterator[None]:
        cfg, arm = self.config, "right"
        self._pedal("GraspBottle", "start")
        self.cmd.active_arm = arm
        point = self._noisy(self.world.bottle_grasp_point_m(), cfg.perception_noise_m)
        point[2] += self.rng.uniform(-0.01, 0.01)
        self.cmd.gaze_target_m = point.copy()
        a = self._bottle_approach_dir()
        short_lo, short_hi = cfg.bottle_grasp_short_m
        if short_hi > 0.0:  # drawn only when asked, so the default's episodes stay as they were
            point -= a * self.rng.uniform(short_lo, short_hi)
        grasp = frame(point, (0, 0, -1), a)
        pre = grasp.copy()
        pre[:3, 3] -= 0.07 * a  # far enough back that the open fingers clear the bottle sideways
        aimed = pre.copy()
        aimed[:3, 3] += self.rng.normal(0.0, cfg.aim_error_m, 3) * (1, 1, 0.5)
        far = self.cmd.world_from_tip[arm][:3, 3]
        yield from self._move(arm, aimed, self._seconds(1.4), self._bulge(aimed[:3, 3] - far, a))
        yield from self._wait(self._seconds(0.25))
        yield from self._move(arm, pre, self._seconds(0.35))
        yield from self._move(arm, grasp, self._seconds(0.7))
        width = 2 * self.world.spec.body_half_width_m
        yield from self._grip(arm, width - cfg.bottle_squeeze_n / self.grip_kp, self._seconds(0.45))
        yield from self._wait(self._seconds(0.3))
        self._pedal("GraspBottle", "end")

    def _cap_target(self) -> np.ndarray:
        return self._noisy(self.world.world_cap_centre_m(), self.config.perception_noise_m)

    def _grasp_cap(self) -> Iterator[None]:
        cfg, arm, spec = self.config, "left", self.world.spec
        self._pedal("GraspCap", "start")
        self.cmd.active_arm = arm
        cap = self._cap_target()
        self.cmd.gaze_target_m = cap.copy()
        axis = self.world.world_from_bottle()[:3, 2]
        yaw = math.radians(self.rng.uniform(-15.0, 15.0))
        along = self.rng.uniform(-0.001, 0.002)  # the grasp's height on the cap
        grasp = frame(cap + axis * along, (math.cos(yaw), math.sin(yaw), 0), -axis)
        near = grasp.copy()
        near[:3, 3] += 0.03 * axis
        aimed = near.copy()
        aimed[:3, 3] += self.rng.normal(0.0, cfg.aim_error_m, 3) * (1, 1, 0.3)
        clearance = self.rng.uniform(*cfg.cap_clearance_m)
        start = self.cmd.world_from_tip[arm][:3, 3]
        approach = GRIPPER_OPEN_MAX_M if cfg.cap_open_wide else 2 * (spec.cap_radius_m + clearance) + 0.01
        yield from self._grip(arm, approach, self._seconds(0.2))
        yield from self._move(arm, aimed, self._seconds(1.4), self._bulge(aimed[:3, 3] - start, -axis))
        if not cfg.cap_open_until_grasp:  # pre-close to the descent's width, 3 cm above the cap
            yield from self._grip(arm, 2 * (spec.cap_radius_m + clearance), self._seconds(0.2))
        yield from self._wait(self._seconds(0.2))
        near[:3, 3] = self._cap_target() + 0.03 * axis  # look again, then correct
        grasp[:3, 3] = near[:3, 3] - 0.03 * axis + axis * along
        yield from self._move(arm, near, self._seconds(0.35))
        if cfg.cap_drift_m > 0:  # the hand drifts sideways on the way down; just above the cap it lines up
            drift = self.rng.normal(0.0, cfg.cap_drift_m, 3)
            drift -= (drift @ axis) * axis
            low = grasp.copy()
            low[:3, 3] += cfg.cap_check_height_m * axis + drift
            yield from self._move(arm, low, self._seconds(0.35))
            yield from self._wait(self._seconds(0.1))
            grasp[:3, 3] = self._cap_target() + axis * along
            low = grasp.copy()
            low[:3, 3] += cfg.cap_check_height_m * axis
            yield from self._move(arm, low, self._seconds(0.25))
            yield from self._move(arm, grasp, self._seconds(0.3))
        else:
            yield from self._move(arm, grasp, self._seconds(0.55))
        yield from self._grip(arm, self._cap_squeeze_command(cfg.cap_squeeze_n), self._seconds(0.35))
        yield from self._wait(self._seconds(0.3))
        self._pedal("GraspCap", "end")
        self._cap_grasp = grasp
        self._cap_clearance = clearance

    def _cap_squeeze_command(self, force_n: float) -> float:
        return 2 * self.world.spec.cap_radius_m - force_n / self.grip_kp

    def _rotate(self) -> Iterator[None]:
        cfg, arm, spec = self.config, "left", self.world.spec
        self._pedal("Rotate", "start")
        grasp = self._cap_grasp
        squeeze = cfg.cap_squeeze_n
        for _ in range(cfg.max_strokes):
            centre = self.world.world_cap_centre_m()
            axis = self.world.world_from_bottle()[:3, 2]
            stroke = math.radians(self.rng.uniform(*cfg.stroke_deg))
            squeeze = yield from self._stroke(grasp, centre, axis, stroke, squeeze)
            seen = self.world.cap_angle_rad() + math.radians(self.rng.normal(0.0, cfg.cap_angle_noise_deg))
            if seen >= math.radians(90.0 + cfg.open_margin_deg):
                break
            # Regrasp: open a little, turn the wrist back, close again.
            yield from self._grip(arm, 2 * (spec.cap_radius_m + self._cap_clearance), self._seconds(0.2))
            yield from self._move(arm, grasp, self._seconds(0.45))
            squeeze = max(cfg.cap_squeeze_n, 0.85 * squeeze) if cfg.adapt_to_ft else cfg.cap_squeeze_n
            yield from self._grip(arm, self._cap_squeeze_command(squeeze), self._seconds(0.25))
            yield from self._wait(self._seconds(0.1))
        self._pedal("Rotate", "end")

    def _stroke(
        self, grasp: np.ndarray, centre: np.ndarray, axis: np.ndarray, stroke_rad: float, squeeze_n: float
    ) -> Iterator[None]:
        """One wrist stroke opening the cap (counter-clockwise seen from above); returns the final squeeze."""
        cfg = self.config
        duration = self._seconds(cfg.stroke_s)
        s = 0.0
        while s < 1.0:
            slow = 1.0 + (cfg.adapt_slowdown_per_nm * self._felt_torque_nm if cfg.adapt_to_ft else 0.0)
            s = min(1.0, s + self.dt / (duration * slow))
            if cfg.adapt_to_ft:
                squeeze_n = max(squeeze_n, cfg.cap_squeeze_n + cfg.adapt_gain_n_per_nm * self._felt_torque_nm)
                self.cmd.gripper_m["left"] = self._cap_squeeze_command(squeeze_n)
            self.cmd.world_from_tip["left"] = rotate_about_axis(grasp, centre, axis, stroke_rad * min_jerk(s))
            yield
        return squeeze_n
