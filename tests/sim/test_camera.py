"""Camera model: the 256² render is the paper's crop of the 1280×720 frame, and projection hits the render."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim.camera import CROP_CENTRE_PX, EYES, GLOBAL_VIEW_PX, StereoCamera, intrinsics
from services.sim.render import StereoRenderer
from services.sim.scene import SceneConfig
from services.sim.world import EpisodeSetup, SimWorld


@pytest.fixture(scope="module")
def world() -> SimWorld:
    w = SimWorld(SceneConfig(variant="robot"))
    from services.sim.demonstrator import home_tip_poses
    from services.sim.rig import home_joint_angles

    w.reset(EpisodeSetup((0.47, -0.01), 0.3, 0.2), home_joint_angles(w, home_tip_poses()), 0.085)
    return w


def test_crop_intrinsics_follow_the_paper_centres() -> None:
    left, right = intrinsics("left"), intrinsics("right")
    assert (left.width_px, left.height_px) == (256, 256)
    assert (left.cx_px, left.cy_px) == (640 - (678 - 128), 360 - (428 - 128))
    assert (right.cx_px, right.cy_px) == (640 - (756 - 128), 360 - (428 - 128))
    assert left.fx_px == intrinsics("left", full=True).fx_px == 640.0


@pytest.mark.parametrize("eye", EYES)
def test_the_256_render_equals_the_crop_of_the_full_frame(world: SimWorld, eye: str) -> None:
    crop = StereoRenderer(world.model).render(world.data)[EYES.index(eye)]
    full = StereoRenderer(world.model, full=True).render(world.data)[EYES.index(eye)]
    u, v = (int(c) - GLOBAL_VIEW_PX // 2 for c in CROP_CENTRE_PX[eye])
    window = full[v : v + GLOBAL_VIEW_PX, u : u + GLOBAL_VIEW_PX].astype(int)
    differ = np.any(np.abs(crop.astype(int) - window) > 24, axis=-1)
    assert differ.mean() < 0.01  # rasterisation may differ on a few edge pixels, nothing more


@pytest.mark.parametrize("eye", EYES)
def test_projected_points_land_on_their_geoms_in_the_render(world: SimWorld, eye: str) -> None:
    stereo = StereoCamera.from_layout(world.config.layout)
    renderer = StereoRenderer(world.model)
    seg = renderer.segmentation(world.data, eye)
    checks = {
        "cap": world.world_cap_centre_m(),
        "bottle_body": world.world_from_bottle()[:3, 3] + (0, 0, world.spec.grasp_height_m),
    }
    for geom, point in checks.items():
        u, v = stereo.project(eye, point)
        assert 0 <= u < 256 and 0 <= v < 256
        assert world.model.geom(int(seg[int(v), int(u)])).name.startswith(geom.split("_")[0])


def test_points_behind_the_eye_do_not_project() -> None:
    stereo = StereoCamera.from_layout(SceneConfig().layout)
    behind = stereo.world_from_cv["left"][:3, 3] - stereo.world_from_cv["left"][:3, 2]
    assert np.all(np.isnan(stereo.project("left", behind)))
