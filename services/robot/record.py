"""Rollouts as data: one MCAP shard per trial in the demonstrations' schemas, and one rerun recording.

A rollout is written as if the robot were a station: the same m2r.v1 messages with their headers
(station = the trial's name, one episode uid per trial, seq per stream from 0, capture time = the
twin's simulated time, wall time = the evaluation's start + simulated time), through the ingest's
ShardWriter (services.ingest.shard_writer: the same channels, foxglove images, zstd except JPEG), so
`m2r shards`, Foxglove and trainer.dataset read rollouts like demonstrations:

    joints  per control step: the robot's joints, the gripper command, FK = "calibrated" tip (the robot
            needs no calibration), the true tip as mocap_tip, sim_truth (acting arm, local = the local net
            acted, cap angle, bottle tilt)
    wrench  every F/T row (500 Hz) read since the previous step
    gaze    the gaze MDN's prediction, in global-view pixels
    stereo  the two 256² views the policy saw, JPEG q90
    events  start (task, bottle, rig "twin", seed), the subtask boundaries, end (counts, success)

The rerun recording (`rollouts.rrd`) is the dashboard's view of the same messages (services.dashboard
Recorder: one tab per trial): stereo with the predicted gaze, F/T, joints, 3-D arms, events.
"""

from __future__ import annotations

import logging
import time
import uuid
from pathlib import Path

import numpy as np

from m2r.v1 import events_pb2, gaze_pb2, joints_pb2, wrench_pb2
from services.common import wire
from services.common.keys import FleetKeys
from services.common.pose_msg import pose_msg
from services.kinematics.state import tip_from_state7
from services.robot.robot import ARMS
from services.robot.runtime import StepRecord
from services.robot.transitions import SUBTASK_ENUM, Transition

log = logging.getLogger("m2r.robot.record")

SHARD_CHUNK_BYTES = 1 << 20
RRD_NAME = "rollouts.rrd"
WRENCH_PERIOD_NS = 2_000_000  # the twin's F/T rows: one per 500 Hz physics step
KEYS = FleetKeys("eval")


class RolloutWriter:
    """Writes the trials of one evaluation under `out_dir` (shards/<station>/<uid>.mcap, rollouts.rrd)."""

    def __init__(self, out_dir: Path, *, policy_version: str, bottle: str) -> None:
        import rerun as rr

        from services.dashboard.recorder import Recorder
        from services.dashboard.settings import DashboardSettings

        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.policy_version = policy_version
        self.bottle = bottle
        self.rec = rr.RecordingStream("m2r-eval", recording_id=f"eval-{uuid.uuid4().hex[:8]}")
        self.rec.save(str(self.out_dir / RRD_NAME))
        self.recorder = Recorder(self.rec, DashboardSettings(wrench_every=5), KEYS)
        self.shards: list[Path] = []
        self.open_trial: TrialWriter | None = None  # started, not finished (a trial that raised)

    def trial(self, index: int, seed: int, robot) -> TrialWriter:
        self.open_trial = TrialWriter(self, f"trial-{index:03d}", seed, robot)
        return self.open_trial

    def close(self) -> None:
        """Flush the recording; an unfinished trial's shard is closed as it stands (left `.partial`)."""
        trial, self.open_trial = self.open_trial, None
        if trial is not None:
            try:  # its file and pending chunks, else kept by the I/O threads
                trial.writer.close()
            except Exception as e:  # cleanup after a failure: that failure is the news, not this one
                log.warning("%s: closing the unfinished shard failed: %s", trial.station, e)
        self.recorder.flush()
        self.rec.flush()
        self.rec.disconnect()


class TrialWriter:
    """One trial: `step(record)` per control step, `transition(t)` at each boundary, `finish(success)`."""

    def __init__(self, parent: RolloutWriter, station: str, seed: int, robot) -> None:
        from services.ingest.shard_writer import ShardWriter, partial_path

        self.parent = parent
        self.station = station
        self.seed = seed
        self.robot = robot
        self.uid = uuid.uuid4().hex
        self.wall0_ns = time.time_ns()
        shards_dir = parent.out_dir / "shards"
        self.writer = ShardWriter(partial_path(shards_dir, station, self.uid), chunk_bytes=SHARD_CHUNK_BYTES)
        self.final = shards_dir / station / f"{self.uid}.mcap"
        self.seq = dict.fromkeys(wire.STREAM_MESSAGES, 0)
        self.last_wrench_ns = -1
        self._views = None
        self._event(
            robot.now_ns(),
            events_pb2.EpisodeEvent(
                start=events_pb2.EpisodeStart(task="bottle-cap", bottle=parent.bottle, rig="twin", seed=seed)
            ),
        )
        self._event(
            robot.now_ns(),
            events_pb2.EpisodeEvent(subtask=events_pb2.SubtaskBoundary(subtask=SUBTASK_ENUM["GraspBottle"])),
        )

    def _put(self, stream: str, mono_ns: int, message) -> None:
        h = message.header
        h.station, h.episode_uid, h.stream = self.station, self.uid, wire.STREAM_ENUM[stream]
        h.seq = self.seq[stream]
        h.capture_mono_ns, h.capture_wall_ns = mono_ns, self.wall0_ns + mono_ns
        self.seq[stream] += 1
        payload = wire.encode(message)
        self.writer.write(stream, payload, message, h.seq, h.capture_wall_ns)
        encoding = f"application/protobuf;{wire.schema_name(message)}"
        self.parent.recorder.add(KEYS.master_stream(self.station, stream), payload, encoding)

    def _event(self, mono_ns: int, event: events_pb2.EpisodeEvent) -> None:
        self._put("events", mono_ns, event)

    def step(self, record: StepRecord) -> None:
        obs = record.observation
        now = obs.stamp_ns
        world = getattr(self.robot, "world", None)
        joints = joints_pb2.JointState()
        for arm in ARMS:
            a = getattr(joints, arm)
            a.encoder_rad.extend(float(v) for v in obs.q_rad[arm])
            a.gripper_m = float(obs.state7[arm][6])
            pose_msg(tip_from_state7(obs.state7[arm])[0], a.fk_tip)
            a.calibrated_tip.CopyFrom(a.fk_tip)
            if world is not None:
                pose_msg(world.base_from_tip(arm), a.mocap_tip)
        if world is not None:
            t = joints.sim_truth
            t.active_arm = "right" if record.subtask == "GraspBottle" else "left"
            t.local_action = record.route == "local"
            t.cap_angle_rad, t.bottle_tilt_rad = world.cap_angle_rad(), world.bottle_tilt_rad()
        self._put("joints", now, joints)
        self._wrench(obs)
        if record.gaze is not None:
            size = obs.views["left"].shape[1]
            px = (np.asarray(record.gaze) + 1.0) * (size / 2.0)  # trainer.batch's normalised → px
            g = gaze_pb2.Gaze(valid=True, confidence=1.0)
            g.left_px.x_px, g.left_px.y_px = (float(v) for v in px[0])
            g.right_px.x_px, g.right_px.y_px = (float(v) for v in px[1])
            self._put("gaze", now, g)
        self._stereo(obs)

    def _wrench(self, obs) -> None:
        rows, last = obs.wrench, obs.wrench_stamp_ns
        new = len(rows) if self.last_wrench_ns < 0 else (last - self.last_wrench_ns) // WRENCH_PERIOD_NS
        new = int(min(len(rows), max(0, new)))
        for i, row in enumerate(rows[len(rows) - new :]):
            m = wrench_pb2.Wrench()
            for k, arm in enumerate(ARMS):
                w = getattr(m, arm)
                w.force_n.x, w.force_n.y, w.force_n.z = (float(v) for v in row[6 * k : 6 * k + 3])
                w.torque_nm.x, w.torque_nm.y, w.torque_nm.z = (float(v) for v in row[6 * k + 3 : 6 * k + 6])
            self._put("wrench", last - (new - 1 - i) * WRENCH_PERIOD_NS, m)
        self.last_wrench_ns = last

    def _stereo(self, obs) -> None:
        from services.master.encode import stereo_frame
        from services.master.rig import StereoCapture
        from services.master.rigs.sim import camera_views

        if self._views is None:
            self._views = camera_views()
        capture = StereoCapture(
            obs.views["left"], obs.views["right"], self._views["left"], self._views["right"]
        )
        self._put("stereo", obs.views_stamp_ns, stereo_frame(capture))

    def transition(self, t: Transition) -> None:
        if t.next in SUBTASK_ENUM:
            boundary = events_pb2.SubtaskBoundary(subtask=SUBTASK_ENUM[t.next])
            self._event(self.robot.now_ns(), events_pb2.EpisodeEvent(subtask=boundary))

    def finish(self, success: bool) -> Path:
        now = self.robot.now_ns()
        end = events_pb2.EpisodeEnd(task_success=success)
        for stream, n in self.seq.items():
            count = n + 1 if stream == "events" else n
            end.streams.append(
                events_pb2.StreamCount(
                    stream=wire.STREAM_ENUM[stream], last_seq=max(0, count - 1), count=count
                )
            )
        self._event(now, events_pb2.EpisodeEvent(end=end))
        metadata = {
            "episode_uid": self.uid,
            "station": self.station,
            "task": "bottle-cap",
            "bottle": self.parent.bottle,
            "rig": "twin",
            "seed": str(self.seed),
            "policy_version": self.parent.policy_version,
            "task_success": str(bool(success)).lower(),
        }
        committed = self.writer.finish(metadata, self.final)
        self.parent.shards.append(committed.path)
        if self.parent.open_trial is self:
            self.parent.open_trial = None
        self.parent.recorder.flush()
        return committed.path
