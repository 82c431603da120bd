"""Settings of `m2r router` (the `[router]` section)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class RouterSettings:
    # Endpoints the router listens on. Loopback by default: listening on every interface is a choice.
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    # Other routers to mesh with (multi-site fleets).
    connect: list[str] = field(default_factory=list)
    # Optional zenohd-style json5 file (TLS, access control); the keys above are applied on top.
    config_file: str = ""
