"""The dashboard process: Zenoh subscribers → a bounded queue → the logging loop → rerun.

The Zenoh callbacks only copy the payload into the queue and never wait: when the queue is full the
sample is dropped and counted, so a slow viewer can never back-pressure the router (demo streams are
published with CongestionControl.BLOCK, so a blocked subscriber would slow the masters and the ingest).

Serving: the gRPC server lives in this process (`rr.GrpcServerSink`, bound to `bind`); the web viewer
(HTML + wasm from the rerun wheel) is served by the wheel's `rerun --serve-web --bind ...` binary as a
child process, because `rr.serve_web_viewer` in rerun-sdk 0.41 cannot be told its bind address (it binds
0.0.0.0). `--save FILE.rrd` records to a file instead and serves nothing.
"""

from __future__ import annotations

import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
import uuid
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
import zenoh

from services.common.config import ServiceConfig
from services.common.errors import M2RError
from services.common.keys import FleetKeys
from services.common.session import SessionError, open_session
from services.dashboard import blueprint
from services.dashboard.recorder import Recorder
from services.dashboard.settings import DashboardSettings

APPLICATION_ID = "m2r-dashboard"
SELF_STATUS_PERIOD_S = 1.0
WEB_VIEWER_START_TIMEOUT_S = 30.0


def web_viewer_command() -> list[str]:
    """The rerun CLI binary of the installed wheel, run directly (`python -m rerun_cli` would leave it as a
    grandchild that outlives a terminate). Given a gRPC URL, `--serve-web` serves only the web viewer."""
    import rerun_cli

    binary = Path(rerun_cli.__file__).parent / "rerun"
    if not binary.is_file():
        raise DashboardError(f"the rerun CLI binary is missing from the rerun-sdk wheel ({binary})")
    return [str(binary), "--serve-web"]


class DashboardError(M2RError):
    """The dashboard could not start serving (port taken, web viewer did not come up)."""


@dataclass(frozen=True)
class Endpoints:
    grpc_url: str = ""  # rerun+http://HOST:PORT/proxy
    viewer_url: str = ""  # http://HOST:PORT/?url=... (empty without a web viewer)
    save_path: str = ""


class SampleQueue:
    """A bounded queue the Zenoh callbacks put into without ever blocking; counts what it drops."""

    INGEST_STATUS = "@ingest_status"

    def __init__(self, max_samples: int) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=max_samples)
        self._lock = threading.Lock()
        self.dropped = 0

    def put(self, key: str, payload: bytes, encoding: str) -> None:
        try:
            self._queue.put_nowait((key, payload, encoding))
        except queue.Full:
            with self._lock:
                self.dropped += 1

    def on_stream(self, sample: zenoh.Sample) -> None:
        self.put(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding))

    def on_ingest_status(self, sample: zenoh.Sample) -> None:
        self.put(self.INGEST_STATUS, sample.payload.to_bytes(), str(sample.encoding))

    def get(self, timeout_s: float):
        return self._queue.get(timeout=timeout_s)

    def qsize(self) -> int:
        return self._queue.qsize()


def _check_port_free(host: str, port: int, what: str) -> None:
    """A clear error now rather than a failure inside rerun's servers (they report a taken port poorly)."""
    try:
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.bind((host, port))
    except OSError as e:
        raise DashboardError(f"cannot serve the {what} on {host}:{port}: {e.strerror or e}") from None


def _wait_for_port(host: str, port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DashboardError(f"the web viewer exited with status {proc.returncode} before serving")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise DashboardError(f"the web viewer did not listen on {host}:{port} within {timeout_s:.0f} s")


class Dashboard:
    """Open the sinks, subscribe, log until `stop` is set; `close` tears everything down."""

    def __init__(self, cfg: ServiceConfig[DashboardSettings]) -> None:
        self.cfg = cfg
        self.settings = cfg.service
        self.keys = FleetKeys(cfg.common.fleet)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        self.recorder = Recorder(self.rec, self.settings, self.keys)
        self.samples = SampleQueue(self.settings.queue_max_samples)
        self._web: subprocess.Popen | None = None
        self._session: zenoh.Session | None = None
        self._subscribers: list = []
        self._token = None

    def open_sinks(self) -> Endpoints:
        s = self.settings
        initial = blueprint.build([], s.plot_window_s)
        if s.save:
            Path(s.save).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(s.save, default_blueprint=initial)
            return Endpoints(save_path=s.save)
        _check_port_free(s.bind, s.grpc_port, "rerun gRPC server")
        if s.web_port:
            _check_port_free(s.bind, s.web_port, "web viewer")
        sink = rr.GrpcServerSink(bind_ip=s.bind, port=s.grpc_port, server_memory_limit=s.server_memory_limit)
        self.rec.set_sinks(sink, default_blueprint=initial)
        grpc_url = sink.uri
        if not s.web_port:
            return Endpoints(grpc_url=grpc_url)
        self._web = subprocess.Popen(
            [*web_viewer_command(), "--bind", s.bind, "--web-viewer-port", str(s.web_port), grpc_url],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        _wait_for_port(s.bind, s.web_port, self._web, WEB_VIEWER_START_TIMEOUT_S)
        viewer_url = f"http://{s.bind}:{s.web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"
        return Endpoints(grpc_url=grpc_url, viewer_url=viewer_url)

    def subscribe(self) -> None:
        self._session = open_session(self.cfg.common.zenoh)
        # Callback subscribers: the callbacks run on Zenoh's threads and only enqueue (SampleQueue.put).
        self._subscribers = [
            self._session.declare_subscriber(self.keys.all_master_streams(), self.samples.on_stream),
            self._session.declare_subscriber(self.keys.ingest_status(), self.samples.on_ingest_status),
        ]
        self._token = self._session.liveliness().declare_token(
            self.keys.alive("dashboard", str(self._session.zid()))
        )

    def log_until(self, stop: threading.Event) -> None:
        """The logging loop: drain the queue for flush_interval_s, log the batch, until `stop` is set."""
        next_status = time.monotonic()
        while not stop.is_set():
            self._drain(time.monotonic() + self.settings.flush_interval_s)
            if time.monotonic() >= next_status:
                self.recorder.log_self_status(self.samples.dropped, self.samples.qsize())
                next_status = time.monotonic() + SELF_STATUS_PERIOD_S

    def finish(self) -> None:
        """Stop taking samples, log what is still queued, and the dashboard's final counters."""
        self.unsubscribe()
        while self.samples.qsize():
            self._drain(time.monotonic() + self.settings.flush_interval_s)
        self.recorder.log_self_status(self.samples.dropped, 0)

    def _drain(self, deadline: float) -> None:
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                key, payload, encoding = self.samples.get(remaining)
            except queue.Empty:
                break
            if key == SampleQueue.INGEST_STATUS:
                self.recorder.add_ingest_status(payload, encoding)
            else:
                self.recorder.add(key, payload, encoding)
        self.recorder.flush()

    def unsubscribe(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers = []
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def close(self) -> None:
        self.unsubscribe()
        if self._session is not None:
            self._session.close()
            self._session = None
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()
        if self._web is not None:
            self._web.terminate()
            try:
                self._web.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._web.kill()
                self._web.wait()
            self._web = None


def serve(cfg: ServiceConfig[DashboardSettings], stop: threading.Event | None = None) -> int:
    """Run until SIGINT/SIGTERM (or `stop` is set); returns the exit status."""
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    dashboard = Dashboard(cfg)
    try:
        try:
            endpoints = dashboard.open_sinks()
            dashboard.subscribe()
        except (DashboardError, SessionError) as e:
            print(f"m2r dashboard: {e}", file=sys.stderr)
            return 1
        fleet = cfg.common.fleet
        if endpoints.save_path:
            print(f"m2r dashboard: fleet {fleet!r}, recording to {endpoints.save_path}", flush=True)
        else:
            print(f"m2r dashboard: fleet {fleet!r}, gRPC at {endpoints.grpc_url}", flush=True)
            if endpoints.viewer_url:
                print(f"m2r dashboard: open the viewer at {endpoints.viewer_url}", flush=True)
        dashboard.log_until(stop)
        dashboard.finish()
    finally:
        dashboard.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    dropped = dashboard.samples.dropped
    print(
        f"m2r dashboard: stopped; {dashboard.recorder.counters.summary()}; dropped (queue full) {dropped}",
        flush=True,
    )
    return 0
