"""The scene generator: DH-exact arms, the tool geometry, variants, physics rate, identical cameras."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.kinematics.fk import fk_flange
from services.kinematics.tool import GRIPPER_TIP_FROM_FLANGE_M
from services.sim.bottles import BOTTLE_NAMES
from services.sim.human_mjcf import HUMAN_PREFIX
from services.sim.layout import ARMS
from services.sim.scene import VARIANTS, SceneConfig, build_mjcf, build_model
from services.sim.world import SimWorld


@pytest.mark.parametrize("variant", VARIANTS)
def test_flange_site_equals_dh_forward_kinematics(variant: str) -> None:
    world = SimWorld(SceneConfig(variant=variant))
    m, d = world.model, world.data
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = {arm: rng.uniform(-np.pi, np.pi, 6) for arm in ARMS}
        for arm in ARMS:
            d.qpos[world.arms[arm].qpos] = q[arm]
        mujoco.mj_kinematics(m, d)
        for arm in ARMS:
            site = m.site(f"{arm}_flange").id
            expected = world.world_from_base(arm) @ fk_flange(q[arm], "ur5")
            np.testing.assert_allclose(d.site_xpos[site], expected[:3, 3], atol=1e-12)
            np.testing.assert_allclose(d.site_xmat[site].reshape(3, 3), expected[:3, :3], atol=1e-12)
            tip = world.world_from_tip(arm)
            np.testing.assert_allclose(
                tip[:3, 3], expected[:3, 3] + GRIPPER_TIP_FROM_FLANGE_M * expected[:3, 2], atol=1e-12
            )


def test_ur5e_table_builds_the_same_way() -> None:
    world = SimWorld(SceneConfig(robot="ur5e"))
    q = np.array([0.3, -1.2, 1.1, -0.4, 0.9, 0.2])
    world.data.qpos[world.arms["left"].qpos] = q
    mujoco.mj_kinematics(world.model, world.data)
    expected = world.world_from_base("left") @ fk_flange(q, "ur5e")
    np.testing.assert_allclose(
        world.data.site_xpos[world.model.site("left_flange").id], expected[:3, 3], atol=1e-12
    )


@pytest.mark.parametrize("bottle", BOTTLE_NAMES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_and_bottle_builds_at_500_hz_or_faster(variant: str, bottle: str) -> None:
    model = build_model(SceneConfig(variant=variant, bottle=bottle))
    assert model.opt.timestep <= 0.002
    assert model.nu == 14  # 2 × (6 joint servos + 1 gripper)
    assert model.sensor("left_ft_force").dim[0] == 3 and model.sensor("right_ft_torque").dim[0] == 3


def test_only_the_master_has_the_human_and_other_link_colours() -> None:
    robot, master = (build_model(SceneConfig(variant=v)) for v in ("robot", "master"))
    human = [master.geom(i).name for i in range(master.ngeom) if master.geom(i).name.startswith(HUMAN_PREFIX)]
    assert len(human) >= 2 * 10
    assert not any(robot.geom(i).name.startswith(HUMAN_PREFIX) for i in range(robot.ngeom))
    tube = "left_tube2"
    assert not np.allclose(robot.geom(tube).rgba, master.geom(tube).rgba)
    assert master.geom(tube).size[0] < robot.geom(tube).size[0]  # the master's links are thin


def test_the_head_cameras_sit_at_the_same_pose_in_both_variants() -> None:
    robot, master = (SimWorld(SceneConfig(variant=v)) for v in ("robot", "master"))
    for name in ("left", "right", "left_full", "right_full"):
        cam_r, cam_m = robot.model.camera(name).id, master.model.camera(name).id
        np.testing.assert_array_equal(robot.data.cam_xpos[cam_r], master.data.cam_xpos[cam_m])
        np.testing.assert_array_equal(robot.data.cam_xmat[cam_r], master.data.cam_xmat[cam_m])


def test_bad_configs_are_refused() -> None:
    with pytest.raises(ValueError, match="variant"):
        SceneConfig(variant="puppet")
    with pytest.raises(ValueError, match="bottle"):
        SceneConfig(bottle="D")
    with pytest.raises(ValueError, match="500 Hz"):
        SceneConfig(timestep_s=0.005)


def test_the_mjcf_reads_no_files() -> None:
    xml = build_mjcf(SceneConfig(variant="master"))
    assert "file=" not in xml and "<include" not in xml
