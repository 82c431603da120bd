"""`m2r master` flags: a bad one is an exit-2 message before anything touches M2R_HOME."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from services.master import cli


def test_a_station_flag_that_is_no_key_chunk_exits_2_and_leaves_home_alone(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("M2R_HOME", str(tmp_path))
    log = tmp_path / "logs" / "router.log"
    log.parent.mkdir()
    log.write_bytes(b"\xff\xff\xff\x7f a log line, not a spool record\n")
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--station", "..", "--rig", "sim", "--connect", "tcp/127.0.0.1:1"])
    assert cli.run(args) == 2
    assert "station '..' is not a valid name" in capsys.readouterr().err
    assert log.read_bytes().endswith(b"not a spool record\n")
    assert not (tmp_path / "spool").exists()
