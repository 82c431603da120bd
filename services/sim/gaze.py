"""The demonstrator's gaze: fixations on the current target with fixational noise, saccades between them.

A fixation holds the target with a slowly wandering error (an AR(1) process, the drift of fixational eye
movements) of fixation_noise_deg standard deviation; a change of target (a subtask boundary) starts a
saccade that reaches the new target in saccade_s along a minimum-jerk profile. Both eyes look at the same
3-D point (conjugate gaze) plus a small independent vergence error, and the result is reported in each
eye's global-view pixels, as an HMD eye tracker would after calibration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.sim.camera import EYES, FOVEA_PX, StereoCamera


@dataclass(frozen=True)
class GazeConfig:
    fixation_noise_deg: float = 0.35
    drift_time_constant_s: float = 0.15
    vergence_noise_px: float = 1.0
    saccade_s: float = 0.045


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class GazeModel:
    def __init__(
        self, stereo: StereoCamera, rng: np.random.Generator, config: GazeConfig | None = None
    ) -> None:
        self.stereo, self.rng, self.config = stereo, rng, config or GazeConfig()
        self._target = np.zeros(3)
        self._from = np.zeros(3)
        self._saccade_t0 = -math.inf
        self._drift_px = np.zeros(2)
        self._last_t: float | None = None
        fx = stereo.intrinsics["left"].fx_px
        self._sigma_px = fx * math.tan(math.radians(self.config.fixation_noise_deg))

    def look_at(self, world_point_m: np.ndarray, t_s: float) -> None:
        """Fixate a new target: a saccade if it moved, nothing if it is the same point."""
        point = np.asarray(world_point_m, dtype=float)
        if self._last_t is None:
            self._from = self._target = point.copy()
            return
        if np.allclose(point, self._target, atol=1e-4):
            self._target = point.copy()  # smooth pursuit of a slowly moving target
            return
        self._from = self._point(t_s)
        self._target, self._saccade_t0 = point.copy(), t_s

    def _point(self, t_s: float) -> np.ndarray:
        s = _min_jerk((t_s - self._saccade_t0) / self.config.saccade_s)
        return self._from + s * (self._target - self._from)

    def sample(self, t_s: float) -> dict[str, np.ndarray]:
        """Gaze pixel (u, v) in each eye at time t_s (advances the fixational drift)."""
        dt = 0.0 if self._last_t is None else max(t_s - self._last_t, 0.0)
        self._last_t = t_s
        a = math.exp(-dt / self.config.drift_time_constant_s)
        self._drift_px = a * self._drift_px + math.sqrt(
            1.0 - a * a
        ) * self._sigma_px * self.rng.standard_normal(2)
        point = self._point(t_s)
        return {
            eye: self.stereo.project(eye, point)
            + self._drift_px
            + self.config.vergence_noise_px * self.rng.standard_normal(2)
            for eye in EYES
        }


def in_fovea(point_px: np.ndarray, gaze_px: np.ndarray) -> bool:
    """Whether a pixel lies in the 128×128 fovea crop centred on the gaze."""
    d = np.abs(np.asarray(point_px) - np.asarray(gaze_px))
    return bool(np.all(np.isfinite(d)) and d[0] < FOVEA_PX / 2 and d[1] < FOVEA_PX / 2)
