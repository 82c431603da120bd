"""The `m2r` command: every subcommand listed and documented; unbuilt ones say so with status 2."""

from __future__ import annotations

import signal
import subprocess

import pytest

from services.cli import main as cli
from tests.conftest import REPO, free_port, m2r_command

CONTRACT = [
    *("router", "master", "ingest", "shards", "dashboard", "train", "trainer", "label", "models"),
    *("robot", "eval", "gap", "calibrate", "sim", "kin", "up"),
]


def test_help_lists_every_subcommand(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for name in CONTRACT:
        assert f"    {name}" in out
    assert [c.name for c in cli.COMMANDS] == CONTRACT


@pytest.mark.parametrize("name", CONTRACT)
def test_every_subcommand_has_help(name: str, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main([name, "--help"])
    assert exit_info.value.code == 0
    assert f"usage: m2r {name}" in capsys.readouterr().out


def test_services_take_config_and_connect(capsys) -> None:
    for cmd in cli.COMMANDS:
        if not cmd.service:
            continue
        with pytest.raises(SystemExit):
            cli.main([cmd.name, "--help"])
        out = capsys.readouterr().out
        assert "--config FILE" in out and "--connect ENDPOINT" in out, cmd.name


def test_an_unbuilt_subcommand_exits_2_naming_the_missing_capability(monkeypatch, capsys) -> None:
    planned = cli.Command("teleop", "drive the robot by hand", None, "teleoperation (a later issue)")
    monkeypatch.setattr(cli, "COMMANDS", (*cli.COMMANDS, planned))
    assert cli.main(["teleop", "--connect", "tcp/127.0.0.1:7447"]) == cli.EXIT_NOT_BUILT
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "not built yet" in captured.err and "teleoperation (a later issue)" in captured.err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_router_stops_cleanly_on_signals(sig: signal.Signals) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        m2r_command("router", "--listen", endpoint), stdout=subprocess.PIPE, text=True, cwd=REPO
    )
    try:
        assert endpoint in proc.stdout.readline()
        proc.send_signal(sig)
        assert proc.wait(timeout=20) == 0
        assert "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
