"""What makes a cloned policy hold up in closed loop (ours, not the paper's): idle steps left out, and state
noise with corrective targets.

Measured on the cpu profile's GraspBottle (120 sim demonstrations, 105 train / 15 val), before these: on
the demonstrations' own states the global net's actions were as good on the twin's views as on the
master's (normalised MSE 0.383 vs 0.382: no visual gap there), yet every closed-loop trial failed. The
demonstrator waits (before the final approach, after closing), so at many states the recorded Δ is zero
and at the same states elsewhere it is a fast move: the net learnt a slow creep; once that took the arm
off the demonstrated states it closed the gripper early, and a half-closed gripper in the state input is
what the demonstrations show only at the end, with no motion: the arm stopped for good short of the bottle.

    IdleSteps   steps where the acting arm neither moves nor works its gripper (a wait, measured on the
                Δ) are left out of training and validation: a robot never needs to learn to stand still,
                the subtask rule ends a subtask once the gripper holds.
    StateNoise  a fraction of the training steps see their state input perturbed (s' = s + ε) while the
                target becomes the step to the demonstrated next state from there: action7(s', s_next) =
                a - ε, angles wrapped. The net thus learns to steer back onto the demonstrations from
                states near them, the gripper included. Only nets that read the state use it (global
                action, no-gaze); the images are not changed, so ε is a few typical steps: `scale` times
                the actions' own spread per component.

GraspBottle alone in the twin from 15 validation starts, ended by the subtask rule (services.robot.
transitions) and judged by the sim's detector, all with the turned state frame (services.kinematics.state):
plain 0/15; with the normalisation floor (trainer.dataset.torch_data) and the waits left out 4/15; with
state noise too (scale 3 on half the steps, the defaults) 15/15; the same for 40 epochs instead of 20,
6/15 (it overfits: closes a step early and pushes the bottle). Noise of fixed sizes (4 mm, 0.02 rad, 1 cm:
30× the spread of the orientation steps) learnt only the mean action.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.kinematics.rotations import wrap_angle
from services.kinematics.state import ANGLES


@dataclass(frozen=True)
class IdleSteps:
    """A step is idle when |Δ position| < position_m, every |Δ angle| < angle_rad and |Δ gripper| <
    gripper_m. enabled=False keeps every step."""

    enabled: bool = True
    position_m: float = 0.0005
    angle_rad: float = 0.005
    gripper_m: float = 0.0003

    def moving(self, action7: np.ndarray) -> np.ndarray:
        """(N, 7) raw actions → (N,) bool: the steps to keep."""
        a = np.asarray(action7, dtype=np.float64).reshape(-1, 7)
        if not self.enabled:
            return np.ones(len(a), dtype=bool)
        still = (
            (np.linalg.norm(a[:, :3], axis=1) < self.position_m)
            & (np.abs(a[:, ANGLES]).max(axis=1) < self.angle_rad)
            & (np.abs(a[:, 6]) < self.gripper_m)
        )
        return ~still


@dataclass(frozen=True)
class StateNoise:
    """Gaussian state noise on `fraction` of the training steps, per state7 component `scale` times the
    standard deviation of that component of the subtask's training actions (one typical step, so the
    corrective targets keep the actions' scale); fraction=0 turns it off."""

    fraction: float = 0.5
    scale: float = 3.0  # position and angles
    gripper_scale: float = 3.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"state noise fraction must be in [0, 1], got {self.fraction}")
        if self.scale < 0 or self.gripper_scale < 0:
            raise ValueError(
                f"state noise scales must not be negative, got {self.scale}, {self.gripper_scale}"
            )

    @property
    def enabled(self) -> bool:
        return self.fraction > 0.0 and (self.scale > 0.0 or self.gripper_scale > 0.0)

    def sigma7(self, actions7: np.ndarray) -> np.ndarray:
        """(7,) standard deviations of the noise for a subtask with these (N, 7) raw actions."""
        scale = np.array([self.scale] * 6 + [self.gripper_scale])
        return scale * np.asarray(actions7, dtype=np.float64).reshape(-1, 7).std(axis=0)

    def perturb(
        self, state7: np.ndarray, action7: np.ndarray, sigma7: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """(..., 7) raw state and action → the perturbed state and the corrective action to the same
        next state; each row is perturbed with probability `fraction`."""
        s = np.asarray(state7, dtype=np.float64)
        a = np.asarray(action7, dtype=np.float64)
        eps = rng.normal(0.0, 1.0, s.shape) * sigma7
        eps *= (rng.random(s.shape[:-1]) < self.fraction)[..., None]
        noisy, target = s + eps, a - eps
        noisy[..., ANGLES] = wrap_angle(noisy[..., ANGLES])
        target[..., ANGLES] = wrap_angle(target[..., ANGLES])
        return noisy, target
