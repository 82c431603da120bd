"""SimWorld: one MuJoCo model + data with named handles, episode reset, servo commands and raw readings.

Every reading returns a fresh array (never a view into MjData), in the unit and frame its name says.
Frames: world (z up), base (an arm's DH frame 0), tip (between the finger pads, z along the tool axis,
y along the finger travel), ft (the F/T sensor: flange orientation, origin at the sensor's face).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from services.sim.bottles import BottleSpec, bottle_spec
from services.sim.layout import ARMS
from services.sim.scene import SceneConfig, build_model


@dataclass(frozen=True)
class ArmIds:
    qpos: np.ndarray  # (6,) qpos addresses of joints 1..6
    dof: np.ndarray  # (6,) dof addresses
    actuators: np.ndarray  # (6,) joint servo actuator ids
    grip_actuator: int
    finger_qpos: np.ndarray  # (2,)
    finger_dof: np.ndarray  # (2,)
    ft_force_adr: int
    ft_torque_adr: int
    tip_site: int
    ft_site: int
    base_body: int
    pad_geoms: tuple[int, int]
    gripper_geoms: frozenset[int]


def _arm_ids(model: mujoco.MjModel, arm: str) -> ArmIds:
    p = f"{arm}_"
    joints = [model.joint(f"{p}j{i}").id for i in range(1, 7)]
    fingers = [model.joint(f"{p}finger_{s}").id for s in "ab"]
    gripper_bodies = {model.body(f"{p}gripper").id, *(model.body(f"{p}finger_{s}").id for s in "ab")}
    return ArmIds(
        qpos=np.array([model.jnt_qposadr[j] for j in joints]),
        dof=np.array([model.jnt_dofadr[j] for j in joints]),
        actuators=np.array([model.actuator(f"{p}j{i}").id for i in range(1, 7)]),
        grip_actuator=model.actuator(f"{p}grip").id,
        finger_qpos=np.array([model.jnt_qposadr[j] for j in fingers]),
        finger_dof=np.array([model.jnt_dofadr[j] for j in fingers]),
        ft_force_adr=int(model.sensor_adr[model.sensor(f"{p}ft_force").id]),
        ft_torque_adr=int(model.sensor_adr[model.sensor(f"{p}ft_torque").id]),
        tip_site=model.site(f"{p}tip").id,
        ft_site=model.site(f"{p}ft").id,
        base_body=model.body(f"{p}base").id,
        pad_geoms=(model.geom(f"{p}pad_a").id, model.geom(f"{p}pad_b").id),
        gripper_geoms=frozenset(
            int(g) for g in np.nonzero(np.isin(model.geom_bodyid, list(gripper_bodies)))[0]
        ),
    )


# MuJoCo's warnings after which it resets the simulation to its initial state (mj_checkPos/Vel/Acc)
UNSTABLE_WARNINGS = frozenset({"mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC"})
_S = mujoco.mjtState
_ROLLOUT_STATE = int(_S.mjSTATE_FULLPHYSICS)  # what mujoco.rollout starts from
_SAVE_SPEC = int(_S.mjSTATE_INTEGRATION)  # everything mj_step depends on (a bit-exact restart)
_QFRC_APPLIED, _XFRC_APPLIED = int(_S.mjSTATE_QFRC_APPLIED), int(_S.mjSTATE_XFRC_APPLIED)
# The user inputs a rollout resets to defaults unless its control vectors carry them (applied forces are
# added only when nonzero: zeroing zeros changes nothing).
_ROLLOUT_INPUTS = int(
    _S.mjSTATE_CTRL
    | _S.mjSTATE_EQ_ACTIVE
    | _S.mjSTATE_MOCAP_POS
    | _S.mjSTATE_MOCAP_QUAT
    | _S.mjSTATE_USERDATA
)
_ROLLOUT_ALL_INPUTS = int(_S.mjSTATE_USER)


@dataclass
class _RolloutBuffers:
    rollout: mj_rollout.Rollout
    models: list[mujoco.MjModel]
    datas: list[mujoco.MjData]
    saved: np.ndarray
    state0: np.ndarray
    warmstart0: np.ndarray
    rows: dict[int, np.ndarray] = field(default_factory=dict)  # mjtState spec → a state vector of it

    def input_row(self, model: mujoco.MjModel, spec: int) -> np.ndarray:
        if spec not in self.rows:
            self.rows[spec] = np.empty(mujoco.mj_stateSize(model, spec))
        return self.rows[spec]


@dataclass(frozen=True)
class EpisodeSetup:
    """What an episode starts from: the bottle's pose on the table and the cap's hidden torque."""

    bottle_xy_m: tuple[float, float]
    bottle_yaw_rad: float
    cap_torque_nm: float

    @classmethod
    def draw(cls, rng: np.random.Generator, spec: BottleSpec, region) -> EpisodeSetup:
        return cls(
            bottle_xy_m=(float(rng.uniform(*region.x_m)), float(rng.uniform(*region.y_m))),
            bottle_yaw_rad=float(rng.uniform(*region.yaw_rad)),
            cap_torque_nm=float(rng.uniform(*spec.cap_torque_nm)),
        )


def _pose(pos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = xmat.reshape(3, 3)
    out[:3, 3] = pos
    return out


class SimWorld:
    """The scene of one variant; physics advances only through step()."""

    def __init__(self, config: SceneConfig | None = None) -> None:
        self.config = config or SceneConfig()
        self.model = build_model(self.config)
        self.data = mujoco.MjData(self.model)
        self.spec: BottleSpec = bottle_spec(self.config.bottle)
        self.arms = {arm: _arm_ids(self.model, arm) for arm in ARMS}
        mujoco.mj_forward(self.model, self.data)
        self._world_from_base = {
            arm: _pose(self.data.xpos[ids.base_body], self.data.xmat[ids.base_body])
            for arm, ids in self.arms.items()
        }
        m = self.model
        self._bottle_qpos = int(m.jnt_qposadr[m.joint("bottle").id])
        self._cap_qpos = int(m.jnt_qposadr[m.joint("cap").id])
        self.cap_dof = int(m.jnt_dofadr[m.joint("cap").id])  # the hinge whose frictionloss is the cap torque
        self.bottle_body = m.body("bottle").id
        self.cap_body = m.body("cap").id
        self.cap_geom = m.geom("cap").id
        self.bottle_geoms = frozenset(
            int(g) for g in np.nonzero(m.geom_bodyid == self.bottle_body)[0] if m.geom_conaffinity[g] & 2
        )
        self._kd_over_kp = {
            arm: np.asarray(self.config.gains.kd_nms_per_rad) / np.asarray(self.config.gains.kp_nm_per_rad)
            for arm in ARMS
        }
        self._kd_over_kp_rows: dict[tuple[str, ...], np.ndarray] = {}
        self._rollout: _RolloutBuffers | None = None  # made on the first step_sensed

    # --- episode ---------------------------------------------------------------------------------------

    def reset(self, setup: EpisodeSetup, q_home: dict[str, np.ndarray], gripper_open_m: float) -> None:
        """Arms at q_home with their grippers open, the bottle standing at the setup's pose, time 0."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for arm, ids in self.arms.items():
            d.qpos[ids.qpos] = q_home[arm]
            d.qpos[ids.finger_qpos] = gripper_open_m / 2
            d.ctrl[ids.actuators] = q_home[arm]
            d.ctrl[ids.grip_actuator] = gripper_open_m
        yaw = setup.bottle_yaw_rad
        d.qpos[self._bottle_qpos : self._bottle_qpos + 7] = (
            *setup.bottle_xy_m,
            self.config.layout.table_top_z_m,
            np.cos(yaw / 2),
            0.0,
            0.0,
            np.sin(yaw / 2),
        )
        m.dof_frictionloss[self.cap_dof] = setup.cap_torque_nm
        mujoco.mj_forward(m, d)

    def step(self, n: int = 1) -> None:
        mujoco.mj_step(self.model, self.data, nstep=n)

    def step_sensed(
        self, n: int, ctrl: np.ndarray | None = None, actuators: np.ndarray | None = None
    ) -> np.ndarray:
        """n physics steps with per-step controls; returns (n, nsensordata): data.sensordata after each step.

        `ctrl` (n, len(actuators)) holds the actuators' controls of each step (`actuators`: ids, default
        all of them), written before that step; None keeps data.ctrl through the n steps. Bit for bit the
        same as

            for i in range(n):
                data.ctrl[actuators] = ctrl[i]; step(); out[i] = data.sensordata

        but the loop runs in C (mujoco.rollout, on this thread), so stepping costs what a bare mj_step
        does. The rollout clears MuJoCo's warning counters and stops at a warning, so it is used only
        while the counters are zero; a warning raised inside it restores the state before the call and
        runs the Python loop instead (the counters then read as that loop leaves them).
        """
        m, d = self.model, self.data
        out = np.empty((n, m.nsensordata))
        if n <= 0:
            return out
        if ctrl is not None:
            ctrl = np.asarray(ctrl, dtype=float).reshape(n, -1)
        if self._warned():
            self._step_loop(ctrl, actuators, out)
            return out
        r = self._rollout_buffers()
        mujoco.mj_getState(m, d, r.saved, _SAVE_SPEC)
        mujoco.mj_getState(m, d, r.state0[0], _ROLLOUT_STATE)
        r.warmstart0[0] = d.qacc_warmstart
        if ctrl is None:
            spec, control = _ROLLOUT_ALL_INPUTS, None  # nothing written per step, nothing cleared
        else:
            spec = _ROLLOUT_INPUTS  # the inputs the rollout resets unless they are part of its controls
            if np.count_nonzero(d.qfrc_applied):
                spec |= _QFRC_APPLIED
            if np.count_nonzero(d.xfrc_applied):
                spec |= _XFRC_APPLIED
            row = r.input_row(m, spec)
            mujoco.mj_getState(m, d, row, spec)
            control = np.empty((n, len(row)))
            control[:] = row  # ctrl leads a user-input state vector (mjtState order)
            if actuators is None:
                control[:, : m.nu] = ctrl
            else:
                control[:, actuators] = ctrl
        r.rollout.rollout(
            r.models, r.datas, r.state0, control, control_spec=spec, skip_checks=True, nstep=n,
            initial_warmstart=r.warmstart0, sensordata=out,
        )  # fmt: skip
        if self._warned():  # stopped at the warning: do the whole call again the exact, slow way
            mujoco.mj_setState(m, d, r.saved, _SAVE_SPEC)
            d.warning.number[:] = 0
            self._step_loop(ctrl, actuators, out)
        return out

    def _warned(self) -> bool:
        return np.count_nonzero(self.data.warning.number) > 0  # a view of the counters (iterating is slow)

    def _step_loop(self, ctrl: np.ndarray | None, actuators: np.ndarray | None, out: np.ndarray) -> None:
        m, d = self.model, self.data
        for i in range(len(out)):
            if ctrl is not None:
                if actuators is None:
                    d.ctrl[:] = ctrl[i]
                else:
                    d.ctrl[actuators] = ctrl[i]
            mujoco.mj_step(m, d)
            out[i] = d.sensordata

    def _rollout_buffers(self) -> _RolloutBuffers:
        if self._rollout is None or self._rollout.datas[0] is not self.data:
            m = self.model
            self._rollout = _RolloutBuffers(
                rollout=mj_rollout.Rollout(nthread=0),
                models=[m],
                datas=[self.data],
                saved=np.empty(mujoco.mj_stateSize(m, _SAVE_SPEC)),
                state0=np.empty((1, mujoco.mj_stateSize(m, _ROLLOUT_STATE))),  # (nbatch, ·) for the rollout
                warmstart0=np.empty((1, m.nv)),
            )
        return self._rollout

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    @property
    def time_ns(self) -> int:
        return round(self.data.time * 1e9)

    # --- commands -------------------------------------------------------------------------------------

    def set_joint_targets(
        self, arm: str, q_ref_rad: np.ndarray, qdot_ref_rad_s: np.ndarray | None = None
    ) -> None:
        """Joint servo references; the velocity reference is fed forward through the position target,
        kp·(q_ref + kd/kp·qdot_ref − q) − kd·qdot = kp·(q_ref − q) + kd·(qdot_ref − qdot)."""
        self.data.ctrl[self.arms[arm].actuators] = self.joint_ctrl(arm, q_ref_rad, qdot_ref_rad_s)

    def joint_ctrl(
        self, arm: str | tuple[str, ...], q_ref_rad: np.ndarray, qdot_ref_rad_s: np.ndarray | None = None
    ) -> np.ndarray:
        """The joint servo controls set_joint_targets writes for these references: of one arm (..., 6),
        or of a tuple of arms (..., len(arms), 6) — rows of references give rows of controls (step_sensed)."""
        ctrl = np.asarray(q_ref_rad, dtype=float)
        if qdot_ref_rad_s is not None:
            ctrl = ctrl + self._kd_over_kp_of(arm) * np.asarray(qdot_ref_rad_s, dtype=float)
        return ctrl

    def _kd_over_kp_of(self, arm: str | tuple[str, ...]) -> np.ndarray:
        if isinstance(arm, str):
            return self._kd_over_kp[arm]
        if arm not in self._kd_over_kp_rows:
            self._kd_over_kp_rows[arm] = np.array([self._kd_over_kp[a] for a in arm])
        return self._kd_over_kp_rows[arm]

    def set_gripper(self, arm: str, opening_m: float) -> None:
        """The gripper's opening command (m); below the held object's width the difference is squeeze."""
        self.data.ctrl[self.arms[arm].grip_actuator] = opening_m

    # --- readings (copies) ---------------------------------------------------------------------------

    def world_from_base(self, arm: str) -> np.ndarray:
        return self._world_from_base[arm].copy()

    def joint_angles_rad(self, arm: str) -> np.ndarray:
        """The arm's true joint angles (rad)."""
        return self.data.qpos[self.arms[arm].qpos].copy()

    def joint_velocities_rad_s(self, arm: str) -> np.ndarray:
        return self.data.qvel[self.arms[arm].dof].copy()

    def gravity_torque_nm(self, arm: str) -> np.ndarray:
        """Torque each joint needs to hold the arm and gripper against gravity (N·m)."""
        return self.data.qfrc_gravcomp[self.arms[arm].dof].copy()

    def gripper_command_m(self, arm: str) -> float:
        return float(self.data.ctrl[self.arms[arm].grip_actuator])

    def gripper_gap_m(self, arm: str) -> float:
        """Distance between the finger pads (m)."""
        return float(self.data.qpos[self.arms[arm].finger_qpos].sum())

    def grip_force_n(self, arm: str) -> float:
        """Squeeze of the gripper's servo (N, ≥ 0 when closing on something)."""
        return float(max(0.0, -self.data.actuator_force[self.arms[arm].grip_actuator]))

    def wrench_ft(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """(force N, torque N·m) the rod exerts on the gripper, in the F/T sensor frame (gravity included)."""
        ids, s = self.arms[arm], self.data.sensordata
        return s[ids.ft_force_adr : ids.ft_force_adr + 3].copy(), s[
            ids.ft_torque_adr : ids.ft_torque_adr + 3
        ].copy()

    def world_from_tip(self, arm: str) -> np.ndarray:
        """The true gripper tip pose in the world (what a motion-capture system measures)."""
        site = self.arms[arm].tip_site
        return _pose(self.data.site_xpos[site], self.data.site_xmat[site])

    def base_from_tip(self, arm: str) -> np.ndarray:
        return np.linalg.inv(self._world_from_base[arm]) @ self.world_from_tip(arm)

    def world_from_bottle(self) -> np.ndarray:
        b = self.bottle_body
        return _pose(self.data.xpos[b], self.data.xmat[b])

    def world_cap_centre_m(self) -> np.ndarray:
        return self.data.xpos[self.cap_body].copy()

    def bottle_grasp_point_m(self) -> np.ndarray:
        """Where on the bottle's axis the right hand grasps it (the spec's grasp height), world frame."""
        pose = self.world_from_bottle()
        return pose[:3, :3] @ (0, 0, self.spec.grasp_height_m) + pose[:3, 3]

    def gaze_target_m(self, subtask: str) -> np.ndarray:
        """The point the demonstrator fixates during `subtask` (services.sim.demonstrator), without its
        perception and fixational noise: the bottle's grasp point, then the cap."""
        return self.bottle_grasp_point_m() if subtask == "GraspBottle" else self.world_cap_centre_m()

    def cap_angle_rad(self) -> float:
        """How far the cap has turned open (rad, counter-clockwise seen from above the bottle)."""
        return float(self.data.qpos[self._cap_qpos])

    def bottle_tilt_rad(self) -> float:
        """Angle between the bottle's axis and the vertical."""
        return float(np.arccos(np.clip(self.data.xmat[self.bottle_body][8], -1.0, 1.0)))

    def pad_contacts(self, arm: str, geoms: frozenset[int]) -> tuple[bool, bool]:
        """Whether each finger pad of the arm touches any of `geoms`."""
        d = self.data
        pairs = d.contact.geom[: d.ncon]
        touching = []
        for pad in self.arms[arm].pad_geoms:
            hit = False
            for g1, g2 in pairs:
                other = g2 if g1 == pad else g1 if g2 == pad else -1
                if other in geoms:
                    hit = True
                    break
            touching.append(hit)
        return touching[0], touching[1]

    def instability(self) -> str:
        """Why MuJoCo reset the simulation to its initial state since the last reset ("": it did not).
        Cheap while no warning was raised (the twin asks at every observation)."""
        if not self._warned():
            return ""
        bad = sorted(k for k, v in self.warning_counts().items() if v and k in UNSTABLE_WARNINGS)
        return f"the physics went unstable ({', '.join(bad)}: MuJoCo reset the state)" if bad else ""

    def warning_counts(self) -> dict[str, int]:
        """MuJoCo's warning counters by name (all zero in a healthy run)."""
        members = mujoco.mjtWarning.__members__.items()
        return {
            name: int(self.data.warning[int(w)].number)
            for name, w in members
            if int(w) < len(self.data.warning)
        }
