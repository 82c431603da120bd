"""One episode's numbering and stamping: contiguous seqs from 0, headers filled, FK added, end extent."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import simplejpeg

from m2r.v1 import events_pb2, joints_pb2, stereo_pb2
from services.calibration.artifact import ArmCalibration, Calibration
from services.common import wire
from services.common.pose_msg import matrix_from_pose_msg
from services.kinematics.fk import fk_tip
from services.master.recorder import EpisodeRecorder
from services.master.spool import Spool
from tests.master.synthetic_rig import SyntheticRig


def record(tmp_path: Path, calibration=None) -> tuple[list[tuple[str, bytes]], EpisodeRecorder, bytes]:
    published: list[tuple[str, bytes]] = []
    spool = Spool(tmp_path, 1 << 26)
    recorder = EpisodeRecorder("st-1", spool, lambda s, p: published.append((s, p)), calibration)
    rig = SyntheticRig(episodes=1, duration_s=0.5)
    episode = next(iter(rig.episodes()))
    recorder.start(episode.info, rig.name, rig.rates_hz, episode.start_mono_ns)
    for sample in episode:
        recorder.record(sample)
    end = recorder.end(episode.start_mono_ns + 10**9, task_success=True)
    return published, recorder, end


def test_every_stream_is_numbered_from_zero_without_gaps(tmp_path: Path) -> None:
    published, recorder, end = record(tmp_path)
    seqs: dict[str, list[int]] = {}
    for stream, payload in published:
        message = wire.decode(wire.STREAM_MESSAGES[stream], payload)
        assert message.header.station == "st-1"
        assert message.header.episode_uid == recorder.episode_uid
        assert wire.STREAM_NAME[message.header.stream] == stream
        assert message.header.capture_wall_ns > 0
        seqs.setdefault(stream, []).append(message.header.seq)
    for stream, got in seqs.items():
        assert got == list(range(len(got))), stream
    assert len(seqs["wrench"]) == 250 and len(seqs["stereo"]) == 5
    event = events_pb2.EpisodeEvent.FromString(end)
    extent = {wire.STREAM_NAME[c.stream]: c for c in event.end.streams}
    for stream, got in seqs.items():
        assert extent[stream].count == len(got) and extent[stream].last_seq == got[-1]
    assert published[0][0] == "events" and published[-1] == ("events", end)
    # What was published is exactly what was spooled, byte for byte.
    spooled = recorder.spool.read(recorder.episode_uid, "wrench", list(range(250)))
    assert spooled == [p for s, p in published if s == "wrench"]


def test_joints_carry_fk_and_stereo_real_jpeg(tmp_path: Path) -> None:
    published, _, _ = record(tmp_path)
    joints = joints_pb2.JointState.FromString(next(p for s, p in published if s == "joints"))
    expected = fk_tip(np.array(joints.left.encoder_rad))
    np.testing.assert_allclose(matrix_from_pose_msg(joints.left.fk_tip), expected, atol=1e-9)
    assert joints.left.calibrated_tip == joints.left.fk_tip and joints.left.calibration_version == ""
    frame = stereo_pb2.StereoFrame.FromString(next(p for s, p in published if s == "stereo"))
    assert simplejpeg.decode_jpeg(frame.left.jpeg).shape == (32, 32, 3)
    assert frame.left.crop_centre_px.x_px == 678.0 and frame.left.intrinsics.fx_px == 300.0


def test_a_configured_calibration_is_applied_and_its_version_recorded(tmp_path: Path) -> None:
    a_p = np.eye(4)
    a_p[2, 3] = 0.015  # the kinematic gap is mostly z
    cal = Calibration(
        "cal-7", {"left": ArmCalibration(a_p, np.eye(3)), "right": ArmCalibration(np.eye(4), np.eye(3))}
    )
    published, _, _ = record(tmp_path, cal)
    joints = joints_pb2.JointState.FromString(next(p for s, p in published if s == "joints"))
    fk = matrix_from_pose_msg(joints.left.fk_tip)
    calibrated = matrix_from_pose_msg(joints.left.calibrated_tip)
    np.testing.assert_allclose(calibrated[:3, 3] - fk[:3, 3], [0, 0, 0.015], atol=1e-9)
    assert joints.left.calibration_version == "cal-7"


def test_what_is_published_is_in_the_spool_file_first_and_the_close_is_fsynced(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    spool = Spool(tmp_path, 1 << 26)
    on_disk_before_publish: list[bool] = []
    synced_before_close: list[bool] = []

    def publish(stream: str, payload: bytes) -> None:
        # A file object of our own sees only what reached the OS: what a kill -9 would leave.
        log = (tmp_path / recorder.episode_uid / f"{stream}.log").read_bytes()
        on_disk_before_publish.append(log.endswith(payload))
        if recorder.closed:
            synced_before_close.append(str(tmp_path / recorder.episode_uid / "events.log") in synced)

    recorder = EpisodeRecorder("st-1", spool, publish)
    rig = SyntheticRig(episodes=1, duration_s=0.2)
    episode = next(iter(rig.episodes()))
    recorder.start(episode.info, rig.name, rig.rates_hz, episode.start_mono_ns)
    for sample in episode:
        recorder.record(sample)
    assert not synced  # no fsync per message: only at the episode's close
    recorder.abort(episode.start_mono_ns + 10**9, "test")
    assert len(on_disk_before_publish) > 100 and all(on_disk_before_publish)
    assert synced_before_close == [True]
    assert str(tmp_path / recorder.episode_uid / "wrench.log") in synced
