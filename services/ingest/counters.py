"""What the ingest counts, the IngestStatus built from it, and rate-limited logging of rejects.

The writer thread updates the counters; any thread may take a `snapshot()` (tests, the dashboard) or
the IngestStatus that the service puts on m2r/<fleet>/ingest/status.
"""

from __future__ import annotations

import collections
import copy
import logging
import threading
import time
from dataclasses import dataclass, field

from m2r.v1 import ingest_pb2

STATION_FIELDS: tuple[str, ...] = (
    "episodes_open",
    "episodes_committed",
    "episodes_aborted",
    "episodes_recovered",
    "messages_written",
    "duplicates_dropped",
    "gaps_requested",
    "messages_lost",
)


@dataclass
class StationCounts:
    episodes_open: int = 0
    episodes_committed: int = 0
    episodes_aborted: int = 0
    episodes_recovered: int = 0
    messages_written: int = 0
    duplicates_dropped: int = 0
    gaps_requested: int = 0
    messages_lost: int = 0
    bytes_written: int = 0
    rejected: collections.Counter = field(default_factory=collections.Counter)


@dataclass
class Snapshot:
    stations: dict[str, StationCounts]
    rejected: collections.Counter  # reason → samples, all stations (and unparseable keys)
    events: collections.Counter  # everything else the ingest counts, by name (see Counters.bump)
    bytes_written: int


class Counters:
    """Thread-safe counters. Names counted with `bump` (documented in ingestor.py and service.py):
    end_repeats, late_messages, resend_queries, resend_replies, resend_errors, write_errors,
    commit_errors, acks_sent, partials_recovered, orphans_catalogued, internal_errors."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._stations: dict[str, StationCounts] = {}
        self._rejected: collections.Counter = collections.Counter()
        self._events: collections.Counter = collections.Counter()
        self._bytes_written = 0

    def _station(self, station: str) -> StationCounts:
        counts = self._stations.get(station)
        if counts is None:
            counts = self._stations[station] = StationCounts()
        return counts

    def reject(self, reason: str, station: str | None = None) -> None:
        with self._lock:
            self._rejected[reason] += 1
            if station is not None:
                self._station(station).rejected[reason] += 1

    def add(self, station: str, name: str, n: int = 1) -> None:
        with self._lock:
            counts = self._station(station)
            setattr(counts, name, getattr(counts, name) + n)
            if name == "bytes_written":
                self._bytes_written += n

    def add_written(self, written: list[tuple[str, int, int]]) -> None:
        """messages_written and bytes_written of several stations, (station, messages, bytes) each, under
        one lock (a batch's worth)."""
        with self._lock:
            for station, messages, nbytes in written:
                counts = self._station(station)
                counts.messages_written += messages
                counts.bytes_written += nbytes
                self._bytes_written += nbytes

    def bump(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._events[name] += n

    def snapshot(self) -> Snapshot:
        with self._lock:
            return Snapshot(
                copy.deepcopy(self._stations),
                collections.Counter(self._rejected),
                collections.Counter(self._events),
                self._bytes_written,
            )

    def to_status(self, ingest_id: str, now_wall_ns: int) -> ingest_pb2.IngestStatus:
        snap = self.snapshot()
        status = ingest_pb2.IngestStatus(
            ingest_id=ingest_id, stamp_wall_ns=now_wall_ns, bytes_written=snap.bytes_written
        )
        for station in sorted(snap.stations):
            counts = snap.stations[station]
            status.stations.add(station=station, **{f: getattr(counts, f) for f in STATION_FIELDS})
        for reason, n in snap.rejected.items():
            status.rejected[reason] = n
        return status


class RejectLog:
    """Logs a reject at most once per `interval_s` per (reason, station), saying how many it held back."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._log = logger
        self._interval_s = interval_s
        self._last: dict[tuple[str, str], float] = {}
        self._held: collections.Counter = collections.Counter()

    def __call__(self, reason: str, station: str | None, message: str) -> None:
        key = (reason, station or "?")
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self._interval_s:
            self._held[key] += 1
            return
        held = self._held.pop(key, 0)
        self._last[key] = now
        more = f" (+{held} more since the last report)" if held else ""
        self._log.warning(
            "rejected [%s] from %s: %s%s", reason, station or "an unknown station", message, more
        )
