"""`m2r ingest` as a command and `serve` as a function: configuration errors, signals, a stop Event."""

from __future__ import annotations

import signal
import subprocess
import threading
from pathlib import Path

import pytest

from services.ingest.service import serve
from tests.conftest import REPO, m2r_command
from tests.ingest.conftest import ingest_config, wait_committed
from tests.ingest.fake_master import FakeMaster


def test_a_bad_config_exits_2_naming_the_key(tmp_path: Path, home: Path) -> None:
    config = tmp_path / "m2r.toml"
    config.write_text("[ingest]\nresend_retry_s = -1\n")
    result = subprocess.run(
        m2r_command("ingest", "--config", str(config)), capture_output=True, text=True, cwd=REPO, timeout=60
    )
    assert result.returncode == 2 and "ingest.resend_retry_s" in result.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_the_command_stops_cleanly_on_signals(router, home: Path, sig: signal.Signals) -> None:
    proc = subprocess.Popen(
        m2r_command("ingest", "--connect", router.endpoint, "--fleet", "test"),
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=REPO,
    )  # fmt: skip
    try:
        assert "ready" in proc.stdout.readline()
        proc.send_signal(sig)
        assert proc.wait(timeout=20) == 0
        assert "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    assert (home / "catalog.sqlite").exists()  # data under M2R_HOME


def test_serve_runs_in_a_thread_until_its_stop_event(router, home: Path) -> None:
    stop, ready = threading.Event(), threading.Event()
    result: list[int] = []
    thread = threading.Thread(
        target=lambda: result.append(serve(ingest_config(router.endpoint), stop, ready=ready))
    )
    thread.start()
    try:
        assert ready.wait(20)
        with FakeMaster(router.endpoint, "station-1") as master:
            master.wait_for_subscriber()
            episode = master.publish_episode()
            assert master.wait_acked([episode.uid])
        assert wait_committed(home, [episode.uid])[episode.uid].status == "committed"
    finally:
        stop.set()
        thread.join(timeout=30)
    assert result == [0]
