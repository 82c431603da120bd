"""A side-by-side stereo picture of a demonstration moment, for `m2r sim render` and the README."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from services.sim.rig import RigConfig, SimRig
from services.sim.samples import JointSample, StereoSample


def stereo_at(
    variant: str, bottle: str, seed: int, at_s: float, full: bool = False, mask: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Both eyes' images at time at_s of the demonstration of `seed`.

    The master variant shows the master rig with the demonstrator's hands. The robot variant shows the twin
    in the same configuration (the true joint angles of that moment), without the hands. `mask`: both arms
    painted out as the cpu profile's GraspCap views are (trainer.dataset.arm_mask; the master's from its
    encoders, the tip where a calibration puts it: the true one).
    """
    with SimRig(RigConfig(bottle=bottle, render=variant == "master", full_frame=full, stereo_hz=10.0)) as rig:
        last_stereo, q = None, {}
        for sample in rig.episode(seed):
            if isinstance(sample, StereoSample):
                last_stereo = sample
            if isinstance(sample, JointSample):
                q[sample.arm] = rig.world.joint_angles_rad(sample.arm)
            if rig.world.time_s >= at_s and len(q) == 2 and (variant != "master" or last_stereo is not None):
                break
        if variant == "master":
            views = last_stereo.left_rgb, last_stereo.right_rgb
            seen_q = {arm: rig.encoders(arm) for arm in q}
        else:
            views, seen_q = _robot_view(rig, bottle, q, full), q
        return _masked(views, seen_q, q) if mask else views


def _masked(views, seen_q: dict[str, np.ndarray], true_q: dict[str, np.ndarray]):
    from services.kinematics.fk import fk_tip
    from services.kinematics.state import state7_from_tip
    from services.sim.layout import ARMS
    from trainer.dataset.arm_mask import ArmMask

    if views[0].shape[:2] != (256, 256):
        raise ValueError("the arm mask paints the 256×256 global views, not the full frames")
    q = np.stack([seen_q[arm] for arm in ARMS])[None]
    tip = state7_from_tip(fk_tip(np.stack([true_q[arm] for arm in ARMS])), np.zeros(len(ARMS)))[None]
    frames = np.stack(views).transpose(0, 3, 1, 2)[None]
    out = ArmMask().apply(frames, q, tip)[0].transpose(0, 2, 3, 1)
    return out[0], out[1]


def _robot_view(
    rig: SimRig, bottle: str, q: dict[str, np.ndarray], full: bool
) -> tuple[np.ndarray, np.ndarray]:
    import mujoco

    from services.sim.render import StereoRenderer
    from services.sim.scene import SceneConfig
    from services.sim.world import SimWorld

    twin = SimWorld(SceneConfig(variant="robot", bottle=bottle))
    src, dst = rig.world.data, twin.data
    # Same joint values, bottle and cap: the robot's qpos layout matches the master's (same scene tree).
    dst.qpos[:] = src.qpos
    mujoco.mj_forward(twin.model, dst)
    renderer = StereoRenderer(twin.model, full=full)
    try:
        return renderer.render(dst)
    finally:
        renderer.close()


def render_picture(
    variant: str, bottle: str, seed: int, at_s: float, full: bool, out: str, mask: bool = False
) -> Path:
    left, right = stereo_at(variant, bottle, seed, at_s, full, mask)
    gap = np.full((left.shape[0], 4, 3), 255, np.uint8)
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.hstack([left, gap, right]), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path
