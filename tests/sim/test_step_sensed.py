"""SimWorld.step_sensed (the physics steps in C through mujoco.rollout, the sensors after each step) against
stepping one mj_step at a time and reading data.sensordata: bit for bit, warnings included."""

from __future__ import annotations

import mujoco
import numpy as np

from services.sim.layout import ARMS

FULL = int(mujoco.mjtState.mjSTATE_INTEGRATION)


def _same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape and np.array_equal(a, b)


def _bare(world, n: int, ctrl, actuators):
    m, d = world.model, world.data
    out = np.empty((n, m.nsensordata))
    for i in range(n):
        if ctrl is not None:
            d.ctrl[actuators] = ctrl[i]
        mujoco.mj_step(m, d)
        out[i] = d.sensordata
    return out


def _two_worlds():
    from services.sim.demonstrator import home_tip_poses
    from services.sim.rig import home_joint_angles
    from services.sim.scene import SceneConfig
    from services.sim.world import EpisodeSetup, SimWorld

    worlds = []
    for _ in range(2):
        w = SimWorld(SceneConfig(variant="robot"))
        w.reset(EpisodeSetup((0.47, -0.01), 0.2, 0.2), home_joint_angles(w, home_tip_poses()), 0.085)
        worlds.append(w)
    return worlds


def _no_slow_loop(world, monkeypatch) -> None:
    def refuse(*_a) -> None:
        raise AssertionError("stepped in the Python loop")

    monkeypatch.setattr(world, "_step_loop", refuse)


def test_step_sensed_equals_stepping_and_reading_each_step(monkeypatch) -> None:
    a, b = _two_worlds()
    _no_slow_loop(a, monkeypatch)  # the rollout path, not its fallback
    acts = np.concatenate([a.arms[arm].actuators for arm in ARMS])
    rng = np.random.default_rng(0)
    q0 = a.data.ctrl[acts].copy()
    for i, (n, moving) in enumerate(((7, True), (30, False), (1, True), (50, True), (20, True), (12, False))):
        ctrl = q0 + 0.02 * rng.standard_normal((n, len(acts))) if moving else None
        for w in (a, b):  # inputs the rollout would reset unless carried along: kept through the steps
            w.data.qfrc_applied[w.cap_dof] = 0.01 * n
            w.data.xfrc_applied[w.bottle_body, 2] = 0.1 * i
            w.data.eq_active[-1] = i < 4
        _same(a.step_sensed(n, ctrl, acts if moving else None), _bare(b, n, ctrl, acts))
        assert np.array_equal(_full_state(a), _full_state(b)), (n, moving)
    full = np.tile(a.data.ctrl, (9, 1))  # every actuator's controls (actuators=None)
    full[:, acts] += 0.01
    _same(a.step_sensed(9, full), _bare(b, 9, full, slice(None)))
    assert np.array_equal(_full_state(a), _full_state(b))
    assert not any(a.warning_counts().values())


def test_a_warning_inside_step_sensed_leaves_what_stepping_leaves(tmp_path, monkeypatch) -> None:
    """mujoco.rollout clears the warning counters and stops at a warning: the world must not."""
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the warnings to ./MUJOCO_LOG.TXT
    a, b = _two_worlds()
    acts = a.arms["left"].actuators
    ctrl = np.tile(a.data.ctrl[acts], (20, 1))
    ctrl[5, 2] = np.nan  # mjWARN_BADCTRL in step 5
    loops = []
    step_loop = a._step_loop
    a._step_loop = lambda *args: loops.append(1) or step_loop(*args)
    _same(a.step_sensed(20, ctrl, acts), _bare(b, 20, ctrl, acts))
    assert loops == [1]  # the rollout stopped at the warning and the call was stepped again
    assert np.array_equal(_full_state(a), _full_state(b))
    assert a.warning_counts() == b.warning_counts() and any(a.warning_counts().values())
    # with the counters already set (the rollout would clear them) it steps the slow way too
    _same(a.step_sensed(9, ctrl[:9], acts), _bare(b, 9, ctrl[:9], acts))
    assert a.warning_counts() == b.warning_counts()


def _full_state(world) -> np.ndarray:
    out = np.empty(mujoco.mj_stateSize(world.model, FULL))
    mujoco.mj_getState(world.model, world.data, out, FULL)
    return out
