"""Rendering the head's two eyes with MuJoCo's offscreen renderer (EGL by default, see __init__)."""

from __future__ import annotations

import mujoco
import numpy as np

from services.sim import camera


class StereoRenderer:
    """Renders both eyes: the 256×256 global views (the paper's crops) or the full 1280×720 frames."""

    def __init__(self, model: mujoco.MjModel, full: bool = False) -> None:
        k = camera.intrinsics("left", full)
        self._renderer = mujoco.Renderer(model, height=k.height_px, width=k.width_px)
        self._cameras = [eye + ("_full" if full else "") for eye in camera.EYES]

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) RGB uint8 images, each its own array."""
        out = []
        for name in self._cameras:
            self._renderer.update_scene(data, camera=name)
            out.append(self._renderer.render().copy())
        return out[0], out[1]

    def segmentation(self, data: mujoco.MjData, eye: str) -> np.ndarray:
        """(H, W) geom id per pixel for one eye (−1 where no geom)."""
        self._renderer.enable_segmentation_rendering()
        try:
            self._renderer.update_scene(data, camera=self._cameras[camera.EYES.index(eye)])
            seg = self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()
        return np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)

    def close(self) -> None:
        self._renderer.close()
