"""The wire contract in code: which protobuf message each stream carries, and checked decoding.

The messages themselves are generated from proto/m2r/v1/*.proto (`make proto`); nothing here re-states
them. Payloads are protobuf bytes; Zenoh's encoding field carries the full message name as its schema so
a receiver can tell a wrong schema from a damaged payload.
"""

from __future__ import annotations

from google.protobuf.message import DecodeError, Message

from services.common.errors import WireError

try:
    from m2r.v1 import (
        delivery_pb2,
        events_pb2,
        gaze_pb2,
        header_pb2,
        ingest_pb2,
        joints_pb2,
        models_pb2,
        robot_pb2,
        stereo_pb2,
        wrench_pb2,
    )
except ImportError as e:  # the generated modules are build outputs, not sources
    raise ImportError(f"the wire contract's Python modules are missing ({e}); run `make proto`") from e

Stream = header_pb2.Stream

# Demo stream name (the last key chunk) → message type and enum value.
STREAM_MESSAGES: dict[str, type[Message]] = {
    "joints": joints_pb2.JointState,
    "wrench": wrench_pb2.Wrench,
    "gaze": gaze_pb2.Gaze,
    "stereo": stereo_pb2.StereoFrame,
    "events": events_pb2.EpisodeEvent,
}
STREAM_ENUM: dict[str, int] = {
    "joints": Stream.STREAM_JOINTS,
    "wrench": Stream.STREAM_WRENCH,
    "gaze": Stream.STREAM_GAZE,
    "stereo": Stream.STREAM_STEREO,
    "events": Stream.STREAM_EVENTS,
}
STREAM_NAME: dict[int, str] = {v: k for k, v in STREAM_ENUM.items()}

# Every top-level message of the contract, demo streams and control messages alike.
ALL_MESSAGES: tuple[type[Message], ...] = (
    *STREAM_MESSAGES.values(),
    delivery_pb2.Ack,
    delivery_pb2.ResendRequest,
    ingest_pb2.IngestStatus,
    models_pb2.ModelAnnouncement,
    models_pb2.AliasChange,
    robot_pb2.RobotStatus,
    robot_pb2.EvaluationResult,
)


def schema_name(message_type: type[Message] | Message) -> str:
    return message_type.DESCRIPTOR.full_name


def encode(message: Message) -> bytes:
    return message.SerializeToString()


def decode(message_type: type[Message], payload: bytes, *, max_bytes: int | None = None) -> Message:
    """Parse `payload` as `message_type`; WireError (with `.reason`) for oversized or damaged bytes."""
    if max_bytes is not None and len(payload) > max_bytes:
        raise WireError(
            f"{schema_name(message_type)} payload of {len(payload)} B exceeds {max_bytes} B", "oversized"
        )
    message = message_type()
    try:
        message.ParseFromString(payload)
    except DecodeError as e:
        raise WireError(
            f"undecodable {schema_name(message_type)} payload ({len(payload)} B): {e}", "undecodable"
        ) from None
    return message
