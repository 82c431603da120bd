"""Settings of `m2r ingest` (the `[ingest]` section)."""

from __future__ import annotations

from dataclasses import dataclass, field

from services.common.config import limits
from services.common.errors import ConfigError
from services.common.keys import KeySpaceError, check_name

MIB = 1 << 20


@dataclass
class IngestSettings:
    # Stations accepted; empty: any station whose name is a valid key chunk.
    stations: list[str] = field(default_factory=list)
    # Name of the liveliness token m2r/<fleet>/alive/ingest/<id>; empty: the Zenoh session id.
    ingest_id: str = ""
    # Largest payload accepted, bytes; larger ones are rejected as "oversized" (and counted). Zenoh's
    # own [zenoh] max_message_bytes drops larger messages silently before they reach the ingest, so
    # keep this at or below it for the counter to see them.
    max_payload_bytes: int = field(default=4 * MIB, metadata=limits(min=1024, max=1 << 30))
    # A capture_wall_ns more than this far ahead of the ingest's wall clock is "future_timestamp", s.
    future_tolerance_s: float = field(default=5.0, metadata=limits(min=0.0, max=86_400.0))
    # How often the missing seqs of an ended episode are asked for again, s.
    resend_retry_s: float = field(default=1.0, metadata=limits(min=0.01, max=3600.0))
    # How long one resend query waits for the master's replies, s.
    resend_timeout_s: float = field(default=10.0, metadata=limits(min=0.1, max=3600.0))
    # An open episode with no traffic for this long and no liveliness token from its station is aborted
    # (or committed as "recovered" when it was rebuilt from a partial shard after a crash), s.
    abandon_after_s: float = field(default=30.0, metadata=limits(min=0.1, max=86_400.0))
    # An open episode that gets no new message for this long is given up even though its master is
    # alive (its spool cannot fill the gaps); it is committed as aborted with its exact loss, s.
    stall_after_s: float = field(default=600.0, metadata=limits(min=1.0, max=7 * 86_400.0))
    # Target size of one MCAP chunk, bytes (a chunk is the unit a crash can tear).
    chunk_bytes: int = field(default=1 * MIB, metadata=limits(min=1024, max=256 * MIB))
    # Period of the IngestStatus put on m2r/<fleet>/ingest/status, s.
    status_period_s: float = field(default=1.0, metadata=limits(min=0.05, max=3600.0))
    # Live samples the subscriber's channel holds for the writer thread before Zenoh's delivery thread
    # waits (pushing back to the masters): at most this many × max_payload_bytes of memory, ~12 MB at the
    # default stations' mix (0.7 kB a sample). A channel that is seldom full also spares Zenoh's delivery
    # thread a wake-up per sample taken out of it.
    queue_max_samples: int = field(default=16384, metadata=limits(min=64, max=1 << 20))
    # Bytes of resend replies held for the writer thread before Zenoh's delivery thread waits.
    queue_max_bytes: int = field(default=256 * MIB, metadata=limits(min=1 * MIB, max=1 << 36))
    # Nice value of the ingest's own threads: the writer (its one serial stage), the commit threads and the
    # shard I/O threads (every episode's way to its Ack); Zenoh's threads keep the process's. Where the
    # ingest shares its cores (with stations, a router or a trainer on the box) each time these lose a
    # core the pipeline waits (docs/benchmarks.md §2: commit latency under load). Below the process's own
    # nice it needs CAP_SYS_NICE or RLIMIT_NICE (the unit's LimitNICE=); without either they keep the
    # process's priority and the ingest says so at start (a warning when this was set, an info line for
    # the default). 0 with a process at nice 0: leave it.
    nice: int = field(default=-10, metadata=limits(min=-20, max=19))

    def __post_init__(self) -> None:
        for i, station in enumerate(self.stations):
            try:
                check_name("station", station)
            except KeySpaceError as e:
                raise ConfigError(f"ingest.stations[{i}]: {e}") from None
        if self.ingest_id:
            try:
                check_name("ingest_id", self.ingest_id)
            except KeySpaceError as e:
                raise ConfigError(f"ingest.ingest_id: {e}") from None
