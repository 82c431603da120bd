"""Fixtures shared by every test: free loopback ports and a real `m2r router` process."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RERUN_ANALYTICS", "false")

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def m2r_command(*args: str) -> list[str]:
    """The `m2r` command run by this interpreter (the console script's exact entry point)."""
    return [sys.executable, "-m", "services.cli.main", *args]


class RouterProcess:
    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.proc = subprocess.Popen(
            m2r_command("router", "--listen", endpoint),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=REPO,
        )
        line = self.proc.stdout.readline()
        if "listening" not in line:
            self.proc.kill()
            raise RuntimeError(f"router did not start: {line!r} {self.proc.stdout.read()}")

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=20)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.stdout.close()


@pytest.fixture
def router() -> Iterator[RouterProcess]:
    """A real router on a free loopback port, stopped (and checked to stop cleanly) afterwards."""
    r = RouterProcess(f"tcp/127.0.0.1:{free_port()}")
    yield r
    assert r.stop() == 0


def wait_until(predicate, timeout_s: float = 10.0, interval_s: float = 0.02) -> bool:
    """Poll `predicate` on the monotonic clock until it is true or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())
