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


@dataclass(frozen=True)
class GazeViews:
    """What the gaze MDN's training views go through: rectangles of random colour painted over the view
    (`rects` tries per eye, each kept with probability 1/2, sides a random fraction in `side` of the view's),
    after a shift of the whole view by up to `shift` of its side with the gaze target shifted alike, and a
    per-channel gain within 1 ± `gain` and offset within ± `bias`; on `fraction` of the steps; for the
    gaze MDNs of `subtasks` only.

    Why (cpu profile, GraspCap, 120 demonstrations): on the master's validation views the MDN's gaze
    was within 5-8 px (median, at 256²) of the recorded one, but in the twin it sat 17-37 px beside the
    cap from the subtask's first step, and the local net, which takes the fovea's centre for its target,
    closed the fingers there. Painting the robot's left arm out of a twin view moved the prediction 22 px
    toward the cap: the MDN had learnt where the hands are, not where the cap is, and robot arms are not
    human hands. Shifting alone (which fixes a regression toward the mean position) did not move the twin
    error; the painted rectangles make the hands an unreliable cue. GraspBottle's MDN, whose target (the
    bottle's grasp point) no robot arm comes near before the grasp, was within 1-10 px in the twin without
    them and 15-32 px with them (the rectangles hide much of its target): it trains on plain views.
    Rotate's MDN looks at the same cap with the same robot hand on it and gets them too (chosen before
    any Rotate trial succeeded, and not measured on its own since)."""

    fraction: float = 1.0
    rects: int = 6
    side: tuple[float, float] = (0.15, 0.45)
    shift: float = 0.0
    gain: float = 0.3
    bias: float = 0.1
    subtasks: tuple[str, ...] = ("GraspCap", "Rotate")

    def __post_init__(self) -> None:
        lo, hi = self.side
        if not (0.0 <= self.fraction <= 1.0 and 0.0 < lo <= hi <= 1.0 and self.rects >= 0):
            raise ValueError(f"bad gaze-view augmentation {self}")
        if not (0.0 <= self.shift < 0.5 and 0.0 <= self.gain < 1.0 and 0.0 <= self.bias < 1.0):
            raise ValueError(f"bad gaze-view augmentation {self}")

    @property
    def enabled(self) -> bool:
        return self.fraction > 0.0 and (self.rects > 0 or self.shift > 0.0 or self.gain + self.bias > 0.0)

    def applies_to(self, subtask: str) -> bool:
        return self.enabled and subtask in self.subtasks

    def apply(self, views, gaze, generator):
        """(B, E, C, H, W) float views in [0, 1] and (B, E, 2) normalised gaze → both, augmented (new
        tensors). The same shift for both eyes (the stereo disparity is kept), rectangles per eye."""
        import torch
        import torch.nn.functional as F

        from trainer.networks.foveation import foveate

        def uniform(*shape):
            return torch.rand(*shape, generator=generator)

        b, e, c, h, w = views.shape
        on = uniform(b) < self.fraction  # (B,)
        out, gaze = views, gaze.clone()
        m = round(self.shift * h)  # views are square
        if m:
            d = torch.randint(-m, m + 1, (b, 2), generator=generator) * on[:, None]
            padded = F.pad(views.reshape(b * e, c, h, w), (m, m, m, m), mode="replicate")
            padded = padded.reshape(b, e, c, h + 2 * m, w + 2 * m)
            # crop the view's size around the shifted centre (pixel centres: + 0.5)
            cx = 2 * (w / 2 + m + d[:, 0] + 0.5) / (w + 2 * m) - 1
            cy = 2 * (h / 2 + m + d[:, 1] + 0.5) / (h + 2 * m) - 1
            centre = torch.stack([cx, cy], -1)[:, None, :].expand(b, e, 2).contiguous()
            out = foveate(padded, centre, h)
            gaze[..., 0] -= 2 * d[:, None, 0] / w  # the scene moved by -d px
            gaze[..., 1] -= 2 * d[:, None, 1] / h
        if self.gain or self.bias:
            g = 1 + (uniform(b, e, c, 1, 1) * 2 - 1) * self.gain
            o = (uniform(b, e, c, 1, 1) * 2 - 1) * self.bias
            sel = on[:, None, None, None, None]
            out = out * torch.where(sel, g, torch.ones_like(g)) + torch.where(sel, o, torch.zeros_like(o))
        ys = torch.arange(h).view(1, 1, h, 1)
        xs = torch.arange(w).view(1, 1, 1, w)
        lo, hi = self.side
        for _ in range(self.rects):
            keep = (uniform(b, e, 1, 1) < 0.5) & on[:, None, None, None]
            sh = (lo + uniform(b, e, 1, 1) * (hi - lo)) * h
            sw = (lo + uniform(b, e, 1, 1) * (hi - lo)) * w
            y0, x0 = uniform(b, e, 1, 1) * (h - sh), uniform(b, e, 1, 1) * (w - sw)
            inside = keep & (ys >= y0) & (ys < y0 + sh) & (xs >= x0) & (xs < x0 + sw)  # (B, E, H, W)
            out = torch.where(inside[:, :, None], uniform(b, e, c, 1, 1), out)
        return out.clamp(0.0, 1.0), gaze
