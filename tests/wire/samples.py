"""One fully populated instance of every message of the contract, for round-trip tests."""

from __future__ import annotations

from m2r.v1 import (
    delivery_pb2,
    events_pb2,
    gaze_pb2,
    geometry_pb2,
    header_pb2,
    ingest_pb2,
    joints_pb2,
    models_pb2,
    robot_pb2,
    stereo_pb2,
    wrench_pb2,
)

S = header_pb2.Stream


def header(stream: int, seq: int = 7) -> header_pb2.Header:
    return header_pb2.Header(
        station="station-1",
        episode_uid="0f" * 16,
        stream=stream,
        seq=seq,
        capture_mono_ns=123_456_789_012,
        capture_wall_ns=1_797_000_000_000_000_000,
    )


def pose(x: float) -> geometry_pb2.Pose:
    return geometry_pb2.Pose(
        position_m=geometry_pb2.Vector3(x=x, y=-0.2, z=0.3), qx=0.0, qy=1.0, qz=0.0, qw=0.0
    )


def arm(offset: float) -> joints_pb2.ArmJoints:
    return joints_pb2.ArmJoints(
        encoder_rad=[offset + i * 0.1 for i in range(6)],
        gripper_m=0.042,
        fk_tip=pose(0.5),
        calibrated_tip=pose(0.51),
        calibration_version="cal-0001",
        mocap_tip=pose(0.505),
    )


def arm_wrench(sign: float) -> wrench_pb2.ArmWrench:
    return wrench_pb2.ArmWrench(
        force_n=geometry_pb2.Vector3(x=sign * 1.5, y=2.5, z=-9.8),
        torque_nm=geometry_pb2.Vector3(x=0.01, y=sign * 0.02, z=0.3),
    )


def camera(jpeg: bytes, cx: float) -> stereo_pb2.CameraImage:
    return stereo_pb2.CameraImage(
        jpeg=jpeg,
        width_px=256,
        height_px=256,
        crop_centre_px=geometry_pb2.PixelPoint(x_px=cx, y_px=428.0),
        sensor_width_px=1280,
        sensor_height_px=720,
        intrinsics=stereo_pb2.Intrinsics(fx_px=700.0, fy_px=700.0, cx_px=128.0, cy_px=128.0),
        frame_id="head_left_optical",
    )


def all_messages(jpeg: bytes = b"\xff\xd8fake-jpeg\xff\xd9") -> dict[str, object]:
    """Message name → one populated instance; the events stream appears once per kind of event."""
    end = events_pb2.EpisodeEnd(
        streams=[
            events_pb2.StreamCount(stream=s, last_seq=9, count=10) for s in (S.STREAM_JOINTS, S.STREAM_EVENTS)
        ],
        task_success=True,
    )
    rates = [events_pb2.StreamRate(stream=S.STREAM_WRENCH, rate_hz=500.0)]
    return {
        "JointState": joints_pb2.JointState(
            header=header(S.STREAM_JOINTS),
            left=arm(0.0),
            right=arm(1.0),
            sim_truth=joints_pb2.SimTruth(active_arm="left", local_action=True, cap_angle_rad=0.5),
        ),
        "Wrench": wrench_pb2.Wrench(header=header(S.STREAM_WRENCH), left=arm_wrench(1), right=arm_wrench(-1)),
        "Gaze": gaze_pb2.Gaze(
            header=header(S.STREAM_GAZE),
            left_px=geometry_pb2.PixelPoint(x_px=120.5, y_px=99.25),
            right_px=geometry_pb2.PixelPoint(x_px=101.0, y_px=99.0),
            valid=True,
            confidence=0.875,
        ),
        "StereoFrame": stereo_pb2.StereoFrame(
            header=header(S.STREAM_STEREO), left=camera(jpeg, 678.0), right=camera(jpeg[::-1], 756.0)
        ),
        "EpisodeEvent.start": events_pb2.EpisodeEvent(
            header=header(S.STREAM_EVENTS, 0),
            start=events_pb2.EpisodeStart(
                task="bottle-cap", bottle="A", rig="sim", calibration_version="cal-0001", rates=rates, seed=3
            ),
        ),
        "EpisodeEvent.subtask": events_pb2.EpisodeEvent(
            header=header(S.STREAM_EVENTS, 1),
            subtask=events_pb2.SubtaskBoundary(subtask=events_pb2.Subtask.SUBTASK_GRASP_CAP),
        ),
        "EpisodeEvent.end": events_pb2.EpisodeEvent(header=header(S.STREAM_EVENTS, 9), end=end),
        "EpisodeEvent.abort": events_pb2.EpisodeEvent(
            header=header(S.STREAM_EVENTS, 2), abort=events_pb2.EpisodeAbort(reason="operator pressed abort")
        ),
        "Ack": delivery_pb2.Ack(
            station="station-1",
            episode_uid="0f" * 16,
            status=delivery_pb2.EpisodeStatus.EPISODE_STATUS_COMMITTED,
            shard_sha256="ab" * 32,
            ack_wall_ns=1_797_000_000_500_000_000,
        ),
        "ResendRequest": delivery_pb2.ResendRequest(
            station="station-1",
            episode_uid="0f" * 16,
            stream=S.STREAM_WRENCH,
            ranges=[delivery_pb2.SeqRange(first=3, last=5), delivery_pb2.SeqRange(first=9, last=9)],
        ),
        "IngestStatus": ingest_pb2.IngestStatus(
            ingest_id="ingest-1",
            stamp_wall_ns=1_797_000_000_600_000_000,
            stations=[
                ingest_pb2.StationCounters(station="station-1", episodes_committed=3, messages_written=9000)
            ],
            rejected={"oversized": 1, "undecodable": 2},
            bytes_written=123456,
        ),
        "ModelAnnouncement": models_pb2.ModelAnnouncement(
            policy="bottle-cap",
            version="v0003",
            created_wall_ns=1_797_000_001_000_000_000,
            files=[models_pb2.ModelFile(path="gaze.safetensors", sha256="cd" * 32, size_bytes=1234)],
            metrics={"val_loss/GraspCap": 0.125},
            provenance=models_pb2.Provenance(
                shards=[models_pb2.ShardRef(episode_uid="0f" * 16, station="station-1", sha256="ab" * 32)],
                calibration_version="cal-0001",
                code_version="0.1.0",
                parent_version="v0002",
                profile="cpu",
            ),
            manifest_sha256="ef" * 32,
            signature=b"\x01" * 64,
            signer_key_id="trainer-1",
        ),
        "AliasChange": models_pb2.AliasChange(
            policy="bottle-cap",
            alias="promoted",
            version="v0003",
            previous="v0002",
            changed_wall_ns=1_797_000_001_500_000_000,
            action="promote",
        ),
        "RobotStatus": robot_pb2.RobotStatus(
            robot_id="twin-1",
            stamp_wall_ns=1_797_000_002_000_000_000,
            policy_version="v0003",
            subtask=events_pb2.Subtask.SUBTASK_ROTATE,
            episode=4,
            mode=robot_pb2.RobotMode.ROBOT_MODE_HOLDING,
            hold_reason="stale observation",
            counters={"steps": 100},
            interventions={"clamp_position": 2},
            inference_p50_ms=12.5,
            inference_p99_ms=30.0,
        ),
        "EvaluationResult": robot_pb2.EvaluationResult(
            policy_version="v0003",
            bottle="A",
            ablation="no-force",
            seed=0,
            trials=50,
            subtasks=[
                robot_pb2.SubtaskResult(
                    subtask=events_pb2.Subtask.SUBTASK_GRASP_BOTTLE, successes=49, trials=50
                )
            ],
            cumulative_success=0.8,
            ci95_low=0.67,
            ci95_high=0.89,
            failure_reasons={"cap slipped": 3},
            inference_p50_ms=12.5,
            inference_p99_ms=30.0,
        ),
    }
