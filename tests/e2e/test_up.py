"""`m2r up`: the local fleet as a user starts it, bounded, with the status line and a clean stop."""

from __future__ import annotations

import os
import subprocess

from services.ingest.catalog import Catalog
from tests.conftest import REPO, free_port, m2r_command


def test_a_bounded_local_fleet_records_and_stops_cleanly(tmp_path) -> None:
    result = subprocess.run(
        m2r_command("up", "--masters", "2", "--episodes", "1", "--pace", "0", "--port", str(free_port())),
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
