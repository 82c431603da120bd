"""Committing: an episode → its catalog record; the durable steps and the Ack, inline or on threads.

The steps of a commit, in the order docs/delivery.md fixes (`make_durable`): finish the shard (metadata,
summary), fsync, rename to `.mcap`, fsync the directory, insert the catalog row, and only then publish the
Ack. The writer thread decides the commit and hands the episode's ShardWriter over (`CommitJob`); the
service runs the steps on a `CommitPool` (a few threads: episodes commit side by side), so the writer
thread never waits for a disk flush; the outcome comes back to the writer thread as a `Committed` item.
Without a pool (tests driving the Ingestor directly) the steps run inline, before `Ingestor.handle`
returns.

Also: a finished shard without a row (a crash between rename and insert) → its record from the metadata.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from m2r.v1 import delivery_pb2
from services.common.keys import STREAMS
from services.ingest.catalog import (
    Catalog,
    CatalogError,
    EpisodeRecord,
    StreamRecord,
    record_from_metadata,
    record_to_metadata,
)
from services.ingest.counters import Counters
from services.ingest.episode import Episode
from services.ingest.items import Transport
from services.ingest.shard_reader import salvage_chunks
from services.ingest.shard_writer import ShardWriter

log = logging.getLogger("m2r.ingest")

STATUS_ENUM = {
    "committed": delivery_pb2.EpisodeStatus.EPISODE_STATUS_COMMITTED,
    "aborted": delivery_pb2.EpisodeStatus.EPISODE_STATUS_ABORTED,
    "recovered": delivery_pb2.EpisodeStatus.EPISODE_STATUS_RECOVERED,
}


@dataclass
class CommitJob:
    """An episode the writer thread has closed: its shard writer and its record (file fields unset)."""

    writer: ShardWriter
    record: EpisodeRecord
    final: Path


@dataclass(frozen=True)
class Committed:
    """The outcome of a CommitJob for the writer thread; sha256 empty: it failed (logged, counted, no Ack)."""

    station: str
    episode_uid: str
    status: str
    sha256: str = ""
    acked_mono_s: float = 0.0


def ack_bytes(station: str, uid: str, status: str, sha256: str, wall_ns: int) -> bytes:
    return delivery_pb2.Ack(
        station=station,
        episode_uid=uid,
        status=STATUS_ENUM[status],
        shard_sha256=sha256,
        ack_wall_ns=wall_ns,
    ).SerializeToString()


@dataclass(frozen=True)
class CommitContext:
    """What the durable steps need besides the job: where, the catalog, the network, counters, clocks."""

    home: Path
    transport: Transport
    counters: Counters
    wall_ns: Callable[[], int] = time.time_ns
    mono_s: Callable[[], float] = time.monotonic


def make_durable(
    job: CommitJob, catalog: Catalog, ctx: CommitContext, insert_lock: threading.Lock | None = None
) -> Committed:
    """finish → fsync → rename → fsync dir (ShardWriter.finish) → catalog row → Ack; never raises."""
    record, counters = job.record, ctx.counters
    failed = Committed(record.station, record.episode_uid, record.status)
    try:
        shard = job.writer.finish(record_to_metadata(record), job.final)
    except OSError as e:
        log.error("committing %s failed: %s; the episode stays unacknowledged", job.writer.path, e)
        counters.bump("commit_errors")
        try:
            job.writer.close()
        except OSError as e2:
            log.error("closing %s: %s", job.writer.path, e2)
        return failed
    record.bytes, record.sha256 = shard.size_bytes, shard.sha256
    record.path = str(job.final.relative_to(ctx.home))
    try:
        with insert_lock or contextlib.nullcontext():
            catalog.insert(record)
    except CatalogError as e:
        log.error("%s; the shard %s is kept and will be catalogued from its metadata", e, record.path)
        counters.bump("commit_errors")
        return failed
    counters.add(record.station, f"episodes_{record.status}")
    counters.add(record.station, "messages_lost", record.lost)
    log_commit(record)
    ack = ack_bytes(record.station, record.episode_uid, record.status, shard.sha256, ctx.wall_ns())
    ctx.transport.publish_ack(record.station, ack)
    counters.bump("acks_sent")
    return Committed(record.station, record.episode_uid, record.status, shard.sha256, ctx.mono_s())


def build_record(
    ep: Episode, status: str, reason: str, *, ingest_id: str, committed_wall_ns: int
) -> EpisodeRecord:
    """The catalog record of `ep` as it is committed with `status`; file fields are filled in later."""
    lost = ep.lost()
    expected = ep.expected()
    counts = ep.counts()
    return EpisodeRecord(
        episode_uid=ep.uid,
        station=ep.station,
        status=status,
        messages=sum(counts.values()),
        bytes=0,
        sha256="",
        path="",
        committed_wall_ns=committed_wall_ns,
        task=ep.task,
        bottle=ep.bottle,
        rig=ep.rig,
        seed=ep.seed,
        calibration_version=ep.calibration_version,
        task_success=ep.task_success,
        abort_reason="" if status == "committed" else (ep.abort_reason or reason),
        start_wall_ns=ep.first_wall_ns,
        end_wall_ns=ep.last_wall_ns,
        start_mono_ns=ep.first_mono_ns,
        end_mono_ns=ep.last_mono_ns,
        subtasks=[vars(s) for s in ep.subtasks],
        gaps_requested=ep.gaps_requested(),
        duplicates_dropped=ep.duplicates,
        lost=sum(lost.values()),
        recovered_messages=ep.recovered_messages,
        ingest_id=ingest_id,
        streams={s: StreamRecord(counts[s], expected[s], lost[s]) for s in STREAMS},
    )


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def record_of_finished_shard(path: Path, home: Path, station: str, uid: str) -> EpisodeRecord:
    """The catalog record a finished shard's metadata describes (CatalogError if it cannot)."""
    salvage = salvage_chunks(path)
    if not salvage.finished or salvage.error:
        raise CatalogError(f"the file is not a finished shard ({salvage.error or 'no footer'})")
    record = record_from_metadata(
        salvage.metadata,
        size_bytes=path.stat().st_size,
        sha256=file_sha256(path),
        path=str(path.relative_to(home)),
    )
    if record.episode_uid != uid or record.station != station:
        raise CatalogError(f"its metadata names {record.station}/{record.episode_uid}")
    return record


def log_commit(record: EpisodeRecord) -> None:
    """One line per committed episode; loss is logged loudly, stream by stream."""
    log.info(
        "episode %s of %s %s: %d messages, %d lost, %d duplicates dropped, %d gaps requested%s",
        record.episode_uid,
        record.station,
        record.status,
        record.messages,
        record.lost,
        record.duplicates_dropped,
        record.gaps_requested,
        f" ({record.abort_reason})" if record.abort_reason else "",
    )
    if record.lost:
        lost = {s: r.lost for s, r in record.streams.items() if r.lost}
        log.warning(
            "episode %s of %s lost %d messages: %s", record.episode_uid, record.station, record.lost, lost
        )


COMMIT_THREADS = 4


class CommitPool:
    """Runs CommitJobs on COMMIT_THREADS threads, each with its own catalog connection.

    Episodes are independent, so several commit at once (their fsyncs overlap; the catalog inserts take
    turns under one lock, so SQLite never has to make a writer wait). `post` receives each job's
    `Committed` (the service puts it in the writer thread's inbox). `close` finishes every job submitted
    before it, then stops the threads.
    """

    def __init__(
        self, ctx: CommitContext, post: Callable[[Committed], object], threads: int = COMMIT_THREADS
    ):
        self._ctx = ctx
        self._post = post
        self._jobs: queue.SimpleQueue[CommitJob | None] = queue.SimpleQueue()
        self._insert_lock = threading.Lock()
        self._errors: list[BaseException] = []
        self.native_ids: list[int] = []
        started = threading.Barrier(threads + 1)
        self._threads = [
            threading.Thread(target=self._run, args=(started,), name=f"m2r-ingest-commit-{i}", daemon=True)
            for i in range(threads)
        ]
        for t in self._threads:
            t.start()
        started.wait()
        if self._errors:
            self.close()
            raise self._errors[0]

    def submit(self, job: CommitJob) -> None:
        self._jobs.put(job)

    def close(self) -> None:
        for _ in self._threads:
            self._jobs.put(None)
        for t in self._threads:
            t.join()

    def _run(self, started: threading.Barrier) -> None:
        self.native_ids.append(threading.get_native_id())
        try:
            catalog = Catalog.open(self._ctx.home)
        except (CatalogError, OSError) as e:
            self._errors.append(e)
            started.wait()
            return
        started.wait()
        try:
            while (job := self._jobs.get()) is not None:
                try:
                    done = make_durable(job, catalog, self._ctx, self._insert_lock)
                except Exception:  # a bug must cost one commit (left unacknowledged), not the thread
                    log.exception("internal error committing %s", job.record.episode_uid)
                    self._ctx.counters.bump("internal_errors")
                    done = Committed(job.record.station, job.record.episode_uid, job.record.status)
                self._post(done)
        finally:
            catalog.close()
