"""Pure checks of one sample, in the order the ingest applies them; each failure is a `WireError`.

    key → station, stream     unknown_stream, unknown_station
    payload size              oversized
    Zenoh encoding schema     wrong_schema
    protobuf decoding         undecodable (data streams: the header and the top-level framing, see below)
    header vs key             header_mismatch
    capture wall clock        future_timestamp

`seq_backwards` needs the episode's state and is raised by services/ingest/episode.py. Nothing here
touches Zenoh, the disk or a clock: `now_wall_ns` is an argument, so every rule is unit-testable.

Decoding: the ingest stores the received bytes and needs, of a data stream's message (joints, wrench,
gaze: 98 % of the traffic), only its Header. Those are parsed as an `Envelope` (`header = 1` and nothing
else): protobuf parses the header and skips every other top-level field, which still checks their framing
(a truncated or garbled top-level field is `undecodable`), but not the contents of nested messages the
ingest never reads. Stereo frames (their JPEGs feed the Foxglove channels) and events (start, subtask,
end) are decoded fully. The service's hot path (Ingestor.handle_samples) applies the same rules with
per-key caches and falls back to `validate_live` for anything it does not accept outright.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError, Message

from m2r.v1 import header_pb2
from services.common import wire
from services.common.errors import WireError
from services.common.keys import ROOT, STREAMS, KeySpaceError, check_name

# Every reason a sample can be rejected for, as documented in docs/delivery.md (the counter names).
REASONS: tuple[str, ...] = (
    "unknown_stream",
    "unknown_station",
    "oversized",
    "undecodable",
    "wrong_schema",
    "header_mismatch",
    "future_timestamp",
    "seq_backwards",
)

PROTOBUF_MIME = "application/protobuf"
# Streams whose messages the ingest reads only the header of (see the module docstring).
HEADER_ONLY_STREAMS: frozenset[str] = frozenset({"joints", "wrench", "gaze"})


def _envelope_class() -> type[Message]:
    """`message Envelope { m2r.v1.Header header = 1; }`, built in a private descriptor pool."""
    pool = descriptor_pool.DescriptorPool()
    header_file = descriptor_pb2.FileDescriptorProto()
    header_pb2.DESCRIPTOR.CopyToProto(header_file)
    pool.Add(header_file)
    envelope = descriptor_pb2.FileDescriptorProto(
        name="m2r/ingest/envelope.proto",
        package="m2r.ingest",
        syntax="proto3",
        dependency=[header_file.name],
    )
    envelope.message_type.add(name="Envelope").field.add(
        name="header",
        number=1,
        type=descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE,
        label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL,
        type_name=".m2r.v1.Header",
    )
    pool.Add(envelope)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("m2r.ingest.Envelope"))


Envelope = _envelope_class()


@dataclass(frozen=True)
class Limits:
    """What validation needs from the settings."""

    max_payload_bytes: int
    future_tolerance_ns: int
    stations: frozenset[str] = frozenset()  # empty: any valid station name


@dataclass(frozen=True)
class Accepted:
    """A sample that passed every stateless check: its identity, stamps, decoded message and raw bytes.

    `message` is what decode_for_ingest returns: the stream's message, or for HEADER_ONLY_STREAMS an
    Envelope holding just its header."""

    station: str
    stream: str
    episode_uid: str
    seq: int
    capture_wall_ns: int
    capture_mono_ns: int
    message: Message
    payload: bytes  # exactly the received bytes; this is what the shard stores


def parse_stream_key(key: str, fleet: str, stations: Collection[str] = ()) -> tuple[str, str]:
    """(station, stream) of `m2r/<fleet>/master/<station>/<stream>`, or unknown_stream / unknown_station."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[1] != fleet or parts[2] != "master":
        raise WireError(f"key {key!r} is not a demo stream of fleet {fleet!r}", "unknown_stream")
    station, stream = parts[3], parts[4]
    if stream not in STREAMS:
        raise WireError(
            f"key {key!r}: unknown stream {stream!r} (expected one of {', '.join(STREAMS)})", "unknown_stream"
        )
    try:
        check_name("station", station)
    except KeySpaceError as e:
        raise WireError(f"key {key!r}: {e}", "unknown_station") from None
    if stations and station not in stations:
        raise WireError(f"key {key!r}: station {station!r} is not in [ingest] stations", "unknown_station")
    return station, stream


def check_size(stream: str, payload: bytes, max_bytes: int) -> None:
    if len(payload) > max_bytes:
        raise WireError(
            f"{stream} payload of {len(payload)} B exceeds the limit of {max_bytes} B", "oversized"
        )


def check_encoding(stream: str, encoding: str, *, require_schema: bool = True) -> None:
    """The Zenoh encoding must be `application/protobuf;<the stream's message>`.

    With require_schema=False (resend replies, whose encoding the protocol does not fix) an encoding
    without a schema passes, but a schema naming another message still fails.
    """
    expected = wire.schema_name(wire.STREAM_MESSAGES[stream])
    mime, _, schema = encoding.partition(";")
    if not schema and not require_schema:
        return
    if mime != PROTOBUF_MIME or schema != expected:
        raise WireError(
            f"{stream} sample encoded as {encoding!r}, expected '{PROTOBUF_MIME};{expected}'", "wrong_schema"
        )


def decode_payload(stream: str, payload: bytes) -> Message:
    """The whole message of `stream` (undecodable if it does not parse)."""
    return wire.decode(wire.STREAM_MESSAGES[stream], payload)


def decode_for_ingest(stream: str, payload: bytes) -> Message:
    """As much of the message as the ingest reads: an Envelope for HEADER_ONLY_STREAMS, else all of it."""
    if stream not in HEADER_ONLY_STREAMS:
        return decode_payload(stream, payload)
    try:
        return Envelope.FromString(payload)
    except DecodeError as e:
        raise WireError(
            f"undecodable {wire.schema_name(wire.STREAM_MESSAGES[stream])} payload ({len(payload)} B): {e}",
            "undecodable",
        ) from None


def check_header(message: Message, station: str, stream: str, episode_uid: str | None = None) -> None:
    """The header must exist, name the key's station and stream, and carry a usable episode uid and stamp.

    `episode_uid`, when given (resend replies), must match too.
    """
    if not message.HasField("header"):
        raise WireError(f"{stream} message from {station!r} has no header", "header_mismatch")
    h = message.header
    if h.station != station:
        raise WireError(
            f"{stream} message on station {station!r}'s key says station {h.station!r}", "header_mismatch"
        )
    if wire.STREAM_NAME.get(h.stream) != stream:
        raise WireError(
            f"message on {station!r}'s {stream} key says stream {wire.Stream.Name(h.stream)}"
            if h.stream in wire.Stream.values()
            else f"message on {station!r}'s {stream} key has stream value {h.stream}",
            "header_mismatch",
        )
    try:
        check_name("episode", h.episode_uid)
    except KeySpaceError as e:
        raise WireError(f"{stream} message from {station!r}: {e}", "header_mismatch") from None
    if episode_uid is not None and h.episode_uid != episode_uid:
        raise WireError(
            f"{stream} reply for episode {episode_uid} carries episode {h.episode_uid}", "header_mismatch"
        )
    if h.capture_wall_ns <= 0:
        raise WireError(
            f"{stream} message from {station!r} seq {h.seq} has capture_wall_ns {h.capture_wall_ns} <= 0",
            "header_mismatch",
        )


def check_capture_time(message: Message, now_wall_ns: int, tolerance_ns: int) -> None:
    h = message.header
    ahead_ns = h.capture_wall_ns - now_wall_ns
    if ahead_ns > tolerance_ns:
        raise WireError(
            f"{wire.STREAM_NAME[h.stream]} message from {h.station!r} seq {h.seq} is stamped "
            f"{ahead_ns / 1e9:.3f} s in the future (tolerance {tolerance_ns / 1e9:.3f} s)",
            "future_timestamp",
        )


def _accepted(station: str, stream: str, message: Message, payload: bytes) -> Accepted:
    h = message.header
    return Accepted(
        station=station,
        stream=stream,
        episode_uid=h.episode_uid,
        seq=h.seq,
        capture_wall_ns=h.capture_wall_ns,
        capture_mono_ns=h.capture_mono_ns,
        message=message,
        payload=payload,
    )


def validate_live(
    key: str, encoding: str, payload: bytes, now_wall_ns: int, fleet: str, limits: Limits
) -> Accepted:
    """Every stateless check of a sample received on a demo-stream key."""
    station, stream = parse_stream_key(key, fleet, limits.stations)
    check_size(stream, payload, limits.max_payload_bytes)
    check_encoding(stream, encoding, require_schema=True)
    message = decode_for_ingest(stream, payload)
    check_header(message, station, stream)
    check_capture_time(message, now_wall_ns, limits.future_tolerance_ns)
    return _accepted(station, stream, message, payload)


def validate_reply(
    station: str,
    stream: str,
    episode_uid: str,
    encoding: str,
    payload: bytes,
    now_wall_ns: int,
    limits: Limits,
) -> Accepted:
    """The same checks for a reply to a resend query, whose station, stream and episode we asked for."""
    check_size(stream, payload, limits.max_payload_bytes)
    check_encoding(stream, encoding, require_schema=False)
    message = decode_for_ingest(stream, payload)
    check_header(message, station, stream, episode_uid)
    check_capture_time(message, now_wall_ns, limits.future_tolerance_ns)
    return _accepted(station, stream, message, payload)


def validate_stored(station: str, stream: str, episode_uid: str, payload: bytes) -> Accepted:
    """Checks for a message read back from our own partial shard (no size or clock rule: it was accepted)."""
    message = decode_for_ingest(stream, payload)
    check_header(message, station, stream, episode_uid)
    return _accepted(station, stream, message, payload)
