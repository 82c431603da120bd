"""The sim rig: the scripted demonstrator in the master variant of the MuJoCo world (services/sim),
its per-arm readings assembled into the wire's two-arm messages."""

from __future__ import annotations

from collections.abc import Iterator
from itertools import count

import numpy as np

from m2r.v1 import events_pb2, gaze_pb2, joints_pb2, wrench_pb2
from services.common.pose_msg import pose_msg
from services.master.rig import CameraView, EpisodeInfo, Sample, StereoCapture
from services.master.settings import StreamRates

SUBTASK_ENUM = {
    "GraspBottle": events_pb2.Subtask.SUBTASK_GRASP_BOTTLE,
    "GraspCap": events_pb2.Subtask.SUBTASK_GRASP_CAP,
    "Rotate": events_pb2.Subtask.SUBTASK_ROTATE,
}


def camera_views(full_frame: bool = False) -> dict[str, CameraView]:
    from services.sim.camera import CROP_CENTRE_PX, EYES, FULL_HEIGHT_PX, FULL_WIDTH_PX, intrinsics

    views = {}
    for eye in EYES:
        k = intrinsics(eye, full_frame)
        centre = (FULL_WIDTH_PX / 2, FULL_HEIGHT_PX / 2) if full_frame else CROP_CENTRE_PX[eye]
        views[eye] = CameraView(
            k.fx_px, k.fy_px, k.cx_px, k.cy_px, centre, (FULL_WIDTH_PX, FULL_HEIGHT_PX), f"head_{eye}_optical"
        )
    return views


class SimEpisode:
    def __init__(self, rig, seed: int, bottle: str, views: dict[str, CameraView]) -> None:
        self._rig = rig
        self.info = EpisodeInfo(bottle=bottle, seed=seed)
        self.start_mono_ns = 0  # simulation time starts at 0 every episode
        self.task_success = False
        self.outcome = None
        self._views = views

    def __iter__(self) -> Iterator[Sample]:
        from services.sim import samples as sim

        joints: dict[str, sim.JointSample] = {}
        wrench: dict[str, sim.WrenchSample] = {}
        for s in self._rig.episode(self.info.seed):
            if isinstance(s, sim.JointSample):
                joints[s.arm] = s
            elif isinstance(s, sim.TruthSample):  # comes right after both arms' encoders
                yield Sample("joints", s.stamp_ns, None, self._joint_state(joints, s))
                joints = {}
            elif isinstance(s, sim.WrenchSample):
                wrench[s.arm] = s
                if len(wrench) == 2:
                    yield Sample("wrench", s.stamp_ns, None, self._wrench(wrench))
                    wrench = {}
            elif isinstance(s, sim.GazeSample):
                g = gaze_pb2.Gaze(valid=True, confidence=1.0)
                g.left_px.x_px, g.left_px.y_px = (float(v) for v in s.left_px)
                g.right_px.x_px, g.right_px.y_px = (float(v) for v in s.right_px)
                yield Sample("gaze", s.stamp_ns, None, g)
            elif isinstance(s, sim.StereoSample):
                capture = StereoCapture(s.left_rgb, s.right_rgb, self._views["left"], self._views["right"])
                yield Sample("stereo", s.stamp_ns, None, capture)
            elif isinstance(s, sim.PedalEvent):
                if s.kind == "start":  # the pedal press that begins a subtask is its boundary
                    boundary = events_pb2.SubtaskBoundary(subtask=SUBTASK_ENUM[s.subtask])
                    yield Sample("events", s.stamp_ns, None, events_pb2.EpisodeEvent(subtask=boundary))
            elif isinstance(s, sim.EpisodeEnd):
                self.outcome = s.outcome
                self.task_success = all(s.outcome.cumulative().values())

    @staticmethod
    def _joint_state(joints, truth) -> joints_pb2.JointState:
        m = joints_pb2.JointState()
        for arm_name, j in joints.items():
            arm = getattr(m, arm_name)
            arm.encoder_rad.extend(float(v) for v in j.q_rad)
            arm.gripper_m = float(j.gripper_m)
            pose_msg(truth.base_from_tip_mocap[arm_name], arm.mocap_tip)
        t = m.sim_truth
        t.active_arm, t.local_action = truth.active_arm, bool(truth.local)
        t.cap_angle_rad, t.bottle_tilt_rad = float(truth.cap_angle_rad), float(truth.bottle_tilt_rad)
        return m

    @staticmethod
    def _wrench(wrench) -> wrench_pb2.Wrench:
        m = wrench_pb2.Wrench()
        for arm_name, w in wrench.items():
            arm = getattr(m, arm_name)
            arm.force_n.x, arm.force_n.y, arm.force_n.z = (float(v) for v in np.asarray(w.force_n))
            arm.torque_nm.x, arm.torque_nm.y, arm.torque_nm.z = (float(v) for v in np.asarray(w.torque_nm))
        return m


class SimRig:
    """Episodes with seeds first_seed, first_seed + 1, ... for as long as the agent asks."""

    name = "sim"

    def __init__(
        self, bottle: str = "A", first_seed: int = 0, rates: StreamRates | None = None, demo=None
    ) -> None:
        self.bottle = bottle
        self.first_seed = first_seed
        self.rates = rates or StreamRates()
        self.demo = demo  # a services.sim.demonstrator.DemoConfig, or None: its defaults
        self._rig = None

    @property
    def rates_hz(self) -> dict[str, float]:
        return self.rates.as_dict()

    def connect(self) -> None:
        from services.sim.rig import RigConfig
        from services.sim.rig import SimRig as World

        r = self.rates
        demo = {} if self.demo is None else {"demo": self.demo}
        rates = {"encoder_hz": r.joints, "ft_hz": r.wrench, "gaze_hz": r.gaze, "stereo_hz": r.stereo}
        config = RigConfig(bottle=self.bottle, **rates, **demo)
        self._rig = World(config)

    def episodes(self) -> Iterator[SimEpisode]:
        views = camera_views()
        for seed in count(self.first_seed):
            yield SimEpisode(self._rig, seed, self.bottle, views)

    def disconnect(self) -> None:
        if self._rig is not None:
            self._rig.close()
            self._rig = None
