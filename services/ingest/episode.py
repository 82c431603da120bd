"""Per-episode state: which seqs of each stream are stored, the episode's extent, gaps and completeness.

Pure bookkeeping, no I/O: services/ingest/ingestor.py feeds it accepted messages and asks it what to
request from the master's spool and whether the episode is complete.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

from google.protobuf.message import Message

from m2r.v1 import events_pb2
from services.common import wire
from services.common.errors import WireError
from services.common.keys import STREAMS

# An aborted episode whose abort event states no extent: its spool is probed this far past the highest seq.
TAIL_PROBE = 1 << 16


class SeqSet:
    """The set of seqs stored for one stream: a contiguous prefix [0, below) plus the ones above it.

    Memory grows with the out-of-order seqs only, so a bogus huge seq costs one entry, not a bitmap.
    """

    __slots__ = ("above", "below", "max_seen")

    def __init__(self) -> None:
        self.below = 0
        self.above: set[int] = set()
        self.max_seen = -1

    def __contains__(self, seq: int) -> bool:
        return seq < self.below or seq in self.above

    def __len__(self) -> int:
        return self.below + len(self.above)

    def add(self, seq: int) -> bool:
        """Add `seq`; False if it was already there."""
        if seq in self:
            return False
        if seq == self.below:
            self.below += 1
            while self.below in self.above:
                self.above.remove(self.below)
                self.below += 1
        else:
            self.above.add(seq)
        self.max_seen = max(self.max_seen, seq)
        return True

    def missing(self, last: int) -> list[tuple[int, int]]:
        """Inclusive ranges of seqs in [0, last] not in the set, merged, in order."""
        ranges = []
        start = self.below
        for seq in sorted(s for s in self.above if s <= last):
            if seq > start:
                ranges.append((start, seq - 1))
            start = seq + 1
        if start <= last:
            ranges.append((start, last))
        return ranges

    def count_upto(self, last: int) -> int:
        """How many stored seqs lie in [0, last]."""
        if last < self.below:
            return last + 1
        return self.below + sum(1 for s in self.above if s <= last)


def range_count(ranges: list[tuple[int, int]]) -> int:
    return sum(last - first + 1 for first, last in ranges)


class RangeSet:
    """Disjoint inclusive ranges, merged on insert; sizes are computed, never enumerated."""

    __slots__ = ("ranges",)

    def __init__(self) -> None:
        self.ranges: list[tuple[int, int]] = []

    def __len__(self) -> int:
        return range_count(self.ranges)

    def add(self, first: int, last: int) -> int:
        """Add [first, last]; returns how many of its seqs were not in the set yet."""
        before = len(self)
        merged = []
        for lo, hi in self.ranges:
            if hi < first - 1 or lo > last + 1:
                merged.append((lo, hi))
            else:
                first, last = min(first, lo), max(last, hi)
        merged.append((first, last))
        merged.sort()
        self.ranges = merged
        return len(self) - before


@dataclass
class Subtask:
    subtask: str  # e.g. "SUBTASK_GRASP_CAP"
    capture_wall_ns: int
    capture_mono_ns: int
    seq: int


@dataclass
class Episode:
    """One episode of one station, from its first message to its commit."""

    station: str
    uid: str
    opened_mono_s: float
    recovered: bool = False  # rebuilt from a partial shard after an ingest restart
    streams: dict[str, SeqSet] = field(default_factory=lambda: {s: SeqSet() for s in STREAMS})
    # Extent from the end event: stream → last_seq (None for a stream the end says sent nothing).
    end_last_seq: dict[str, int | None] | None = None
    ended: str = ""  # "", "end" or "abort"
    end_seq: int = -1  # seq of the end/abort event on the events stream
    abort_reason: str = ""
    task_success: bool | None = None
    # From the start event.
    task: str = ""
    bottle: str = ""
    rig: str = ""
    seed: int | None = None
    calibration_version: str = ""
    subtasks: list[Subtask] = field(default_factory=list)
    # Capture-time extent of what is stored.
    first_wall_ns: int | None = None
    last_wall_ns: int | None = None
    first_mono_ns: int | None = None
    last_mono_ns: int | None = None
    # Counters.
    duplicates: int = 0
    end_repeats: int = 0
    recovered_messages: int = 0
    requested: dict[str, RangeSet] = field(default_factory=lambda: {s: RangeSet() for s in STREAMS})
    resend_queries: int = 0
    bytes_payload: int = 0
    # Clocks (monotonic, s) the ingestor uses for its timing rules.
    last_traffic_mono_s: float = 0.0
    last_new_mono_s: float = 0.0

    def __post_init__(self) -> None:
        self.last_traffic_mono_s = self.last_new_mono_s = self.opened_mono_s

    # -- receiving ----------------------------------------------------------------------------------
    def is_duplicate(self, stream: str, seq: int) -> bool:
        return seq in self.streams[stream]

    def check_live_order(self, stream: str, seq: int) -> None:
        """A new live seq below the highest seen is `seq_backwards`: it is fetched from the spool instead."""
        top = self.streams[stream].max_seen
        if seq < top:
            raise WireError(
                f"{self.station} {stream} seq {seq} arrived live after seq {top} (episode {self.uid}); "
                "it will be fetched from the spool",
                "seq_backwards",
            )

    def check_extent(self, stream: str, seq: int) -> None:
        """Once the end is known, a seq beyond the stream's last one breaks the header contract."""
        if self.end_last_seq is None:
            return
        last = self.end_last_seq.get(stream)
        if last is None or seq > last:
            raise WireError(
                f"{self.station} {stream} seq {seq} is beyond the end event's last seq {last} "
                f"(episode {self.uid})",
                "header_mismatch",
            )

    def store(self, stream: str, seq: int, message: Message, wall_ns: int, mono_ns: int, size: int) -> bool:
        """Record a message as stored; returns False (and counts nothing) if it already was."""
        if not self.streams[stream].add(seq):
            return False
        self.bytes_payload += size
        self.first_wall_ns = wall_ns if self.first_wall_ns is None else min(self.first_wall_ns, wall_ns)
        self.last_wall_ns = wall_ns if self.last_wall_ns is None else max(self.last_wall_ns, wall_ns)
        self.first_mono_ns = mono_ns if self.first_mono_ns is None else min(self.first_mono_ns, mono_ns)
        self.last_mono_ns = mono_ns if self.last_mono_ns is None else max(self.last_mono_ns, mono_ns)
        if stream == "events":
            self._on_event(message)
        return True

    def _on_event(self, event: events_pb2.EpisodeEvent) -> None:
        kind = event.WhichOneof("kind")
        h = event.header
        if kind == "start":
            s = event.start
            self.task, self.bottle, self.rig = s.task, s.bottle, s.rig
            self.seed, self.calibration_version = s.seed, s.calibration_version
        elif kind == "subtask":
            name = (
                events_pb2.Subtask.Name(event.subtask.subtask)
                if event.subtask.subtask in (events_pb2.Subtask.values())
                else str(event.subtask.subtask)
            )
            self.subtasks.append(Subtask(name, h.capture_wall_ns, h.capture_mono_ns, h.seq))
            self.subtasks.sort(key=lambda s: s.seq)
        elif kind == "end" and not self.ended:
            self.end_last_seq = self._extent(event.end.streams, h.seq)
            self.ended, self.end_seq = "end", h.seq
            self.task_success = event.end.task_success
        elif kind == "abort" and not self.ended:
            self.ended, self.end_seq = "abort", h.seq
            self.abort_reason = event.abort.reason
            if event.abort.streams:  # the master said what its spool holds: the extent is exact
                self.end_last_seq = self._extent(event.abort.streams, h.seq)

    @staticmethod
    def _extent(counts, closing_seq: int) -> dict[str, int | None]:
        """Last seq per stream from an end/abort event's StreamCount list (None: the stream sent nothing)."""
        extent: dict[str, int | None] = {s: None for s in STREAMS}
        for count in counts:
            name = wire.STREAM_NAME.get(count.stream)
            if name is not None:
                extent[name] = count.last_seq if count.count > 0 else None
        extent["events"] = max(closing_seq, extent["events"] if extent["events"] is not None else -1)
        return extent

    def is_end_event(self, stream: str, seq: int) -> bool:
        return stream == "events" and self.ended != "" and seq == self.end_seq

    # -- what is missing ----------------------------------------------------------------------------
    def known_last(self, stream: str) -> int | None:
        """Last seq of `stream` as far as known: the end event's, else the highest seen (None: nothing)."""
        if self.end_last_seq is not None:
            return self.end_last_seq.get(stream)
        if stream == "events" and self.ended == "abort":
            return max(self.end_seq, self.streams[stream].max_seen)
        top = self.streams[stream].max_seen
        return top if top >= 0 else None

    def missing(self, stream: str) -> list[tuple[int, int]]:
        last = self.known_last(stream)
        return [] if last is None else self.streams[stream].missing(last)

    def resend_ranges(self, stream: str, max_ranges: int) -> list[tuple[int, int]]:
        """Ranges to ask the spool for: the gaps, plus (aborted episodes) a probe past the highest seq."""
        ranges = self.missing(stream)[:max_ranges]
        if self.ended == "abort" and stream != "events" and len(ranges) < max_ranges:
            top = self.streams[stream].max_seen
            ranges.append((top + 1, top + TAIL_PROBE))
        return ranges

    def note_requested(self, stream: str, ranges: list[tuple[int, int]]) -> int:
        """Remember which gap seqs were asked for; returns how many were asked for the first time."""
        last = self.known_last(stream)
        new = 0
        for first, end in ranges:
            if last is None or first > last:
                continue  # the tail probe of an aborted episode is not a known gap
            new += self.requested[stream].add(first, min(end, last))
        self.resend_queries += 1
        return new

    def gaps_requested(self) -> int:
        return sum(len(s) for s in self.requested.values())

    def is_complete(self) -> bool:
        """The end event is known and every stream holds every seq in [0, last_seq]."""
        if self.end_last_seq is None:
            return False
        # [0, last] is all stored exactly when the contiguous prefix [0, below) reaches past last.
        return all(last is None or self.streams[s].below > last for s, last in self.end_last_seq.items())

    # -- the record of what happened ----------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        return {s: len(self.streams[s]) for s in STREAMS}

    def expected(self) -> dict[str, int | None]:
        """Messages each stream should hold: from the end event, else unknown (None)."""
        if self.end_last_seq is None:
            return {s: None for s in STREAMS}
        return {s: (0 if last is None else last + 1) for s, last in self.end_last_seq.items()}

    def lost(self) -> dict[str, int]:
        """Seqs known to exist that are not stored: below the end's last seq, else below the highest seen."""
        return {s: range_count(self.missing(s)) for s in STREAMS}

    def messages(self) -> int:
        return sum(self.counts().values())


def merge_ranges(seqs: list[int]) -> list[tuple[int, int]]:
    """Sorted inclusive ranges covering `seqs` (used by tests and tools)."""
    out = []
    for _, group in itertools.groupby(enumerate(sorted(set(seqs))), key=lambda p: p[1] - p[0]):
        items = [s for _, s in group]
        out.append((items[0], items[-1]))
    return out
