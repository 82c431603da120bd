"""The router process: a Zenoh session in router mode, held open until a stop signal."""

from __future__ import annotations

import dataclasses
import signal
import sys
import threading

from services.common.config import ServiceConfig
from services.common.keys import FleetKeys
from services.common.session import SessionError, open_session
from services.router.settings import RouterSettings


def serve(cfg: ServiceConfig[RouterSettings], stop: threading.Event | None = None) -> int:
    """Run until SIGINT/SIGTERM (or `stop` is set); returns the exit status."""
    stop = stop or threading.Event()
    settings = cfg.service
    zenoh_settings = dataclasses.replace(
        cfg.common.zenoh,
        mode="router",
        connect=settings.connect,
        config_file=settings.config_file or cfg.common.zenoh.config_file,
    )
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(zenoh_settings, listen=settings.listen)
    except SessionError as e:
        print(f"m2r router: {e}", file=sys.stderr)
        return 1
    try:
        token = session.liveliness().declare_token(
            FleetKeys(cfg.common.fleet).alive("router", str(session.zid()))
        )
        mesh = f", meshing with {', '.join(settings.connect)}" if settings.connect else ""
        print(
            f"m2r router: fleet {cfg.common.fleet!r}, listening on {', '.join(settings.listen)}{mesh}",
            flush=True,
        )
        stop.wait()
        token.undeclare()
    finally:
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("m2r router: stopped", flush=True)
    return 0
