"""Bring the local fleet up: a router, the ingest, the dashboard, N simulated master stations, the
trainer service and the robot agent on the twin following the latest policy.

A bounded run (`--episodes N --exit-when-done`) records N episodes per master, then trains a policy
(`m2r train`), evaluates it in the twin (`m2r eval`), prints the success table and exits.

Each service is a separate process started with the same `m2r` command a lab would run on separate
machines, connected to the router on loopback; their logs go to M2R_HOME/logs/. Ctrl-C stops the
masters first (their spools stay on disk), then the ingest (open episodes stay .partial for recovery),
then the dashboard and the router: nothing acknowledged is lost and nothing unacknowledged is dropped.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from m2r.v1 import ingest_pb2
from services.common.config import ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import open_session
from services.fleet.processes import Child


@dataclass
class UpOptions:
    home: Path
    masters: int = 3
    episodes: int | None = None  # per master; None: record until Ctrl-C
    port: int = 7447
    bottle: str = "A"
    pace: float = 1.0
    dashboard: bool = True
    dashboard_ports: tuple[int, int] = (9090, 9876)  # web viewer, gRPC (both on 127.0.0.1)
    fleet: str = "local"
    calibration: str = ""  # artifact every station applies (m2r calibrate); empty: uncalibrated
    learning: bool = True  # continuous runs: the trainer service and the robot agent
    exit_when_done: bool = False  # bounded runs: then train, evaluate, print the table, exit
    profile: str = "cpu"
    trials: int = 10
    config: str = ""  # a config file every service is given (--config); empty: their defaults
    connect: list[str] = field(default_factory=list)  # routers the fleet's router meshes with
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)  # the file's [zenoh], for up's own session


def _services(opts: UpOptions, endpoint: str) -> tuple[Child, list[Child], list[Child]]:
    logs = opts.home / "logs"
    config = ["--config", opts.config] if opts.config else []
    # The flags after --config override its [zenoh] connect and [router] listen: all on loopback.
    common = [*config, "--connect", endpoint, "--fleet", opts.fleet]
    mesh = [arg for other in opts.connect for arg in ("--connect", other)]
    router = Child(
        "router", ["router", *config, "--listen", endpoint, "--fleet", opts.fleet, *mesh], logs / "router.log"
    )
    backbone = [Child("ingest", ["ingest", *common], logs / "ingest.log")]
    if opts.dashboard:
        web, grpc = (str(p) for p in opts.dashboard_ports)
        dashboard = ["dashboard", *common, "--web-port", web, "--grpc-port", grpc]
        backbone.append(Child("dashboard", dashboard, logs / "dashboard.log"))
    masters = []
    for i in range(1, opts.masters + 1):
        args = ["master", *common, "--station", f"station-{i}", "--rig", "sim", "--bottle", opts.bottle]
        args += ["--seed", str(i * 100_000), "--pace", str(opts.pace)]
        if opts.episodes is not None:
            args += ["--episodes", str(opts.episodes)]
        if opts.calibration:
            args += ["--calibration", opts.calibration]
        masters.append(Child(f"station-{i}", args, logs / f"station-{i}.log"))
    if opts.learning and opts.episodes is None:
        backbone.append(Child("trainer", ["trainer", "--watch", *common], logs / "trainer.log"))
        robot = ["robot", "--backend", "twin", "--policy", "latest", "--bottle", opts.bottle, *common]
        backbone.append(Child("robot", robot, logs / "robot.log"))
    return router, backbone, masters


def _learn(opts: UpOptions, env: dict[str, str]) -> int:
    """The bounded run's last act: train on what was recorded, evaluate in the twin, print the table."""
    import subprocess

    out = opts.home / "eval"
    out.mkdir(parents=True, exist_ok=True)
    steps = (
        ("train", ["train", "--data", str(opts.home), "--profile", opts.profile, "--no-progress"]),
        (
            "eval",
            [
                *("eval", "--policy", "latest", "--bottle", opts.bottle, "--trials", str(opts.trials)),
                *("--seed", "0", "--json", str(out / "eval.json"), "--markdown", str(out / "eval.md")),
            ],
        ),
    )
    for name, args in steps:
        print(f"m2r up: {name}: m2r {' '.join(args)}", flush=True)
        result = subprocess.run([sys.executable, "-m", "services.cli.main", *args], env=env)
        if result.returncode != 0:
            print(f"m2r up: {name} failed with status {result.returncode}", file=sys.stderr)
            return 1
    print(f"m2r up: evaluation written to {out / 'eval.json'} and {out / 'eval.md'}", flush=True)
    return 0


class StatusBoard:
    """Keeps the latest IngestStatus, for one live status line."""

    def __init__(self) -> None:
        self.latest: ingest_pb2.IngestStatus | None = None
        self.lock = threading.Lock()

    def on_sample(self, sample) -> None:
        status = ingest_pb2.IngestStatus.FromString(sample.payload.to_bytes())
        with self.lock:
            self.latest = status

    def wait_newer_than(self, wall_ns: int, timeout_s: float) -> None:
        """Wait for a status the ingest stamped after `wall_ns` (the final line must not be stale)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.latest is not None and self.latest.stamp_wall_ns > wall_ns:
                    return
            time.sleep(0.1)

    def line(self, masters: list[Child]) -> str:
        with self.lock:
            status = self.latest
        per_station = {s.station: s for s in status.stations} if status else {}
        parts = []
        for m in masters:
            s = per_station.get(m.name)
            state = "running" if m.returncode is None else f"exited {m.returncode}"
            parts.append(f"{m.name}: {s.episodes_committed if s else 0} committed ({state})")
        rejected = sum(status.rejected.values()) if status else 0
        return " | ".join(parts) + f" | rejected {rejected}"


def run_up(opts: UpOptions, stop: threading.Event) -> int:
    endpoint = f"tcp/127.0.0.1:{opts.port}"
    env = {**os.environ, "M2R_HOME": str(opts.home)}
    router, backbone, masters = _services(opts, endpoint)
    started: list[Child] = []
    if opts.learning:
        # The trainer signs versions with this fleet's key; the robot trusts the keys present at start.
        from trainer.registry.signing import load_or_create_signer

        load_or_create_signer(opts.home / "keys")
    try:
        router.start(env)
        started.append(router)
        if router.wait_for_text("listening", 30) is None:
            print(f"m2r up: the router did not start; see {router.log_path}", file=sys.stderr)
            return 1
        for child in [*backbone, *masters]:
            child.start(env)
            started.append(child)
        print(
            f"m2r up: fleet {opts.fleet!r} on {endpoint}, data in {opts.home}, logs in {opts.home / 'logs'}"
        )
        dashboard = next((c for c in backbone if c.name == "dashboard"), None)
        if dashboard is not None:
            url = dashboard.wait_for_text("open the viewer at ", 30)
            print(f"m2r up: dashboard at {url}" if url else f"m2r up: no dashboard; see {dashboard.log_path}")
        board = StatusBoard()
        status_zenoh = dataclasses.replace(opts.zenoh, mode="client", connect=[endpoint], listen=[])
        with open_session(status_zenoh) as session:
            sub = session.declare_subscriber(FleetKeys(opts.fleet).ingest_status(), board.on_sample)
            while not stop.wait(2.0):
                print(f"[{time.strftime('%H:%M:%S')}] {board.line(masters)}", flush=True)
                if all(m.returncode is not None for m in masters):
                    board.wait_newer_than(time.time_ns(), timeout_s=10.0)
                    print(f"m2r up: done: {board.line(masters)}", flush=True)
                    break
                dead = [c.name for c in backbone if c.returncode is not None]
                if dead:
                    print(f"m2r up: {', '.join(dead)} exited; see {opts.home / 'logs'}", file=sys.stderr)
                    return 1
            sub.undeclare()
        failed = [m.name for m in masters if m.returncode not in (None, 0)]
        if failed:
            print(f"m2r up: {', '.join(failed)} failed; see their logs", file=sys.stderr)
            return 1
        if opts.exit_when_done and not stop.is_set():
            return _learn(opts, env)
        return 0
    finally:
        # Masters first, the router last: everyone can still talk while the others shut down.
        for child in reversed(started):
            child.stop()
        print("m2r up: stopped")
