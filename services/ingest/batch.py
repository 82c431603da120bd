"""The writer thread's batched path for live samples: the common case checked and stored inline.

`BatchPath.handle_samples` takes one drain of the subscriber's channel. A data or stereo sample with a
known key and encoding, for an open episode whose end is not known yet, carrying a seq newer than any
seen on its stream, is checked and written here, its counters and traffic clocks updated once per batch;
every other sample takes `Ingestor._on_live` (ingestor.py), which applies each rule in full and names the
reason of a reject. tests/ingest/test_batch.py checks both paths store the same.

The per-key cache (`_Route`, at most MAX_ROUTES keys) keeps what parse_stream_key and the stream's schema
said of a key, so the common case parses no key and looks up no schema. A key it remembers is declared to
the network too (Transport.declare_key): Zenoh matches a sample whose key it has not been told of against
every subscription and computes its route afresh; declared, the ingest's receiving threads took half the
CPU (2.2 → 1.2 µs a sample in benchmark 1's burst, measured on this project's 2-core machine).

The loop below is the reference; the ingest runs the same loop compiled (batch_compiled.pyx, built at
install), which reads the header off the wire instead of making Python objects of it: 2.5 → 1.1 µs a
message on a station's mix, measured. Where it was not built (no C compiler), this one runs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, NamedTuple

import zenoh
from google.protobuf.message import DecodeError, Message

from services.common import wire
from services.common.errors import WireError
from services.ingest.counters import Counters
from services.ingest.mcap_records import STREAM_CHANNEL
from services.ingest.validate import HEADER_ONLY_STREAMS, PROTOBUF_MIME, Envelope, Limits, parse_stream_key

try:
    from services.ingest import batch_compiled
except ImportError:  # not built: no C compiler at install (setup.py); the reference loop runs
    batch_compiled = None

if TYPE_CHECKING:
    from services.ingest.ingestor import _Open
    from services.ingest.items import Transport

log = logging.getLogger("m2r.ingest")

MAX_ROUTES = 1 << 14  # demo-stream keys remembered by the hot path (3 per station)


def drain_reference(
    recv: Callable[[], zenoh.Sample | None], max_samples: int, max_bytes: int
) -> tuple[list[tuple[str, zenoh.Encoding, bytes]], int, bool]:
    """What the subscriber's channel holds (`recv`: its try_recv), up to `max_samples` samples or
    `max_bytes` bytes, as handle_samples takes them: (the samples, their bytes, whether a limit cut the
    drain short). `drain` is this, compiled where it was built."""
    batch: list[tuple[str, zenoh.Encoding, bytes]] = []
    nbytes = 0
    while len(batch) < max_samples and nbytes < max_bytes:
        sample = recv()
        if sample is None:
            return batch, nbytes, False
        payload = sample.payload.to_bytes()
        nbytes += len(payload)
        batch.append((str(sample.key_expr), sample.encoding, payload))  # a string only if needed
    return batch, nbytes, True


drain = drain_reference if batch_compiled is None else batch_compiled.drain


class _Route(NamedTuple):
    """What the hot path needs of a demo-stream key that passed parse_stream_key."""

    station: str
    stream: str
    enum: int  # the header's stream value
    channel: int  # the shard channel
    encoding: zenoh.Encoding | None  # the only one the stream accepts (equal objects format equal strings)
    decode: Callable[[bytes], Message] | None  # as decode_for_ingest does: the header, or all of it
    whole: bool  # the shard writer needs the decoded message (stereo frames: their JPEGs)


_SLOW = _Route("", "", -1, -1, None, None, False)  # a key the hot path leaves to _on_live (events, bad keys)
_HOT_STREAMS = (*HEADER_ONLY_STREAMS, "stereo")


class BatchPath:
    """Ingestor's batched path; a base of Ingestor (ingestor.py), which owns the state read here."""

    fleet: str
    counters: Counters
    stored_walls: list[int] | None  # see Ingestor.__init__
    _limits: Limits
    _open: dict[str, _Open]
    _routes: dict[str, _Route]  # key → what the hot path needs of it (MAX_ROUTES at most)
    _wall_ns: Callable[[], int]
    _mono_s: Callable[[], float]
    _on_live: Callable[[str, str, bytes], None]  # the reference path, one sample
    _write_failed: Callable[[_Open, OSError], None]
    transport: Transport

    def handle_samples_reference(self, samples: Sequence[tuple[str, zenoh.Encoding | str, bytes]]) -> None:
        """Live samples, (key, encoding, payload) each, in arrival order: the writer thread's hot path. The
        encoding is the sample's zenoh.Encoding as received (formatting it as a string costs more than the
        rest of taking the sample; a string is taken too) and becomes a string only for `_on_live`.

        A sample is stored here when it passes every rule `_on_live` would apply, checked the cheap way:
        a data or stereo key already accepted (`_routes`), the stream's exact encoding, the size limit, a
        header (decoded as decode_for_ingest would) naming the key's station and stream, an open
        episode whose end is not known, a stamp in (0, now + tolerance], and a seq above every one seen
        on its stream (so not a duplicate, not backwards, and no extent to check). Anything else goes
        through `_on_live`, in order, which decides it rule by rule (tests/ingest/test_batch.py checks
        both paths agree). Counters, the episodes' traffic clocks and the latency probe are updated once
        per batch. `handle_samples` is this loop, compiled where it was built.
        """
        routes, open_ = self._routes, self._open
        max_bytes = self._limits.max_payload_bytes
        latest_ok = self._wall_ns() + self._limits.future_tolerance_ns
        walls = self.stored_walls
        done: dict[_Open, list[int]] = {}  # → [messages, bytes] stored inline, not yet accounted
        for key, encoding, payload in samples:
            route = routes.get(key)
            if route is None:
                route = self._route(key)
            station, stream, enum, channel, route_encoding, decode, whole = route
            if route_encoding == encoding and len(payload) <= max_bytes:
                try:
                    # A new message per sample: parsing into one reused message is ~15 % cheaper but
                    # upb frees an arena only with its message, so the reused one grows with every
                    # parse (+67 MB per 300 k samples; benchmark 2 caught it as unbounded RSS).
                    message = decode(payload)
                    h = message.header
                except DecodeError:
                    h = None
                op = None if h is None else open_.get(h.episode_uid)
                if op is not None:
                    ep = op.episode
                    seqs = ep.streams[stream]
                    seq, wall = h.seq, h.capture_wall_ns
                    if (
                        seq > seqs.max_seen
                        and ep.end_last_seq is None
                        and ep.station == station == h.station
                        and h.stream == enum
                        and 0 < wall <= latest_ok
                        and ep.first_wall_ns is not None
                    ):
                        try:
                            if whole:
                                op.writer.write(stream, payload, message, seq, wall)
                            else:
                                op.writer.add(channel, seq & 0xFFFFFFFF, wall, payload)
                        except OSError as e:
                            self._flush_batch(done)
                            self._write_failed(op, e)
                            continue
                        if seq == seqs.below:  # no gap below it (else it waits above one: SeqSet.add)
                            seqs.below = seq + 1
                        else:
                            seqs.above.add(seq)
                        seqs.max_seen = seq
                        mono = h.capture_mono_ns
                        if wall > ep.last_wall_ns:
                            ep.last_wall_ns = wall
                        elif wall < ep.first_wall_ns:
                            ep.first_wall_ns = wall
                        if mono > ep.last_mono_ns:
                            ep.last_mono_ns = mono
                        elif mono < ep.first_mono_ns:
                            ep.first_mono_ns = mono
                        if walls is not None:
                            walls.append(wall)
                        acc = done.get(op)
                        if acc is None:
                            done[op] = [1, len(payload)]
                        else:
                            acc[0] += 1
                            acc[1] += len(payload)
                        continue
            self._flush_batch(done)
            self._one_live(key, str(encoding), payload)
        self._flush_batch(done)

    handle_samples = handle_samples_reference if batch_compiled is None else batch_compiled.handle_samples
    compiled = batch_compiled is not None  # which loop handle_samples is (the ingest says at start)

    def _one_live(self, key: str, encoding: str, payload: bytes) -> None:
        try:
            self._on_live(key, encoding, payload)
        except Exception:  # a bug must cost one sample, not the rest of its batch; it is logged loudly
            log.exception("internal error handling a sample on %s; the sample is dropped", key)
            self.counters.bump("internal_errors")

    def _flush_batch(self, done: dict[_Open, list[int]]) -> None:
        """Account for the messages handle_samples stored inline (before anything else looks at them)."""
        if not done:
            return
        now = self._mono_s()
        written = []
        for op, (n, nbytes) in done.items():
            ep = op.episode
            ep.bytes_payload += nbytes
            ep.last_traffic_mono_s = ep.last_new_mono_s = now
            written.append((ep.station, n, nbytes))
        self.counters.add_written(written)
        done.clear()

    def _route(self, key: str) -> _Route:
        """The hot path's view of a key (remembered); _SLOW for a key it leaves to _on_live."""
        try:
            station, stream = parse_stream_key(key, self.fleet, self._limits.stations)
        except WireError:
            return _SLOW  # not remembered: names of bad keys are unbounded
        route = _SLOW
        if stream in _HOT_STREAMS:
            schema = wire.schema_name(wire.STREAM_MESSAGES[stream])
            whole = stream not in HEADER_ONLY_STREAMS
            decode = (wire.STREAM_MESSAGES[stream] if whole else Envelope).FromString
            encoding = zenoh.Encoding(f"{PROTOBUF_MIME};{schema}")
            route = _Route(
                station, stream, wire.STREAM_ENUM[stream], STREAM_CHANNEL[stream], encoding, decode, whole
            )
        if len(self._routes) < MAX_ROUTES:
            self._routes[key] = route
            self.transport.declare_key(key)
        return route
