"""The task physics and its detectors: success, slip without F/T adaptation, the calibrated replay."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.kinematics.tool import GRIPPER_OPEN_MAX_M
from services.sim.demonstrator import DemoConfig
from services.sim.detectors import TaskMonitor
from services.sim.recording import record
from services.sim.replay import TwinReplayer
from services.sim.rig import RigConfig, SimRig, episode_setup
from services.sim.samples import EpisodeEnd
from services.sim.scene import SceneConfig
from services.sim.world import EpisodeSetup, SimWorld


def _high_torque_seed(rig: SimRig, above_nm: float = 0.38) -> int:
    return next(s for s in range(100) if episode_setup(s, rig.world).cap_torque_nm > above_nm)


def test_the_reference_demonstration_succeeds_at_every_subtask(master_episode: list) -> None:
    end = master_episode[-1]
    assert isinstance(end, EpisodeEnd)
    assert end.outcome.cumulative() == {"GraspBottle": True, "GraspCap": True, "Rotate": True}, (
        end.outcome.reason
    )
    assert end.outcome.cap_angle_rad >= np.radians(90)


def test_without_ft_adaptation_a_stiff_cap_slips_and_rotate_fails() -> None:
    outcomes = {}
    for adapt in (True, False):
        with SimRig(RigConfig(render=False, demo=DemoConfig(adapt_to_ft=adapt))) as rig:
            seed = _high_torque_seed(rig)
            outcomes[adapt] = record(rig.episode(seed), seed).outcome
    assert outcomes[True].success["Rotate"], outcomes[True].reason
    assert not outcomes[False].success["Rotate"]
    assert outcomes[False].success["GraspCap"]  # same grasp; only the squeeze during strokes differs
    assert outcomes[False].slip_rad > outcomes[True].slip_rad + np.radians(20)


def test_the_cap_holds_below_its_required_torque_and_turns_above_it() -> None:
    world = SimWorld(SceneConfig())
    from services.sim.demonstrator import home_tip_poses
    from services.sim.rig import home_joint_angles

    q = home_joint_angles(world, home_tip_poses())
    turned = {}
    for torque_nm in (0.27, 0.45):
        world.reset(EpisodeSetup((0.47, 0.0), 0.0, cap_torque_nm=0.3), q, 0.085)
        for _ in range(1000):  # 2 s with a pure torque on the cap
            world.data.qfrc_applied[world.cap_dof] = torque_nm
            world.step()
        turned[torque_nm] = world.cap_angle_rad()
    # at 90 % of its friction it holds still: the noslip pass leaves no creep (0.3° in 2 s without it)
    assert abs(turned[0.27]) < np.radians(0.01)
    assert turned[0.45] > np.radians(20)


def test_detectors_refuse_an_empty_grasp() -> None:
    world = SimWorld(SceneConfig())
    from services.sim.demonstrator import home_tip_poses
    from services.sim.rig import home_joint_angles

    world.reset(EpisodeSetup((0.47, 0.0), 0.0, 0.2), home_joint_angles(world, home_tip_poses()), 0.085)
    monitor = TaskMonitor(world)
    assert not monitor.end("GraspBottle") and "right pads" in monitor.outcome.reason["GraspBottle"]
    assert not monitor.end("GraspCap") and "left pads" in monitor.outcome.reason["GraspCap"]
    assert not monitor.end("Rotate")
    assert monitor.outcome.cumulative() == {"GraspBottle": False, "GraspCap": False, "Rotate": False}
    with pytest.raises(ValueError):
        monitor.end("Dance")


def test_a_grasp_on_the_cap_s_rim_is_not_a_graspcap() -> None:
    """Both pads squeeze the cap at every height here; only the grasps along the cap's middle count."""
    from services.sim.demonstrator import home_tip_poses
    from services.sim.motion import frame
    from services.sim.rig import home_joint_angles

    world = SimWorld(SceneConfig())
    setup = EpisodeSetup((0.47, 0.0), 0.0, 0.2)
    world.reset(setup, home_joint_angles(world, home_tip_poses()), 0.085)
    cap, axis = world.world_cap_centre_m(), world.world_from_bottle()[:3, 2]
    verdicts = {}
    for height_mm in (1, 8, 14, 18):
        tips = {**home_tip_poses(), "left": frame(cap + height_mm / 1000 * axis, (1.0, 0.0, 0.0), -axis)}
        world.reset(setup, home_joint_angles(world, tips), 0.045)
        world.set_gripper("left", 2 * world.spec.cap_radius_m - 0.008)
        for _ in range(500):  # 1 s: the fingers close on the cap
            world.step()
        assert all(world.pad_contacts("left", frozenset({world.cap_geom}))) and world.grip_force_n("left") > 2
        monitor = TaskMonitor(world)
        verdicts[height_mm] = (monitor.end("GraspCap"), monitor.outcome.reason["GraspCap"])
    assert verdicts[1] == (True, "ok") and verdicts[8] == (True, "ok")
    for height_mm in (14, 18):
        assert verdicts[height_mm][0] is False and "above the cap's middle" in verdicts[height_mm][1]


def test_the_calibrated_replay_succeeds_and_corrects_the_sag(
    master_episode: list, calibration_session
) -> None:
    from services.sim.recording import Recording

    rec = Recording(0)
    for s in master_episode:
        rec.add(s)
    cal = calibration_session.calibration
    calibrated = TwinReplayer("A", cal).replay(rec)
    assert calibrated.cumulative()["Rotate"], calibrated.reason
    # Uncalibrated, the twin's tip rides ~2 cm above where the demonstrator's was.
    twin = TwinReplayer("A", None)
    target = twin.target("left", rec.joints["left"][-1].q_rad)
    good = TwinReplayer("A", cal).target("left", rec.joints["left"][-1].q_rad)
    assert 0.012 < target[2, 3] - good[2, 3] < 0.03


def _cap_descent_offsets_mm(config: DemoConfig, seed: int) -> tuple[np.ndarray, dict]:
    """The left tip's distance from the cap's axis (mm) at each encoder tick of GraspCap while it is below
    the stop 3 cm above the grasp (the first correction done), and the episode's outcome."""
    from services.sim.samples import PedalEvent, TruthSample

    offsets, in_grasp_cap, outcome = [], False, None
    with SimRig(RigConfig(render=False, demo=config)) as rig:
        w = rig.world
        for sample in rig.episode(seed):
            if isinstance(sample, PedalEvent) and sample.subtask == "GraspCap":
                in_grasp_cap = sample.kind == "start"
            elif isinstance(sample, TruthSample) and in_grasp_cap:
                axis = w.world_from_bottle()[:3, 2]
                d = sample.world_from_tip_mocap["left"][:3, 3] - w.world_cap_centre_m()
                height = d @ axis
                if 0.0 < height < 0.026:
                    offsets.append(1e3 * np.linalg.norm(d - height * axis))
            elif isinstance(sample, EpisodeEnd):
                outcome = sample.outcome
    return np.asarray(offsets), outcome


def test_the_cap_descent_drifts_beside_the_cap_and_is_lined_up_before_the_grasp() -> None:
    """With the drift the hand passes a few mm beside the cap's axis just above it and still grasps the cap
    (the recordings hold the correction); without it the whole descent stays on the axis."""
    drifting, outcome = _cap_descent_offsets_mm(DemoConfig(cap_drift_m=0.008), SEED_DRIFT)
    assert outcome.cumulative()["GraspCap"], outcome.reason
    straight, outcome = _cap_descent_offsets_mm(DemoConfig(cap_drift_m=0.0), SEED_DRIFT)
    assert outcome.cumulative()["GraspCap"], outcome.reason
    assert straight.max() < 3.0  # perception noise and servo lag only
    assert drifting.max() > straight.max() + 3.0
    assert drifting[-5:].max() < 3.0  # lined up again by the grasp


SEED_DRIFT = 4


def _left_gripper_ticks(config: DemoConfig, seed: int) -> tuple[list[tuple[bool, float | None, float]], dict]:
    """Every left encoder tick of an episode as (in GraspCap, the left tip's height in mm above the cap's
    centre along its axis (None before the first truth sample), the gripper's opening in m), and the
    episode's outcome."""
    from services.sim.samples import JointSample, PedalEvent, TruthSample

    ticks, height, in_grasp_cap, outcome = [], None, False, None
    with SimRig(RigConfig(render=False, demo=config)) as rig:
        w = rig.world
        for sample in rig.episode(seed):
            if isinstance(sample, PedalEvent) and sample.subtask == "GraspCap":
                in_grasp_cap = sample.kind == "start"
            elif isinstance(sample, TruthSample):
                d = sample.world_from_tip_mocap["left"][:3, 3] - w.world_cap_centre_m()
                height = 1e3 * float(d @ w.world_from_bottle()[:3, 2])
            elif isinstance(sample, JointSample) and sample.arm == "left":
                ticks.append((in_grasp_cap, height, sample.gripper_m))
            elif isinstance(sample, EpisodeEnd):
                outcome = sample.outcome
    return ticks, outcome


def _cap_closings_mm(config: DemoConfig, seed: int) -> tuple[list[float], dict]:
    """Heights (mm above the cap's centre, along its axis) of the left tip at each encoder tick of GraspCap
    below 45 mm where the left gripper's command closed by more than 0.2 mm (higher up, on the way over
    the cap, it closes from its home opening to the approach's), and the episode's outcome."""
    ticks, outcome = _left_gripper_ticks(config, seed)
    heights = [
        height
        for (_, _, last), (in_grasp_cap, height, opening) in itertools.pairwise(ticks)
        if in_grasp_cap and opening < last - 0.0002 and height < 45.0
    ]
    return heights, outcome


def test_with_the_fingers_open_until_the_grasp_the_cap_descent_closes_them_only_at_the_cap() -> None:
    """The pre-close 3 cm above the cap is a closing far from it in the recordings; without it every closing
    of GraspCap happens with the fingertips at the cap, and the demonstrator still grasps it."""
    open_, outcome = _cap_closings_mm(DemoConfig(cap_open_until_grasp=True, cap_open_wide=False), SEED_DRIFT)
    assert outcome.cumulative()["GraspCap"], outcome.reason
    assert open_ and max(open_) < 8.0
    pre_closed, outcome = _cap_closings_mm(
        DemoConfig(cap_open_until_grasp=False, cap_open_wide=False), SEED_DRIFT
    )
    assert outcome.cumulative()["GraspCap"], outcome.reason
    assert max(pre_closed) > 20.0


def _cap_descent_openings_mm(config: DemoConfig, seed: int) -> tuple[list[float], dict]:
    """The left gripper's opening (mm) at each encoder tick of GraspCap with the left tip between 5 and 30 mm
    above the cap's centre (along its axis), and the episode's outcome."""
    ticks, outcome = _left_gripper_ticks(config, seed)
    return [
        1e3 * g for in_grasp_cap, h, g in ticks if in_grasp_cap and h is not None and 5.0 < h < 30.0
    ], outcome


def test_with_a_wide_open_hand_the_fingers_come_down_on_the_cap_fully_open_and_still_grasp_it() -> None:
    wide, outcome = _cap_descent_openings_mm(
        DemoConfig(cap_open_until_grasp=True, cap_open_wide=True), SEED_DRIFT
    )
    assert outcome.cumulative()["Rotate"], outcome.reason
    assert wide and min(wide) > 1e3 * GRIPPER_OPEN_MAX_M - 1.0
    narrow, outcome = _cap_descent_openings_mm(
        DemoConfig(cap_open_until_grasp=True, cap_open_wide=False), SEED_DRIFT
    )
    assert outcome.cumulative()["Rotate"], outcome.reason
    assert narrow and max(narrow) < 60.0  # the cap's width (30 mm) plus the clearance and 1 cm


def _right_tip_off_axis_mm(config: DemoConfig, seed: int) -> tuple[float, dict]:
    """How far the right tip is from the bottle's axis (mm, across it) when GraspBottle ends, and the
    episode's outcome."""
    from services.sim.samples import PedalEvent, TruthSample

    off, outcome, truth = None, None, None
    with SimRig(RigConfig(render=False, demo=config)) as rig:
        w = rig.world
        for sample in rig.episode(seed):
            if isinstance(sample, TruthSample):
                truth = sample
            elif isinstance(sample, PedalEvent) and (sample.subtask, sample.kind) == ("GraspBottle", "end"):
                bottle_from_world = np.linalg.inv(w.world_from_bottle())
                tip = bottle_from_world @ truth.world_from_tip_mocap["right"]
                off = 1e3 * float(np.hypot(*tip[:2, 3]))
            elif isinstance(sample, EpisodeEnd):
                outcome = sample.outcome
    return off, outcome


def test_a_demonstrator_that_stops_short_of_the_bottle_s_axis_grasps_it_there_and_finishes_the_task() -> None:
    """bottle_grasp_short_m puts the right hand off the bottle's axis by what it asks, as a robot that
    grasps short holds it, and the demonstration still succeeds."""
    on_axis, outcome = _right_tip_off_axis_mm(DemoConfig(), SEED_DRIFT)
    assert outcome.cumulative()["Rotate"], outcome.reason
    short, outcome = _right_tip_off_axis_mm(DemoConfig(bottle_grasp_short_m=(0.02, 0.02)), SEED_DRIFT)
    assert outcome.cumulative()["Rotate"], outcome.reason
    assert on_axis < 6.0
    assert 18.0 < short < 24.0, short
    assert outcome.grasp_off_axis_m == pytest.approx(short / 1e3, abs=0.0015)  # what the detector keeps
    with pytest.raises(ValueError, match="bottle_grasp_short_m"):
        DemoConfig(bottle_grasp_short_m=(0.0, 0.05))
