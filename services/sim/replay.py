"""Replay of recorded demonstrations on the robot twin, as the paper's robot reproduces encoder values.

Each recorded encoder sample becomes a tip pose by FK, is calibrated (A_p, A_o per arm), and is executed
like a UR servoL: IK nearest the previous command, joint servos. The gripper replays the recorded
opening command; the recorded foot-pedal "end" presses mark where each subtask is judged. The episode's
bottle pose and cap torque come from the recording's seed, exactly as the demonstration had them.
"""

from __future__ import annotations

import numpy as np

from services.calibration.artifact import ArmCalibration
from services.kinematics.fk import fk_tip
from services.kinematics.ik import ik_tip_nearest
from services.sim.demonstrator import HOME_SEEDS_RAD
from services.sim.detectors import TaskMonitor, TaskOutcome
from services.sim.layout import ARMS
from services.sim.recording import Recording
from services.sim.rig import episode_setup
from services.sim.scene import SceneConfig
from services.sim.servo import CartesianServo, ServoError
from services.sim.world import SimWorld


class TwinReplayer:
    """A robot-variant world that replays recordings; calibration None replays FK(encoders) as they are."""

    def __init__(
        self, bottle: str = "A", calibration: dict[str, ArmCalibration] | None = None, robot: str = "ur5"
    ) -> None:
        self.world = SimWorld(SceneConfig(variant="robot", bottle=bottle, robot=robot))
        self.calibration = calibration

    def target(self, arm: str, q_encoder_rad: np.ndarray) -> np.ndarray:
        """The world tip pose the twin is commanded to for one encoder reading."""
        base_from_tip = fk_tip(q_encoder_rad, self.world.config.robot)
        if self.calibration is not None:
            base_from_tip = self.calibration[arm].apply(base_from_tip)
        return self.world.world_from_base(arm) @ base_from_tip

    def replay(self, recording: Recording) -> TaskOutcome:
        w = self.world
        samples = recording.joints
        n = min(len(samples[arm]) for arm in ARMS)
        if n == 0:
            return TaskOutcome()
        first = {arm: self.target(arm, samples[arm][0].q_rad) for arm in ARMS}
        q0 = {
            arm: ik_tip_nearest(
                np.linalg.inv(w.world_from_base(arm)) @ first[arm], HOME_SEEDS_RAD[arm], w.config.robot
            )
            for arm in ARMS
        }
        w.reset(episode_setup(recording.seed, w), q0, gripper_open_m=samples["left"][0].gripper_m)
        servos = {arm: CartesianServo(w, arm, period_s=0.01) for arm in ARMS}
        monitor = TaskMonitor(w)
        ends = [e for e in recording.events if e.kind == "end"]
        i = 0
        while i < n:
            now = w.time_ns
            if samples["left"][i].stamp_ns <= now:
                try:
                    for arm in ARMS:
                        servos[arm].command(self.target(arm, samples[arm][i].q_rad))
                        w.set_gripper(arm, samples[arm][i].gripper_m)
                except ServoError:
                    break
                while ends and ends[0].stamp_ns <= now:
                    monitor.end(ends.pop(0).subtask)
                monitor.update()
                i += 1
            for servo in servos.values():
                servo.apply()
            w.step()
        for event in ends:
            monitor.end(event.subtask)
        return monitor.outcome
