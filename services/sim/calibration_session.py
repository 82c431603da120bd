"""The calibration session of the paper, simulated: the operator sweeps each master handle through random
poses while the encoders and the motion capture are recorded, then A_p and A_o are fitted per arm.

The sweep covers the task workspace (tip positions around the bottle, orientations within ±20° of each
arm's task orientation), with the bottle moved out of the way. Pairs are (FK of the master's encoders, the
mocap tip pose), both in the arm's base frame: the twin shares those base frames and has exact kinematics,
so the mocap pose is the pose the robot must take to reproduce the demonstration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.calibration.artifact import ArmCalibration
from services.calibration.fit import fit
from services.kinematics.fk import fk_tip
from services.kinematics.rotations import matrix_from_rotvec
from services.sim.demonstrator import home_tip_poses
from services.sim.layout import ARMS
from services.sim.motion import interpolate, min_jerk
from services.sim.rig import SimRig, home_joint_angles
from services.sim.servo import CartesianServo
from services.sim.world import EpisodeSetup

# Tip positions swept (world, m): the region where the task happens, for both hands.
WORKSPACE_M = {
    "left": ((0.40, 0.55), (-0.08, 0.10), (0.92, 1.04)),
    "right": ((0.38, 0.50), (-0.12, 0.02), (0.80, 0.90)),
}
OUT_OF_THE_WAY = EpisodeSetup(bottle_xy_m=(0.95, 0.45), bottle_yaw_rad=0.0, cap_torque_nm=0.1)


@dataclass(frozen=True)
class CalibrationReport:
    calibration: dict[str, ArmCalibration]
    pairs: int
    error_before_m: dict[str, float]  # mean ‖FK(encoders) − mocap‖ over the pairs
    error_after_m: dict[str, float]  # mean ‖calibrated − mocap‖
    error_before_z_m: dict[str, float]  # mean (FK(encoders) − mocap) along world z


def _random_pose(rng: np.random.Generator, arm: str, nominal: np.ndarray) -> np.ndarray:
    pose = nominal.copy()
    pose[:3, 3] = [rng.uniform(*r) for r in WORKSPACE_M[arm]]
    tilt = rng.normal(0.0, 1.0, 3)
    tilt *= math.radians(rng.uniform(0.0, 20.0)) / np.linalg.norm(tilt)
    pose[:3, :3] = matrix_from_rotvec(tilt) @ pose[:3, :3]
    return pose


def collect_pairs(
    rig: SimRig, waypoints: int, seed: int, move_s: float = 0.8
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Sweep both master arms through `waypoints` random poses; (FK(encoders), mocap) per 100 Hz sample."""
    w, rng = rig.world, np.random.default_rng([seed, 7])
    home = home_tip_poses()
    w.reset(OUT_OF_THE_WAY, home_joint_angles(w, home), gripper_open_m=0.085)
    period_s = 0.01
    servos = {arm: CartesianServo(w, arm, period_s) for arm in ARMS}
    steps = round(period_s / w.model.opt.timestep)
    src: dict[str, list] = {arm: [] for arm in ARMS}
    dst: dict[str, list] = {arm: [] for arm in ARMS}
    poses = dict(home)
    robot = w.config.robot
    for _ in range(waypoints):
        targets = {arm: _random_pose(rng, arm, home[arm]) for arm in ARMS}
        n = round(move_s / period_s)
        for k in range(1, n + 1):
            for arm in ARMS:
                servos[arm].command(interpolate(poses[arm], targets[arm], min_jerk(k / n)))
            for _ in range(steps):
                for servo in servos.values():
                    servo.apply()
                w.step()
            for arm in ARMS:
                src[arm].append(fk_tip(rig.encoders(arm), robot))
                dst[arm].append(w.base_from_tip(arm))
        poses = targets
    return {arm: (np.array(src[arm]), np.array(dst[arm])) for arm in ARMS}


def calibrate(rig: SimRig, waypoints: int = 40, seed: int = 0) -> CalibrationReport:
    """Run the session on a master rig and fit each arm's calibration."""
    pairs = collect_pairs(rig, waypoints, seed)
    cal, before, after, before_z = {}, {}, {}, {}
    for arm, (src, dst) in pairs.items():
        cal[arm] = fit(src, dst)
        calibrated = np.array([cal[arm].apply(p) for p in src])
        world_z = rig.world.world_from_base(arm)[:3, :3]
        before[arm] = float(np.mean(np.linalg.norm(src[:, :3, 3] - dst[:, :3, 3], axis=1)))
        after[arm] = float(np.mean(np.linalg.norm(calibrated[:, :3, 3] - dst[:, :3, 3], axis=1)))
        before_z[arm] = float(np.mean((src[:, :3, 3] - dst[:, :3, 3]) @ world_z[2]))
    return CalibrationReport(cal, len(pairs["left"][0]), before, after, before_z)
