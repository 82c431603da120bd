"""`m2r eval --gaze oracle`: the foveae cut where the demonstrator would look, to tell the gaze's errors
from the action nets'.

A learned subtask fails either because its gaze MDN picked the wrong fovea or because the nets acting on
the fovea did the wrong thing with it. Here every step's foveae are cut at the point the scripted
demonstrator fixates in that subtask (SimWorld.gaze_target_m: the bottle's grasp point, then the cap;
without the demonstrator's perception and fixational noise), projected into the twin's two views: what a
gaze MDN without error would give. Everything else, the classifier's choice included, is the policy's.
Diagnosis only, in the twin: a real robot has no such oracle.
"""

from __future__ import annotations

import numpy as np

from services.sim.camera import EYES, StereoCamera


class OracleGaze:
    """A policy (trainer.policy.Policy) whose foveae are cut at the subtask's fixation target in the twin."""

    def __init__(self, policy, robot) -> None:
        self.policy, self.robot = policy, robot  # robot: a connected services.robot.twin.TwinRobot
        self._camera: tuple[object, StereoCamera] | None = None  # (the world it was built for, camera)

    def gaze(self, subtask: str) -> np.ndarray:
        """(E, 2) normalised gaze (trainer.batch's convention: −1..1 across each view) for `subtask`."""
        world = self.robot.world
        if self._camera is None or self._camera[0] is not world:
            self._camera = (world, StereoCamera.from_layout(world.config.layout))
        camera = self._camera[1]
        point = world.gaze_target_m(subtask)
        out = np.empty((len(EYES), 2))
        for e, eye in enumerate(EYES):
            k = camera.intrinsics[eye]
            u, v = camera.project(eye, point)
            out[e] = (2.0 * u / k.width_px - 1.0, 2.0 * v / k.height_px - 1.0)
        return out

    def act(self, subtask, view, state7, wrench=None):
        return self.policy.act(subtask, view, state7, wrench, gaze=self.gaze(subtask))
