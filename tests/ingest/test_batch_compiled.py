"""The compiled batch loop's wire reader, held to upb.

The reader may leave a message to upb (the reference path) whenever it likes; what it must never do is
take a message upb would reject, or read a header field differently. These tests check exactly that,
on well-formed messages written oddly and on random damage to real ones.
"""

from __future__ import annotations

import random
import time

import pytest
from google.protobuf.message import DecodeError
from hypothesis import given, settings
from hypothesis import strategies as st

from m2r.v1 import header_pb2
from services.common import wire
from services.ingest import batch_compiled
from services.ingest.validate import Envelope
from tests.ingest.fake_master import stream_message, varint


def _header(**fields) -> header_pb2.Header:
    base = dict(
        station="st-1", episode_uid="ab" * 16, stream=wire.STREAM_ENUM["wrench"], seq=7, capture_mono_ns=11,
        capture_wall_ns=time.time_ns(),
    )  # fmt: skip
    return header_pb2.Header(**{**base, **fields})


def _upb(payload: bytes):
    """What the reference path reads of a payload: the header's fields, or None where upb rejects it."""
    try:
        h = Envelope.FromString(payload).header
    except DecodeError:
        return None
    return (h.station, h.episode_uid, h.stream, h.seq, h.capture_mono_ns, h.capture_wall_ns)


def _check(payload: bytes) -> bool:
    """The reader never takes what upb rejects, nor reads it otherwise; True if it took the payload."""
    got = batch_compiled.read_header(payload)
    if got is None:
        return False
    station, uid, stream, *rest = got
    try:  # the loop compares the station's bytes with a str's and decodes the uid strictly
        station, uid = station.decode(), uid.decode()
    except UnicodeDecodeError:
        return False
    want = _upb(payload)
    assert want is not None, payload
    # the loop compares the stream with the key's small enum value; upb keeps its low 32 bits
    assert (station, uid, stream & 0xFFFFFFFF, *rest) == (want[0], want[1], want[2] & 0xFFFFFFFF, *want[3:])
    return True


def _len_field(number: int, body: bytes) -> bytes:
    return varint(number << 3 | 2) + varint(len(body)) + body


@pytest.mark.parametrize("stream", ["joints", "wrench", "gaze", "stereo"])
def test_every_stream_messages_header_is_read_as_upb_reads_it(stream: str) -> None:
    for seq, wall in [(0, 1), (5, time.time_ns()), (2**64 - 1, 2**63 - 1), (3, -(2**63))]:
        h = _header(stream=wire.STREAM_ENUM[stream], seq=seq, capture_wall_ns=wall, capture_mono_ns=-5)
        assert _check(stream_message(stream, h, seq % 97).SerializeToString())


def test_oddly_written_but_valid_messages_are_read_right_or_left_to_upb() -> None:
    h = _header().SerializeToString()
    fields = [h[i:j] for i, j in zip(_starts(h), [*_starts(h)[1:], len(h)], strict=True)]
    taken = {
        "fields in reverse order": _len_field(1, b"".join(reversed(fields))),
        "numbers given twice (the last counts)": _len_field(1, h + b"\x20\x63\x18\x02\x30\x05"),
        "unknown fields around": b"\x10\x05"
        + _len_field(1, b"\x38\x01" + h + b"\x45\0\0\0\0")
        + b"\x19"
        + bytes(8),
        "a non-minimal varint": _len_field(1, h + b"\x20\x87\x80\x80\x80\x80\x80\x80\x80\x80\x00"),
        "no fields at all in the header": _len_field(1, b""),
    }
    for what, payload in taken.items():
        assert _check(payload), what
    left = {
        "the header twice (protobuf merges them)": _len_field(1, h) + _len_field(1, b"\x20\x63"),
        "the seq as fixed64": _len_field(1, h + b"\x21" + bytes(8)),
        "the station twice, the first not UTF-8 (upb checks both)": _len_field(1, b"\x0a\x01\xff" + h),
        "the uid twice, the first not UTF-8": _len_field(1, b"\x12\x01\xff" + h),
        "the station twice, both UTF-8": _len_field(1, b"\x0a\x01a" + h),
        "an unknown group": _len_field(1, h) + b"\x13\x08\x01\x14",
        "no header": b"\x10\x05",
        "an 11-byte varint": _len_field(1, h + b"\x20" + b"\x80" * 10 + b"\x00"),
        "field number 0": _len_field(1, h) + b"\x00\x01",
    }
    for what, payload in left.items():
        assert batch_compiled.read_header(payload) is None, what


def _starts(encoded: bytes) -> list[int]:
    """Where each top-level field of a Header begins (every one a small tag, a varint or a short string)."""
    starts, i = [], 0
    while i < len(encoded):
        starts.append(i)
        wire_type = encoded[i] & 7
        i += 1
        if wire_type == 2:
            i += 1 + encoded[i]
        else:
            while encoded[i] & 0x80:
                i += 1
            i += 1
    return starts


@settings(max_examples=600, deadline=None)
@given(st.data())
def test_damaged_messages_are_never_taken_where_upb_rejects_them(data) -> None:
    stream = data.draw(st.sampled_from(["joints", "wrench", "gaze", "stereo"]))
    seed = data.draw(st.integers(0, 2**32))
    payload = bytearray(
        stream_message(stream, _header(stream=wire.STREAM_ENUM[stream]), seed % 50).SerializeToString()
    )
    rng = random.Random(seed)
    for _ in range(data.draw(st.integers(1, 4))):
        how = rng.randrange(3)
        i = rng.randrange(len(payload))
        if how == 0:
            payload[i] = rng.randrange(256)
        elif how == 1:
            del payload[i : i + rng.randrange(1, 4)]
        else:
            payload[i:i] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 4)))
    _check(bytes(payload))


@given(st.binary(max_size=64))
def test_random_bytes_are_never_taken_where_upb_rejects_them(payload: bytes) -> None:
    _check(payload)
