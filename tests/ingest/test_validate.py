"""Each validation rule on its own, without Zenoh: the reason names the rule."""

from __future__ import annotations

import pytest

from m2r.v1 import header_pb2, joints_pb2, wrench_pb2
from services.common import wire
from services.common.errors import WireError
from services.ingest.episode import Episode
from services.ingest.validate import REASONS, Limits, validate_live, validate_reply, validate_stored
from tests.ingest.fake_master import stream_message

NOW = 1_800_000_000_000_000_000
LIMITS = Limits(max_payload_bytes=1 << 16, future_tolerance_ns=5 * 10**9)
UID = "0f" * 16
PROTO = "application/protobuf"


def header(
    stream: str = "joints", *, station: str = "st-1", seq: int = 3, wall_ns: int = NOW, uid: str = UID
):
    return header_pb2.Header(
        station=station, episode_uid=uid, stream=wire.STREAM_ENUM[stream], seq=seq, capture_wall_ns=wall_ns
    )


def good(stream: str = "joints", **kw) -> bytes:
    return stream_message(stream, header(stream, **kw), 1).SerializeToString()


def enc(stream: str = "joints") -> str:
    return f"{PROTO};{wire.schema_name(wire.STREAM_MESSAGES[stream])}"


def live(key_station="st-1", stream="joints", payload=None, encoding=None, limits=LIMITS, fleet="f"):
    key = f"m2r/f/master/{key_station}/{stream}"
    return validate_live(key, encoding or enc(stream), good(stream) if payload is None else payload, NOW,
                         fleet, limits)  # fmt: skip


def reason(call) -> str:
    with pytest.raises(WireError) as info:
        call()
    return info.value.reason


def test_a_good_sample_is_accepted_with_its_bytes_untouched() -> None:
    for stream in wire.STREAM_MESSAGES:
        if stream == "events":
            continue
        accepted = live(stream=stream)
        assert accepted.payload == good(stream) and accepted.seq == 3 and accepted.episode_uid == UID
        assert accepted.station == "st-1" and accepted.stream == stream


def test_unknown_stream() -> None:
    assert (
        reason(lambda: live(stream="telemetry", encoding=enc("joints"), payload=good())) == "unknown_stream"
    )
    assert reason(lambda: validate_live("m2r/other/master/st-1/joints", enc(), good(), NOW, "f", LIMITS)) == (
        "unknown_stream"
    )


def test_unknown_station() -> None:
    only = Limits(1 << 16, 5 * 10**9, stations=frozenset({"st-2"}))
    assert reason(lambda: live(limits=only)) == "unknown_station"
    assert reason(lambda: live(key_station="-bad")) == "unknown_station"
    assert live(limits=Limits(1 << 16, 5 * 10**9, stations=frozenset({"st-1"}))).station == "st-1"


def test_oversized_is_checked_before_decoding() -> None:
    assert reason(lambda: live(payload=b"\xff" * ((1 << 16) + 1))) == "oversized"
    assert live(payload=good()).seq == 3


def test_wrong_schema() -> None:
    assert reason(lambda: live(encoding=enc("wrench"))) == "wrong_schema"
    assert reason(lambda: live(encoding="zenoh/bytes")) == "wrong_schema"
    assert reason(lambda: live(encoding="application/json;m2r.v1.JointState")) == "wrong_schema"
    # Replies from the spool may carry no schema, but not another message's.
    assert validate_reply("st-1", "joints", UID, "zenoh/bytes", good(), NOW, LIMITS).seq == 3
    assert reason(lambda: validate_reply("st-1", "joints", UID, enc("gaze"), good(), NOW, LIMITS)) == (
        "wrong_schema"
    )


def test_undecodable() -> None:
    assert reason(lambda: live(payload=b"\x0a\xff\xff\xff\xff\x0f")) == "undecodable"
    assert reason(lambda: live(payload=good()[:-3])) == "undecodable"


@pytest.mark.parametrize(
    "payload",
    [
        joints_pb2.JointState().SerializeToString(),  # no header
        good(station="st-2"),  # another station
        wrench_pb2.Wrench(header=header("wrench")).SerializeToString(),  # another stream (decodes as joints)
        good(uid="not a uid!"),  # an episode uid that cannot be a key chunk or file name
        good(wall_ns=0),  # no capture stamp
    ],
    ids=["no-header", "station", "stream", "uid", "stamp"],
)
def test_header_mismatch(payload: bytes) -> None:
    assert reason(lambda: live(payload=payload)) == "header_mismatch"


def test_a_reply_for_another_episode_is_a_header_mismatch() -> None:
    assert reason(lambda: validate_reply("st-1", "joints", "ab" * 16, enc(), good(), NOW, LIMITS)) == (
        "header_mismatch"
    )


def test_future_timestamp_with_tolerance() -> None:
    assert reason(lambda: live(payload=good(wall_ns=NOW + 5 * 10**9 + 1))) == "future_timestamp"
    assert live(payload=good(wall_ns=NOW + 5 * 10**9)).seq == 3
    assert live(payload=good(wall_ns=NOW - 3600 * 10**9)).seq == 3  # the past is fine


def test_seq_backwards_is_a_live_rule_of_the_episode() -> None:
    episode = Episode("st-1", UID, 0.0)
    for seq in (0, 1, 5):
        episode.store("joints", seq, None, NOW, 0, 10)
    episode.check_live_order("joints", 6)
    with pytest.raises(WireError) as info:
        episode.check_live_order("joints", 3)
    assert info.value.reason == "seq_backwards"
    assert episode.is_duplicate("joints", 5) and not episode.is_duplicate("joints", 3)


def test_stored_messages_skip_the_size_and_clock_rules() -> None:
    assert validate_stored("st-1", "joints", UID, good(wall_ns=NOW * 2)).seq == 3


def test_every_documented_reason_is_raised_somewhere() -> None:
    assert set(REASONS) == {
        "unknown_stream", "unknown_station", "oversized", "undecodable", "wrong_schema", "header_mismatch",
        "future_timestamp", "seq_backwards",
    }  # fmt: skip
