"""`m2r up`'s children: a wait reads only what this run wrote to the (appended) log."""

from __future__ import annotations

import os
from pathlib import Path

from services.fleet.processes import Child
from tests.conftest import REPO


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def test_a_line_left_by_the_previous_run_does_not_satisfy_the_wait(tmp_path: Path) -> None:
    log = tmp_path / "router.log"
    log.write_text("m2r router: fleet 'local', listening on tcp/127.0.0.1:7447\nm2r router: stopped\n")
    child = Child("router", ["kin", "--help"], log)  # exits at once, never says "listening"
    child.start(_env())
    try:
        assert child.wait_for_text("listening", 30) is None
    finally:
        assert child.stop() == 0
    text = log.read_text()
    assert text.startswith("m2r router: fleet 'local'") and "usage: m2r kin" in text  # still appended


def test_the_wait_finds_what_this_run_wrote(tmp_path: Path) -> None:
    log = tmp_path / "kin.log"
    log.write_text("usage: m2r kin from an earlier run\n")
    child = Child("kin", ["kin", "--help"], log)
    child.start(_env())
    try:
        rest = child.wait_for_text("usage: m2r kin", 30)
    finally:
        child.stop()
    assert rest is not None and "from an earlier run" not in rest
