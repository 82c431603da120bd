"""Processes of a loopback fleet for end-to-end tests: the real `m2r` commands, each its own process."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
from collections import defaultdict
from pathlib import Path

import zenoh

from services.common import wire
from services.common.config import ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import open_session
from tests.conftest import REPO, m2r_command

FLEET = "e2e"


def spawn(home: Path, name: str, *args: str) -> subprocess.Popen:
    log = open(home / f"{name}.log", "ab")  # noqa: SIM115 - the child owns it
    env = {**os.environ, "M2R_HOME": str(home)}
    return subprocess.Popen(m2r_command(*args), stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)


def ingest(home: Path, endpoint: str) -> subprocess.Popen:
    return spawn(home, "ingest", "ingest", "--connect", endpoint, "--fleet", FLEET)


def master(
    home: Path, endpoint: str, station: str, seed: int, episodes: int, *extra: str
) -> subprocess.Popen:
    args = ["master", "--connect", endpoint, "--fleet", FLEET, "--station", station, "--rig", "sim"]
    args += ["--seed", str(seed), "--episodes", str(episodes), "--pace", "0", "--ack-timeout", "240", *extra]
    return spawn(home, station, *args)


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 30) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


class Tap:
    """Listens to every station's streams like a second ingest: what the masters really published."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(ZenohSettings(connect=[endpoint]))
        self.lock = threading.Lock()
        # (station, episode, stream) → {seq: payload}
        self.published: dict[tuple[str, str, str], dict[int, bytes]] = defaultdict(dict)
        self.sub = self.session.declare_subscriber(FleetKeys(FLEET).all_master_streams(), self.on_sample)

    def on_sample(self, sample: zenoh.Sample) -> None:
        station, stream = FleetKeys(FLEET).parse_master_stream(str(sample.key_expr))
        payload = sample.payload.to_bytes()
        header = wire.decode(wire.STREAM_MESSAGES[stream], payload).header
        with self.lock:
            self.published[(station, header.episode_uid, stream)][header.seq] = payload

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()
