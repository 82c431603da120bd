"""The Zenoh session factory: every m2r process opens its session here, from `ZenohSettings`."""

from __future__ import annotations

import json

import zenoh

from services.common.config import ZenohSettings
from services.common.errors import M2RError

# Demo streams must not lose data under load: Zenoh's default for puts is DROP. "Reliable" is per hop
# only; end-to-end completeness is the spool/ack protocol's job (services/master, services/ingest).
DEMO_RELIABILITY = zenoh.Reliability.RELIABLE
DEMO_CONGESTION = zenoh.CongestionControl.BLOCK


class SessionError(M2RError):
    """Zenoh refused the configuration or could not open a session."""


def zenoh_config(settings: ZenohSettings, *, listen: list[str] | None = None) -> zenoh.Config:
    """A zenoh.Config from settings; `listen` overrides settings.listen (used by the router)."""
    try:
        cfg = zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
    except zenoh.ZError as e:
        raise SessionError(f"cannot read Zenoh config file {settings.config_file}: {e}") from None
    listen_endpoints = settings.listen if listen is None else listen
    values = {
        "mode": settings.mode,
        "connect/endpoints": settings.connect,
        # A peer or router with no listen endpoint set would listen on every interface: be explicit.
        "listen/endpoints": listen_endpoints,
        "scouting/multicast/enabled": settings.multicast_scouting,
        "transport/shared_memory/enabled": settings.shared_memory,
        "transport/link/rx/max_message_size": settings.max_message_bytes,
    }
    if settings.mode == "client":
        # Wait up to connect_timeout_s for a router at start (-1: forever); once connected, a client
        # reconnects by itself when its router restarts.
        values["connect/timeout_ms"] = (
            -1 if settings.connect_timeout_s < 0 else int(settings.connect_timeout_s * 1e3)
        )
        values["connect/exit_on_failure"] = True
    for key, value in values.items():
        try:
            cfg.insert_json5(key, json.dumps(value))
        except zenoh.ZError as e:
            raise SessionError(f"Zenoh rejected {key} = {value!r}: {e}") from None
    return cfg


def open_session(settings: ZenohSettings, *, listen: list[str] | None = None) -> zenoh.Session:
    """Open a session; the caller closes it (use it as a context manager)."""
    cfg = zenoh_config(settings, listen=listen)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as e:
        listened = settings.listen if listen is None else listen  # what zenoh_config used
        raise SessionError(
            f"cannot open a Zenoh {settings.mode} session (connect={settings.connect}, "
            f"listen={listened}): {e}; set RUST_LOG=warn for the transport's reason"
        ) from None


def demo_publisher(session: zenoh.Session, key: str, schema: str) -> zenoh.Publisher:
    """A publisher for demonstration data: reliable, blocking under congestion, protobuf-encoded."""
    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(schema),
        reliability=DEMO_RELIABILITY,
        congestion_control=DEMO_CONGESTION,
    )
