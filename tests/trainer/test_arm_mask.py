"""The arm mask: both arms painted out by their kinematics, the same on the master's views and the twin's."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.kinematics.fk import fk_tip
from services.kinematics.state import state7_from_tip
from services.sim.layout import ARMS
from trainer.dataset.arm_mask import ArmMask
from trainer.dataset.steps import episode_steps

MASK = ArmMask(subtasks=("GraspCap", "Rotate"))
# both arms at a GraspCap moment of a demonstration: the left hand above the cap, the right at the bottle
GRASP_CAP_Q = np.array([[-0.78, -1.36, 1.59, -1.8, -1.57, -2.63], [0.31, -1.2, 2.28, -1.08, 1.19, -1.57]])


def _tip_state7(q: np.ndarray) -> np.ndarray:
    """(N, 2, 6) → (N, 2, 7): the tip the robot's FK (or the master's calibration) puts there."""
    return state7_from_tip(fk_tip(q), np.zeros(q.shape[:-1]))


def _geom_classes(model: mujoco.MjModel) -> np.ndarray:
    """Per geom: 0 arm (base to the F/T sensor, the human's hand), 1 gripper, 2 bottle and cap, 3 the rest."""
    out = np.full(model.ngeom, 3)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        bodies, b = [], int(model.geom_bodyid[g])
        while b:
            bodies.append(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "")
            b = int(model.body_parentid[b])
        if any(n.endswith("_gripper") for n in bodies):
            out[g] = 1
        elif name.startswith("human_") or any(n.endswith("_base") for n in bodies):
            out[g] = 0
        elif any("bottle" in n or "cap" in n for n in bodies):
            out[g] = 2
    return out


@pytest.fixture(scope="module")
def master_and_twin_views():
    """Stereo views of the master rig (the operator's hands on its thin arms) and of the twin at the same true
    joint angles, every 0.5 s of one demonstration after GraspBottle's reach, with each side's segmentation,
    the master's encoder angles (they do not see its sag) and the true ones."""
    from services.sim.render import StereoRenderer
    from services.sim.rig import RigConfig, SimRig
    from services.sim.samples import StereoSample
    from services.sim.scene import SceneConfig
    from services.sim.world import SimWorld

    out = []
    with SimRig(RigConfig(bottle="A", render=True, stereo_hz=10.0)) as rig:
        twin = SimWorld(SceneConfig(variant="robot", bottle="A"))
        master_seg, twin_seg = StereoRenderer(rig.world.model), StereoRenderer(twin.model)
        classes = _geom_classes(rig.world.model), _geom_classes(twin.model)
        try:
            n = 0
            for sample in rig.episode(7):
                if not isinstance(sample, StereoSample) or rig.world.time_s < 3.0:
                    continue
                n += 1
                if n % 5:
                    continue
                twin.data.qpos[:] = rig.world.data.qpos
                mujoco.mj_forward(twin.model, twin.data)
                views = np.stack([sample.left_rgb, sample.right_rgb]), np.stack(twin_seg.render(twin.data))
                seg = [
                    np.stack([cls[np.maximum(r.segmentation(d, eye), 0)] for eye in ("left", "right")])
                    for cls, r, d in zip(
                        classes, (master_seg, twin_seg), (rig.world.data, twin.data), strict=True
                    )
                ]
                out.append(
                    {
                        "master": views[0].transpose(0, 3, 1, 2),
                        "twin": views[1].transpose(0, 3, 1, 2),
                        "seg": seg,
                        "encoders": np.stack([rig.encoders(a) for a in ARMS]),
                        "true": np.stack([rig.world.joint_angles_rad(a) for a in ARMS]),
                    }
                )
        finally:
            master_seg.close()
            twin_seg.close()
    assert len(out) >= 8
    return out


def test_the_mask_covers_both_arms_and_the_hands_and_leaves_the_bottle_and_fingers(
    master_and_twin_views,
) -> None:
    covered = {(side, c): [0, 0] for side in ("master", "twin") for c in range(4)}
    for v in master_and_twin_views:
        tip = _tip_state7(v["true"][None])  # the master's calibrated tip is where the tip really is
        for side, q, seg in (("master", v["encoders"], v["seg"][0]), ("twin", v["true"], v["seg"][1])):
            masked = MASK.pixels(q[None], tip, 256)[0]
            for c in range(4):
                covered[side, c][0] += int((masked & (seg == c)).sum())
                covered[side, c][1] += int((seg == c).sum())
    share = {k: m / t for k, (m, t) in covered.items()}
    for side in ("master", "twin"):
        assert share[side, 0] > 0.98, share  # the arms and the operator's hands
        assert share[side, 2] < 0.01, share  # the bottle and the cap
        assert share[side, 1] < 0.6, share  # the gripper: its fingers stay in view
    # the mask sits on the gripper the same way on both sides of the gap
    assert abs(share["master", 1] - share["twin", 1]) < 0.05, share


def test_masked_master_and_twin_views_are_alike_where_the_plain_ones_differ(master_and_twin_views) -> None:
    plain, masked = [], []
    for v in master_and_twin_views:
        tip = _tip_state7(v["true"][None])
        master, twin = v["master"][None], v["twin"][None]
        plain.append(np.abs(master.astype(int) - twin).mean())
        masked.append(
            np.abs(
                MASK.apply(master, v["encoders"][None], tip).astype(int)
                - MASK.apply(twin, v["true"][None], tip)
            ).mean()
        )
    assert np.mean(plain) > 8.0  # grey levels per pixel: the hands and arms differ
    assert np.mean(masked) < 1.0


def test_the_mask_paints_its_grey_on_a_copy_and_scales_with_the_view() -> None:
    q = GRASP_CAP_Q[None]
    tip = _tip_state7(q)
    frames = np.full((1, 2, 3, 64, 64), 200, np.uint8)
    out = MASK.apply(frames, q, tip)
    assert (frames == 200).all()  # the input is untouched
    painted = (out == MASK.grey).all(axis=2)
    assert painted.any() and not painted.all()
    assert set(np.unique(out)) == {MASK.grey, 200}
    fine = MASK.pixels(q, tip, 256)[0].reshape(2, 64, 4, 64, 4).mean(axis=(2, 4))
    assert np.abs(fine - painted[0]).mean() < 0.05  # the same shape at 64² as at 256²


def test_bad_input_is_refused_naming_what_is_wrong() -> None:
    q = np.zeros((1, 2, 6))
    with pytest.raises(ValueError, match="joint angles"):
        MASK.pixels(np.zeros((1, 2, 5)), _tip_state7(q), 64)
    with pytest.raises(ValueError, match="joint angles"):
        MASK.pixels(np.full((1, 2, 6), np.nan), _tip_state7(q), 64)
    with pytest.raises(ValueError, match="tip states"):
        MASK.pixels(q, np.zeros((2, 2, 7)), 64)
    with pytest.raises(ValueError, match="do not match"):
        MASK.apply(np.zeros((2, 2, 3, 8, 8), np.uint8), q, _tip_state7(q))
    with pytest.raises(ValueError, match="bad arm mask"):
        ArmMask(margin_m=-0.01)


def test_a_versions_config_round_trips_and_old_versions_have_no_mask() -> None:
    assert ArmMask.from_config(MASK.to_config()) == MASK
    assert not ArmMask.from_config(None).enabled
    assert not ArmMask().enabled
    assert MASK.applies_to("GraspCap") and not MASK.applies_to("GraspBottle")


def test_steps_mask_the_frames_of_the_masked_subtasks_at_the_frames_joint_angles() -> None:
    from tests.trainer.test_dataset import synthetic_streams

    ep = synthetic_streams()
    ep.frames = np.full((len(ep.frames_t_ns), 2, 3, 32, 32), 200, np.uint8)
    ep.view_size = 32
    ep.q_rad = np.tile(GRASP_CAP_Q, (len(ep.joints_t_ns), 1, 1))
    ep.q_rad[:, 0, 0] += np.linspace(-0.3, 0.3, len(ep.joints_t_ns))  # the left shoulder pans
    ep.state7 = _tip_state7(ep.q_rad)
    bottle = episode_steps(ep, "GraspBottle", rate_hz=10.0, window=4, arm_mask=MASK)
    cap = episode_steps(ep, "GraspCap", rate_hz=10.0, window=4, arm_mask=MASK)
    assert (bottle.frames == 200).all()  # GraspBottle is not a masked subtask
    frame_t = ep.frames_t_ns[np.searchsorted(ep.frames_t_ns, cap.t_ns, side="right") - 1]  # each step's frame
    at = np.searchsorted(ep.joints_t_ns, frame_t, side="right") - 1  # the joint sample at or before it
    for k in (0, len(cap) - 1):
        expected = MASK.pixels(ep.q_rad[at[k]][None], ep.state7[at[k]][None], 32)[0]
        assert ((cap.frames[cap.frame_index[k]] == MASK.grey).all(axis=1) == expected).all()
    assert not np.array_equal(cap.frames[0], cap.frames[-1])  # the mask moved with the arm


def test_a_capsule_reaching_behind_the_eyes_is_cut_at_the_near_plane(recwarn) -> None:
    from services.sim.camera import StereoCamera
    from services.sim.layout import Layout
    from trainer.dataset.arm_mask import rasterise

    cam = StereoCamera.from_layout(Layout())
    pose, k = cam.world_from_cv["left"], cam.intrinsics["left"]
    ray = pose[:3, :3] @ np.array([(128 - k.cx_px) / k.fx_px, (128 - k.cy_px) / k.fy_px, 1.0])
    eye, forward = pose[:3, 3], ray / np.linalg.norm(ray)  # the ray through the middle of the view
    ahead = eye + 0.7 * forward
    a = np.array([[ahead, eye + 0.7 * forward, eye - 0.5 * forward]])  # (1, K=3, 3)
    b = np.array([[ahead + 0.01, eye - 0.3 * forward, eye - 0.2 * forward]])
    masks = [rasterise(a[:, [k]], b[:, [k]], np.array([0.02]), 64, cam)[0, 0] for k in range(3)]
    assert masks[0][28:36, 28:36].any()  # in front: a small disc at the centre
    assert masks[1].mean() > 0.3  # from the centre to behind the eye: it fills much of the view
    assert not masks[2].any()  # wholly behind: nothing
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_the_layouts_arm_bases_are_where_the_scene_puts_them() -> None:
    from services.sim.layout import Layout
    from services.sim.scene import SceneConfig
    from services.sim.world import SimWorld

    world = SimWorld(SceneConfig(variant="robot", bottle="A"))
    for arm in ARMS:
        assert np.allclose(Layout().world_from_base(arm), world.world_from_base(arm), atol=1e-9)
