"""Settings of `m2r dashboard` (the `[dashboard]` section): where it serves, what it draws, how fast."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from services.common.config import limits
from services.common.errors import ConfigError


@dataclass
class DashboardSettings:
    # Address both servers (rerun gRPC and the web viewer) bind to. Loopback by default: serving the
    # viewer to the network is a choice ("0.0.0.0").
    bind: str = "127.0.0.1"
    # Port of the rerun gRPC server the viewer reads from (native: `rerun rerun+http://HOST:PORT/proxy`).
    grpc_port: int = field(default=9876, metadata=limits(min=1, max=65535))
    # Port of the web viewer (HTML + wasm, served from the rerun wheel); 0: no web viewer, gRPC only.
    web_port: int = field(default=9090, metadata=limits(min=0, max=65535))
    # Record to this .rrd file instead of serving (empty: serve).
    save: str = ""
    # How much log data the gRPC server keeps for viewers that connect late; the oldest goes first.
    server_memory_limit: str = "1GiB"
    # Samples waiting for the logging thread; beyond this new samples are dropped and counted, so a slow
    # dashboard never blocks Zenoh delivery (and so never back-pressures the masters or the ingest).
    queue_max_samples: int = field(default=50_000, metadata=limits(min=100, max=10_000_000))
    # The logging thread hands rerun one batch per stream and station this often, s.
    flush_interval_s: float = field(default=0.1, metadata=limits(min=0.005, max=5.0))
    # Log every Nth F/T sample (1: all 500 Hz; rerun batches the columns, so 1 is affordable).
    wrench_every: int = field(default=1, metadata=limits(min=1, max=1000))
    # The 3-D arms are redrawn at most this often per station, Hz (joint plots keep every sample).
    arm_3d_max_hz: float = field(default=20.0, metadata=limits(min=0.1, max=1000.0))
    # Width of the scrolling window of the time-series plots, s.
    plot_window_s: float = field(default=10.0, metadata=limits(min=0.5, max=3600.0))
    # DH table the master arms are built with (services/kinematics/dh.py).
    robot: Literal["ur5", "ur5e"] = "ur5"
    # Where each arm's base (DH frame 0) stands in the world, m, and its yaw about z, rad. Unset: the
    # simulated world's layout (services/sim/layout.py), so the 3-D view matches the sim rig.
    left_base_xyz_m: list[float] | None = None
    right_base_xyz_m: list[float] | None = None
    base_yaw_rad: float | None = field(default=None, metadata=limits(min=-2 * math.pi, max=2 * math.pi))
    # Largest payload decoded, bytes; larger ones are counted as "oversized" and skipped.
    max_payload_bytes: int = field(default=4 << 20, metadata=limits(min=1024, max=1 << 30))

    def __post_init__(self) -> None:
        for name in ("left_base_xyz_m", "right_base_xyz_m"):
            value = getattr(self, name)
            if value is None:
                continue
            if len(value) != 3 or not all(math.isfinite(v) for v in value):
                raise ConfigError(f"dashboard.{name} = {value!r}: expected 3 finite numbers (x, y, z)")
        if self.save and not self.save.endswith(".rrd"):
            raise ConfigError(f"dashboard.save = {self.save!r}: expected a path ending in .rrd")
