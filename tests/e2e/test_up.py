"""`m2r up`: the local fleet as a user starts it, bounded, with the status line and a clean stop."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from services.ingest.catalog import Catalog
from tests.conftest import REPO, free_port, m2r_command


def test_a_bounded_local_fleet_records_and_stops_cleanly(tmp_path) -> None:
    result = subprocess.run(
        m2r_command(
            *("up", "--masters", "2", "--episodes", "1", "--pace", "0", "--port", str(free_port())),
            *("--web-port", str(free_port()), "--grpc-port", str(free_port())),
        ),
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, "M2R_HOME": str(tmp_path)},
        timeout=400,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "dashboard at http://127.0.0.1:" in result.stdout
    assert "done: station-1: 1 committed (exited 0) | station-2: 1 committed (exited 0)" in result.stdout
    assert result.stdout.rstrip().endswith("m2r up: stopped")
    with Catalog.open_readonly(tmp_path) as catalog:
        assert sorted(e.status for e in catalog.episodes()) == ["committed", "committed"]
    for name in ("router", "ingest", "dashboard", "station-1", "station-2"):
        assert (tmp_path / "logs" / f"{name}.log").exists()


@pytest.mark.slow  # ~40 s: make test-slow
def test_a_bounded_run_records_trains_evaluates_and_prints_the_table(tmp_path) -> None:
    args = ["up", "--masters", "2", "--episodes", "2", "--pace", "0", "--port", str(free_port())]
    args += ["--no-dashboard", "--exit-when-done", "--profile", "smoke", "--trials", "2"]
    env = {**os.environ, "M2R_HOME": str(tmp_path)}
    result = subprocess.run(
        m2r_command(*args), capture_output=True, text=True, cwd=REPO, env=env, timeout=900
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "| Bottle index | GraspBottle | GraspCap | Rotate |" in result.stdout
    report = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert report["trials"] == 2 and report["policy_version"] == "v0001"
    # What the run leaves is consistent: verified shards, a listed and verifiable version.
    for check in (["shards", "verify"], ["models", "verify", "v0001"]):
        done = subprocess.run(
            m2r_command(*check), capture_output=True, text=True, cwd=REPO, env=env, timeout=300
        )
        assert done.returncode == 0, done.stdout + done.stderr
    listed = subprocess.run(
        m2r_command("models", "ls", "--json"), capture_output=True, text=True, cwd=REPO, env=env
    )
    assert "v0001" in listed.stdout
