"""The writer thread's logic, with Zenoh kept behind a small `Transport`: accept, dedupe, resend, commit.

Everything here runs on one thread (the service's writer thread), so episode state needs no locks; the
durable steps of a commit may run on commit threads (commit.py), which get an episode's shard writer
only once it has left the open set. It implements the ingest half of docs/delivery.md:

- live samples come in batches (`handle_samples`, one per drain of the subscriber's channel); each is
  validated (validate.py), then dropped as a duplicate, rejected as `seq_backwards`, or written to its
  episode's partial shard (the first message of an unknown episode opens it). The common case is checked
  and stored inline by the batched path (batch.py, a base of Ingestor); every other sample takes
  `_on_live` here, which applies each rule in full and names the reason of a reject;
- once an episode's end (or abort) event is known, its missing seqs are asked from the master's spool
  every `resend_retry_s` (an aborted episode's spool is also probed past the highest seq seen, and it is
  committed once a round brings nothing new);
- complete → metadata, finish, fsync, rename, fsync dir, catalog row, and only then `Ack` (commit.py:
  inline, or on the service's commit threads, whose outcome comes back as a `Committed` item; until then
  the episode is "committing" and its late samples are counted like those of a catalogued one);
- an episode whose station has no liveliness token and no traffic for `abandon_after_s` (while the
  ingest itself is connected) is committed as `aborted` (`recovered` if it was rebuilt after a crash),
  with its exact loss; one that gets no new message for `stall_after_s` is given up the same way;
- a sample for an episode already catalogued is dropped; an end/abort event for one is answered with
  its Ack again (the master re-puts its end until it hears the Ack).

Counted with `Counters.bump`: end_repeats (re-put end/abort events, not duplicates), late_messages
(samples for catalogued or unknown episodes), resend_queries, resend_replies, resend_errors,
write_errors, commit_errors, acks_sent, partials_recovered, orphans_catalogued.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from m2r.v1 import delivery_pb2
from services.common import wire
from services.common.errors import WireError
from services.common.keys import STREAMS
from services.ingest.batch import BatchPath
from services.ingest.catalog import Catalog, CatalogError, EpisodeRecord
from services.ingest.commit import (
    CommitContext,
    CommitJob,
    CommitPool,
    Committed,
    ack_bytes,
    build_record,
    make_durable,
    record_of_finished_shard,
)
from services.ingest.counters import Counters, RejectLog
from services.ingest.episode import Episode
from services.ingest.items import Alive, Live, QueryDone, Reply, Transport
from services.ingest.recovery import recover_all, remove_temporaries
from services.ingest.settings import IngestSettings
from services.ingest.shard_writer import FINAL_SUFFIX, ShardWriter, final_path, partial_path
from services.ingest.validate import Accepted, Limits, validate_live, validate_reply

log = logging.getLogger("m2r.ingest")

MAX_RANGES_PER_QUERY = 4096
REACK_INTERVAL_S = 1.0
CONNECTIVITY_CHECK_S = 0.5


@dataclass(eq=False)  # hashed by identity (handle_samples keys its per-batch counts by it)
class _Open:
    """An open episode: its state, its partial shard and its resend rounds."""

    episode: Episode
    writer: ShardWriter
    outstanding: dict[str, tuple[int, float]] = field(default_factory=dict)  # stream → (query id, sent)
    next_resend_s: float = 0.0
    round_new: int = 0  # new messages the current resend round brought


class Ingestor(BatchPath):
    def __init__(
        self,
        settings: IngestSettings,
        fleet: str,
        home: Path,
        transport: Transport,
        counters: Counters,
        *,
        ingest_id: str,
        wall_ns: Callable[[], int] = time.time_ns,
        mono_s: Callable[[], float] = time.monotonic,
        post_committed: Callable[[Committed], object] | None = None,
    ) -> None:
        """`post_committed` given: commits run on a CommitPool, which hands each outcome to it (the
        service puts it in the writer thread's inbox, and it comes back through `handle`); None: commits
        run inline."""
        self.settings = settings
        self.fleet = fleet
        self.home = home
        self.shards_dir = home / "shards"
        self.transport = transport
        self.counters = counters
        self.ingest_id = ingest_id
        self._wall_ns = wall_ns
        self._mono_s = mono_s
        self._limits = Limits(
            max_payload_bytes=settings.max_payload_bytes,
            future_tolerance_ns=int(settings.future_tolerance_s * 1e9),
            stations=frozenset(settings.stations),
        )
        self._reject_log = RejectLog(log)
        self._open: dict[str, _Open] = {}
        self._closed: dict[str, tuple[str, str, str]] = {}  # uid → (station, status, sha256)
        self._committing: dict[str, str] = {}  # uid → station, handed to the commit threads
        self._routes = {}  # batch.py's per-key cache
        self._post_committed = post_committed
        self._commit_ctx = CommitContext(home, transport, counters, wall_ns, mono_s)
        self._commit_pool: CommitPool | None = None
        # Set to a list by a measuring harness (bench/ingest_proc.py): every live message stored gets its
        # capture_wall_ns appended, once its batch is written.
        self.stored_walls: list[int] | None = None
        self._last_ack_s: dict[str, float] = {}
        self._alive: dict[str, bool] = {}
        self._alive_seen_s: dict[str, float] = {}
        self._query_ids = itertools.count(1)
        self._catalog: Catalog | None = None
        self._started_s = mono_s()
        self._connected = True
        self._reconnected_s = self._started_s
        self._next_connectivity_s = 0.0

    # -- life cycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the catalog, catalogue finished shards without a row, recover every partial shard."""
        self.shards_dir.mkdir(parents=True, exist_ok=True)
        self._catalog = Catalog.open(self.home)
        self._closed = self._catalog.known_episodes()
        for path in remove_temporaries(self.shards_dir):
            log.warning("removed %s, left by an interrupted recovery (its partial is intact)", path)
        for path in sorted(self.shards_dir.glob(f"*/*{FINAL_SUFFIX}")):
            uid = path.name[: -len(FINAL_SUFFIX)]
            if uid not in self._closed:
                self._catalogue_orphan(path.parent.name, uid, path)
        for episode, writer in recover_all(
            self.shards_dir, set(self._closed), self.settings.chunk_bytes, self._mono_s()
        ):
            self._open[episode.uid] = _Open(episode, writer)
            self.counters.add(episode.station, "episodes_open")
            self.counters.bump("partials_recovered")
        if self._post_committed is not None:
            self._commit_pool = CommitPool(self._commit_ctx, self._post_committed)

    @property
    def commit_thread_native_ids(self) -> list[int]:
        return list(self._commit_pool.native_ids) if self._commit_pool is not None else []

    def shutdown(self) -> None:
        """Stop without finishing anything: open episodes stay `.partial` for the next start's recovery.

        Commits already decided are completed (and acked) first."""
        if self._commit_pool is not None:
            self._commit_pool.close()
            self._commit_pool = None
        for op in self._open.values():
            try:
                op.writer.close()
            except OSError as e:
                log.error("closing %s: %s", op.writer.path, e)
        self._open.clear()
        if self._catalog is not None:
            self._catalog.close()
            self._catalog = None

    @property
    def open_episodes(self) -> dict[str, Episode]:
        return {uid: op.episode for uid, op in self._open.items()}

    # -- items --------------------------------------------------------------------------------------
    def handle(self, item: Live | Reply | QueryDone | Alive | Committed) -> None:
        if isinstance(item, Live):
            self.handle_samples(((item.key, item.encoding, item.payload),))  # batch.py
        elif isinstance(item, Reply):
            self._on_reply(item)
        elif isinstance(item, QueryDone):
            self._on_query_done(item)
        elif isinstance(item, Alive):
            self._alive[item.station] = item.alive
            self._alive_seen_s[item.station] = self._mono_s()
        elif isinstance(item, Committed):
            self._on_committed(item)

    def _reject(self, error: WireError, station: str | None) -> None:
        self.counters.reject(error.reason, station)
        self._reject_log(error.reason, station, str(error))

    def _on_live(self, key: str, encoding: str, payload: bytes) -> None:
        """One live sample, every rule applied in full (the reference path)."""
        try:
            accepted = validate_live(key, encoding, payload, self._wall_ns(), self.fleet, self._limits)
        except WireError as e:
            # A station that is not accepted gets no counters of its own (names are unbounded).
            self._reject(e, None if e.reason in ("unknown_station", "unknown_stream") else _station_of(key))
            return
        uid, station = accepted.episode_uid, accepted.station
        if uid in self._closed or uid in self._committing:
            self._on_closed_episode(accepted)
            return
        op = self._open.get(uid) or self._open_episode(station, uid)
        if op is None:
            return
        ep = op.episode
        if ep.station != station:
            self._reject(
                WireError(f"episode {uid} belongs to station {ep.station!r}", "header_mismatch"), station
            )
            return
        now = self._mono_s()
        ep.last_traffic_mono_s = now
        stream, seq = accepted.stream, accepted.seq
        if ep.is_duplicate(stream, seq):
            if ep.is_end_event(stream, seq):
                ep.end_repeats += 1
                self.counters.bump("end_repeats")
            else:
                ep.duplicates += 1
                self.counters.add(station, "duplicates_dropped")
            return
        try:
            ep.check_live_order(stream, seq)
            ep.check_extent(stream, seq)
        except WireError as e:
            self._reject(e, station)
            return
        self._store(op, accepted, live=True)

    def _on_reply(self, item: Reply) -> None:
        op = self._open.get(item.episode_uid)
        if op is None or op.episode.station != item.station:
            self.counters.bump("late_messages")
            return
        if item.error:
            self.counters.bump("resend_errors")
            log.warning(
                "resend of %s %s %s answered with an error: %s",
                item.station,
                item.episode_uid,
                item.stream,
                item.error,
            )
            return
        try:
            accepted = validate_reply(
                item.station,
                item.stream,
                item.episode_uid,
                item.encoding,
                item.payload,
                self._wall_ns(),
                self._limits,
            )
        except WireError as e:
            self._reject(e, item.station)
            return
        ep = op.episode
        ep.last_traffic_mono_s = self._mono_s()
        self.counters.bump("resend_replies")
        if ep.is_duplicate(accepted.stream, accepted.seq):
            ep.duplicates += 1
            self.counters.add(item.station, "duplicates_dropped")
            return
        try:
            ep.check_extent(accepted.stream, accepted.seq)
        except WireError as e:
            self._reject(e, item.station)
            return
        op.round_new += 1
        self._store(op, accepted)

    def _on_query_done(self, item: QueryDone) -> None:
        op = self._open.get(item.episode_uid)
        if op is None:
            return
        sent = op.outstanding.get(item.stream)
        if sent is None or sent[0] != item.query_id:
            return
        del op.outstanding[item.stream]
        if not op.outstanding:
            self._round_finished(op)

    def _round_finished(self, op: _Open) -> None:
        ep = op.episode
        if ep.ended == "abort" and op.round_new == 0 and item_in_open(self._open, op):
            self._commit(op, "aborted", ep.abort_reason or "aborted by its master")
            return
        op.round_new = 0

    def _on_closed_episode(self, accepted: Accepted) -> None:
        """A sample of an episode catalogued, or being committed (no Ack yet: it follows the commit)."""
        closed = self._closed.get(accepted.episode_uid)
        station = closed[0] if closed is not None else self._committing[accepted.episode_uid]
        if station != accepted.station:
            self._reject(
                WireError(
                    f"episode {accepted.episode_uid} belongs to station {station!r}", "header_mismatch"
                ),
                accepted.station,
            )
            return
        self.counters.bump("late_messages")
        if (
            closed is not None
            and accepted.stream == "events"
            and accepted.message.WhichOneof("kind") in ("end", "abort")
        ):
            now = self._mono_s()
            if now - self._last_ack_s.get(accepted.episode_uid, -1e9) >= REACK_INTERVAL_S:
                self._ack(station, accepted.episode_uid, closed[1], closed[2])

    # -- storing ------------------------------------------------------------------------------------
    def _open_episode(self, station: str, uid: str) -> _Open | None:
        final = final_path(self.shards_dir, station, uid)
        if final.exists():  # committed, but its catalog row was never written (a crash in between)
            self._catalogue_orphan(station, uid, final)
            return None
        try:
            writer = ShardWriter(
                partial_path(self.shards_dir, station, uid), chunk_bytes=self.settings.chunk_bytes
            )
        except OSError as e:
            log.error("cannot open a shard for %s %s: %s", station, uid, e)
            self.counters.bump("write_errors")
            return None
        op = _Open(Episode(station, uid, self._mono_s()), writer)
        self._open[uid] = op
        self.counters.add(station, "episodes_open")
        log.info("episode %s of %s opened: %s", uid, station, writer.path)
        return op

    def _store(self, op: _Open, accepted: Accepted, *, live: bool = False) -> None:
        ep = op.episode
        stream, seq = accepted.stream, accepted.seq
        try:
            op.writer.write(stream, accepted.payload, accepted.message, seq, accepted.capture_wall_ns)
        except OSError as e:
            self._write_failed(op, e)
            return
        if live and self.stored_walls is not None:
            self.stored_walls.append(accepted.capture_wall_ns)
        ep.store(
            stream,
            seq,
            accepted.message,
            accepted.capture_wall_ns,
            accepted.capture_mono_ns,
            len(accepted.payload),
        )
        ep.last_new_mono_s = self._mono_s()
        self.counters.add(ep.station, "messages_written")
        self.counters.add(ep.station, "bytes_written", len(accepted.payload))
        if ep.ended == "end" and ep.is_complete():
            self._commit(op, "committed")
        elif ep.ended == "abort" and ep.end_last_seq is not None and ep.is_complete():
            self._commit(op, "aborted", ep.abort_reason or "aborted by its master")

    def _write_failed(self, op: _Open, error: OSError) -> None:
        log.error("writing %s failed: %s; the episode is dropped unacknowledged", op.writer.path, error)
        self.counters.bump("write_errors")
        self._drop(op)

    def _drop(self, op: _Open) -> None:
        """Forget an episode without acking it (its spool stays with the master; its partial on disk)."""
        self._open.pop(op.episode.uid, None)
        self.counters.add(op.episode.station, "episodes_open", -1)
        try:
            op.writer.close()
        except OSError as e:
            log.error("closing %s: %s", op.writer.path, e)

    # -- timing rules -------------------------------------------------------------------------------
    def tick(self) -> None:
        """Resend rounds, abandoning and stalling; call it a few times per second."""
        now = self._mono_s()
        if now >= self._next_connectivity_s:
            self._next_connectivity_s = now + CONNECTIVITY_CHECK_S
            connected = self.transport.is_connected()
            if connected and not self._connected:
                self._reconnected_s = now
                log.info("connected to a router again")
            elif not connected and self._connected:
                log.warning("no router reachable: no episode is abandoned until it is back")
            self._connected = connected
        for op in list(self._open.values()):
            ep = op.episode
            for stream, (_, sent_s) in list(op.outstanding.items()):
                if now - sent_s > self.settings.resend_timeout_s + 5.0:  # the query never finished
                    del op.outstanding[stream]
                    if not op.outstanding:
                        self._round_finished(op)
            if ep.uid not in self._open:
                continue
            if ep.ended and not op.outstanding and now >= op.next_resend_s:
                self._resend_round(op, now)
            if self._connected and not self._alive.get(ep.station, False):
                quiet_since = max(
                    ep.last_traffic_mono_s, self._alive_seen_s.get(ep.station, 0.0), self._reconnected_s
                )
                if now - quiet_since >= self.settings.abandon_after_s:
                    status = "recovered" if ep.recovered and ep.ended != "abort" else "aborted"
                    self._commit(
                        op, status, f"abandoned: no traffic and no master for {now - quiet_since:.1f} s"
                    )
                    continue
            if self._connected and now - ep.last_new_mono_s >= self.settings.stall_after_s:
                self._commit(op, "aborted", f"stalled: nothing new for {now - ep.last_new_mono_s:.1f} s")

    def _resend_round(self, op: _Open, now: float) -> None:
        ep = op.episode
        op.round_new = 0
        op.next_resend_s = now + self.settings.resend_retry_s
        for stream in STREAMS:
            ranges = ep.resend_ranges(stream, MAX_RANGES_PER_QUERY)
            if not ranges:
                continue
            self.counters.add(ep.station, "gaps_requested", ep.note_requested(stream, ranges))
            request = delivery_pb2.ResendRequest(
                station=ep.station,
                episode_uid=ep.uid,
                stream=wire.STREAM_ENUM[stream],
                ranges=[delivery_pb2.SeqRange(first=a, last=b) for a, b in ranges],
            )
            query_id = next(self._query_ids)
            op.outstanding[stream] = (query_id, now)
            self.counters.bump("resend_queries")
            self.transport.request_resend(ep.station, ep.uid, stream, request.SerializeToString(), query_id)

    # -- committing ---------------------------------------------------------------------------------
    def _commit(self, op: _Open, status: str, reason: str = "") -> None:
        """The episode is closed: it leaves the open set and its durable steps run (commit.py)."""
        ep = op.episode
        record = build_record(ep, status, reason, ingest_id=self.ingest_id, committed_wall_ns=self._wall_ns())
        job = CommitJob(op.writer, record, final_path(self.shards_dir, ep.station, ep.uid))
        self._open.pop(ep.uid, None)
        self.counters.add(ep.station, "episodes_open", -1)
        self._committing[ep.uid] = ep.station
        if self._commit_pool is not None:
            self._commit_pool.submit(job)
        else:
            self._on_committed(make_durable(job, self._catalog, self._commit_ctx))

    def _on_committed(self, done: Committed) -> None:
        self._committing.pop(done.episode_uid, None)
        if done.sha256:
            self._closed[done.episode_uid] = (done.station, done.status, done.sha256)
            self._last_ack_s[done.episode_uid] = done.acked_mono_s

    def _insert(self, record: EpisodeRecord) -> bool:
        try:
            self._catalog.insert(record)
        except CatalogError as e:
            log.error("%s; the shard %s is kept and will be catalogued from its metadata", e, record.path)
            self.counters.bump("commit_errors")
            return False
        self._closed[record.episode_uid] = (record.station, record.status, record.sha256)
        return True

    def _ack(self, station: str, uid: str, status: str, sha256: str) -> None:
        self.transport.publish_ack(station, ack_bytes(station, uid, status, sha256, self._wall_ns()))
        self._last_ack_s[uid] = self._mono_s()
        self.counters.bump("acks_sent")

    def _catalogue_orphan(self, station: str, uid: str, path: Path) -> None:
        """A finished shard with no catalog row (killed between rename and insert): add the row now."""
        try:
            record = record_of_finished_shard(path, self.home, station, uid)
        except (CatalogError, OSError) as e:
            log.error("shard %s has no catalog row and cannot be catalogued: %s", path, e)
            self.counters.bump("commit_errors")
            return
        if self._insert(record):
            self.counters.bump("orphans_catalogued")
            log.warning("catalogued %s from its metadata (its row was missing)", path)


def item_in_open(open_: dict[str, _Open], op: _Open) -> bool:
    return open_.get(op.episode.uid) is op


def _station_of(key: str) -> str | None:
    parts = key.split("/")
    return parts[3] if len(parts) >= 4 else None
