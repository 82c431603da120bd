"""The contract itself: generated modules match the .proto sources, and the samples cover every message."""

from __future__ import annotations

import filecmp
import subprocess
import sys
from pathlib import Path

from services.common import wire
from tests.wire.samples import all_messages

PROTO = Path(__file__).resolve().parents[2] / "proto"


def test_generated_code_is_what_protoc_makes_from_the_sources(tmp_path: Path) -> None:
    sources = sorted(str(p.relative_to(PROTO)) for p in PROTO.rglob("*.proto"))
    subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", f"-I{PROTO}", f"--python_out={tmp_path}", *sources],
        check=True,
    )
    generated = sorted(tmp_path.rglob("*_pb2.py"))
    assert len(generated) == len(sources)
    for fresh in generated:
        installed = PROTO / fresh.relative_to(tmp_path)
        assert filecmp.cmp(fresh, installed, shallow=False), (
            f"{installed} is stale or hand-edited: run make proto"
        )


def test_samples_cover_every_message_of_the_contract() -> None:
    sampled = {type(m).DESCRIPTOR.full_name for m in all_messages().values()}
    assert sampled == {wire.schema_name(t) for t in wire.ALL_MESSAGES}


def test_every_stream_message_starts_with_a_header() -> None:
    for name, message_type in wire.STREAM_MESSAGES.items():
        field = message_type.DESCRIPTOR.fields_by_name["header"]
        assert field.number == 1, name
        assert field.message_type.full_name == "m2r.v1.Header"


def test_decode_rejects_oversized_and_damaged_payloads() -> None:
    good = wire.encode(all_messages()["JointState"])
    assert wire.decode(wire.STREAM_MESSAGES["joints"], good) == all_messages()["JointState"]
    for payload, reason in ((good, "oversized"), (b"\x0a\xff\xff\xff", "undecodable")):
        try:
            wire.decode(wire.STREAM_MESSAGES["joints"], payload, max_bytes=len(good) - 1)
        except wire.WireError as e:
            assert e.reason == reason
            assert "JointState" in str(e)
        else:
            raise AssertionError(f"{reason} payload was accepted")
