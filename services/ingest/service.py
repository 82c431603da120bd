"""The ingest process: a Zenoh client session, its subscribers and queries, and the writer thread.

    demo samples ──▶ FIFO channel (queue_max_samples) ──drained in batches──▶ writer thread:
    replies, liveliness (callbacks), commit outcomes ──▶ Inbox ──────────────▶   Ingestor.handle_samples,
                                                                               Ingestor.handle, tick
           resend queries (session.get), IngestStatus ◀── writer thread ──▶ CommitPool: fsync, rename,
                                                                            catalog row, then the Ack

Receiving: the demo-stream subscriber uses a Zenoh FIFO channel, not a Python callback: Zenoh's own
threads put samples in it without taking the GIL, and the writer thread takes whatever is there with
`try_recv` (up to BATCH_MAX_SAMPLES / BATCH_MAX_BYTES), hands the batch to the Ingestor, and when the
channel runs dry waits on the inbox until POLL_MIN_S after its last wake-up (POLL_MAX_S once nothing came
for IDLE_AFTER_S), so one wake-up serves every sample that arrived meanwhile and a pass that took that
long (a burst) drains again at once; an inbox item ends the wait at once. A full
channel blocks Zenoh's delivery thread, which pushes back through the router to the masters' BLOCK
publishers: nothing is dropped.

Only the writer thread touches open episodes; a commit thread gets an episode's shard writer once the
writer thread has closed it. Use `IngestService` in-process (tests, `m2r up`) or `serve` for the command:

    with IngestService(cfg, home=tmp_path) as ingest:   # returns once subscribed and recovered
        ...
        ingest.counters.snapshot(), ingest.status()
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from m2r.v1 import delivery_pb2, ingest_pb2
from services.common import wire
from services.common.config import ServiceConfig
from services.common.errors import M2RError
from services.common.keys import FleetKeys, KeySpaceError, check_name
from services.common.paths import m2r_home
from services.common.session import DEMO_CONGESTION, SessionError, open_session
from services.ingest import mcap_records, shard_writer
from services.ingest.batch import drain
from services.ingest.counters import Counters
from services.ingest.inbox import Inbox
from services.ingest.ingestor import Ingestor
from services.ingest.items import Alive, QueryDone, Reply
from services.ingest.settings import IngestSettings
from services.ingest.shard_writer import start_io_threads

log = logging.getLogger("m2r.ingest")

TICK_S = 0.05
BATCH_MAX_SAMPLES = 2048
BATCH_MAX_BYTES = 16 << 20
POLL_MIN_S = 0.002
POLL_MAX_S = 0.02
IDLE_AFTER_S = 0.5
_PROTOBUF = zenoh.Encoding.APPLICATION_PROTOBUF


class ZenohTransport:
    """The ingestor's network side: resend queries, acks, connectivity (see ingestor.Transport)."""

    def __init__(self, session: zenoh.Session, keys: FleetKeys, inbox: Inbox, timeout_s: float) -> None:
        self._session = session
        self._keys = keys
        self._inbox = inbox
        self._timeout_s = timeout_s
        self._ack_encoding = _PROTOBUF.with_schema(wire.schema_name(delivery_pb2.Ack))
        self._request_encoding = _PROTOBUF.with_schema(wire.schema_name(delivery_pb2.ResendRequest))
        self.declared: dict[str, zenoh.KeyExpr] = {}  # at most batch.MAX_ROUTES (the caller's bound)

    def request_resend(
        self, station: str, episode_uid: str, stream: str, request: bytes, query_id: int
    ) -> None:
        inbox = self._inbox

        def on_reply(reply: zenoh.Reply) -> None:
            sample = reply.ok
            if sample is not None:
                payload = sample.payload.to_bytes()
                inbox.put(
                    Reply(station, episode_uid, stream, query_id, str(sample.encoding), payload), len(payload)
                )
            else:
                text = reply.err.payload.to_bytes().decode("utf-8", errors="replace")
                inbox.put_control(Reply(station, episode_uid, stream, query_id, error=text or "error"))

        def on_done() -> None:
            inbox.put_control(QueryDone(station, episode_uid, stream, query_id))

        try:
            self._session.get(
                self._keys.spool(station, episode_uid, stream),
                zenoh.handlers.Callback(on_reply, on_done),
                payload=request,
                encoding=self._request_encoding,
                # The master replies once per message, all on the query's key: any consolidation would
                # keep only the last reply per key.
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=self._timeout_s,
            )
        except (zenoh.ZError, KeySpaceError) as e:
            log.error("resend query for %s %s %s failed: %s", station, episode_uid, stream, e)
            inbox.put_control(QueryDone(station, episode_uid, stream, query_id))

    def publish_ack(self, station: str, ack: bytes) -> None:
        try:
            self._session.put(
                self._keys.ack(station), ack, encoding=self._ack_encoding, congestion_control=DEMO_CONGESTION
            )
        except zenoh.ZError as e:  # the master re-puts its end until it hears the Ack: it is sent again
            log.error("cannot publish the Ack for %s: %s", station, e)

    def declare_key(self, key: str) -> None:
        # Declared, a key is routed once: its samples then arrive under its id and reach the subscriber
        # along a cached route. A failure costs speed only, so it is logged, not raised.
        try:
            self.declared[key] = self._session.declare_keyexpr(key)
        except zenoh.ZError as e:
            log.warning("cannot declare the key %s to Zenoh (its samples are routed one by one): %s", key, e)

    def is_connected(self) -> bool:
        info = self._session.info
        return bool(info.routers_zid() or info.peers_zid())


class IngestService:
    """The ingest, run in this process: `start()`, then `stop()` (or use it as a context manager)."""

    def __init__(self, cfg: ServiceConfig[IngestSettings], *, home: Path | None = None) -> None:
        self.cfg = cfg
        self.settings = cfg.service
        self.home = (home or m2r_home()).resolve()
        self.keys = FleetKeys(cfg.common.fleet)
        self.counters = Counters()
        self.ingest_id = ""
        self._inbox = Inbox(self.settings.queue_max_bytes)
        self._stop = threading.Event()
        self._started = threading.Event()
        self._thread: threading.Thread | None = None
        self._thread_error: BaseException | None = None
        self._session: zenoh.Session | None = None
        self._declared: list = []
        self._samples: zenoh.Subscriber | None = None  # the demo streams' FIFO channel
        self._ingestor: Ingestor | None = None
        self.batches = 0  # drains that brought samples
        self.batch_max_samples = 0  # the largest of them, samples and bytes
        self.batch_max_bytes = 0
        self.nice: int | None = None  # the nice of the writer, commit and shard I/O threads, once they run
        self._status_encoding = _PROTOBUF.with_schema(wire.schema_name(ingest_pb2.IngestStatus))

    # -- life cycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the session, recover partial shards, subscribe; raises M2RError if any of it fails."""
        self._session = open_session(self.cfg.common.zenoh)
        try:
            self.ingest_id = check_name("ingest_id", self.settings.ingest_id or str(self._session.zid()))
            transport = ZenohTransport(self._session, self.keys, self._inbox, self.settings.resend_timeout_s)
            self._ingestor = Ingestor(
                self.settings,
                self.cfg.common.fleet,
                self.home,
                transport,
                self.counters,
                ingest_id=self.ingest_id,
                post_committed=self._inbox.put_control,
            )
            self._thread = threading.Thread(target=self._writer, name="m2r-ingest-writer", daemon=True)
            self._thread.start()
            self._started.wait()
            error = self._thread_error
            if error is not None:
                # An error of ours names what to fix; anything else is a bug: its type helps (the log has
                # the traceback).
                what = error if isinstance(error, M2RError | OSError) else repr(error)
                raise M2RError(f"the ingest could not start: {what}") from error
            self._subscribe()
        except BaseException:
            self.stop()
            raise
        log.info("ingest %s: fleet %r, data under %s", self.ingest_id, self.cfg.common.fleet, self.home)
        if not Ingestor.compiled or shard_writer.Batch is mcap_records.Batch:
            log.info(
                "the ingest's compiled sample loop or shard framing is not built (no C compiler at "
                "install): the same rules run in Python, about half as fast a message "
                "(services/ingest/batch.py, mcap_records.py)"
            )
        if self.settings.max_payload_bytes > self.cfg.common.zenoh.max_message_bytes:
            log.warning(
                "[ingest] max_payload_bytes (%d) is above [zenoh] max_message_bytes (%d): larger messages "
                "are dropped by the transport without a count",
                self.settings.max_payload_bytes,
                self.cfg.common.zenoh.max_message_bytes,
            )

    def _subscribe(self) -> None:
        session, inbox = self._session, self._inbox
        # keys.py builds concrete liveliness keys only; every master's is that key with the id as '*'.
        alive_prefix = self.keys.alive("master", "x")[: -len("x")]

        def on_alive(sample: zenoh.Sample) -> None:
            station = str(sample.key_expr)[len(alive_prefix) :]
            inbox.put_control(Alive(station, sample.kind == zenoh.SampleKind.PUT))

        liveliness = session.liveliness()
        self._declared.append(liveliness.declare_subscriber(f"{alive_prefix}*", on_alive, history=True))
        samples = session.declare_subscriber(
            self.keys.all_master_streams(), zenoh.handlers.FifoChannel(self.settings.queue_max_samples)
        )
        self._declared.append(samples)
        self._samples = samples
        self._declared.append(liveliness.declare_token(self.keys.alive("ingest", self.ingest_id)))

    def stop(self) -> None:
        """Stop taking samples, let the writer finish the batch in hand, close partials, close the session."""
        self._stop.set()
        self._inbox.close()
        if self._thread is not None:
            self._thread.join(timeout=60)
            if self._thread.is_alive():
                log.error("the writer thread did not stop within 60 s")
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except zenoh.ZError as e:
                log.warning("undeclaring %s: %s", entity, e)
        self._declared.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> IngestService:
        self.start()
        return self

    def __exit__(self, *_exc) -> None:
        self.stop()

    # -- the writer thread --------------------------------------------------------------------------
    def _writer(self) -> None:
        ingestor = self._ingestor
        try:
            # Raised before the ingest's own threads start, so they inherit it (a thread takes its
            # creator's nice): the commit and shard I/O threads are on every episode's way to its Ack.
            # Zenoh's threads, started with the session, keep the process's priority.
            nice = self.settings.nice
            self.nice = set_thread_nice(nice, asked=nice != IngestSettings().nice)
            ingestor.start()
            start_io_threads()
        except BaseException as e:  # whatever it is, start() must hear of it: it waits for _started
            if not isinstance(e, M2RError | OSError):
                log.exception("the writer thread failed to start")
            self._thread_error = e
            try:
                ingestor.shutdown()
            except Exception:
                log.exception("shutting the ingestor down after a failed start")
            finally:
                self._started.set()
            return
        self._started.set()
        next_tick = next_status = last_sample_s = 0.0
        try:
            while not self._stop.is_set():
                woke = time.monotonic()
                for item in self._inbox.drain():
                    self._guarded(type(item).__name__, ingestor.handle, item)
                batch, full = self._drain_samples()
                if batch:
                    self._guarded(f"a batch of {len(batch)} samples", ingestor.handle_samples, batch)
                now = time.monotonic()
                if now >= next_tick:
                    next_tick = now + TICK_S
                    self._guarded("the timing rules", ingestor.tick)
                if now >= next_status:
                    next_status = now + self.settings.status_period_s
                    self._publish_status()
                if batch:
                    last_sample_s = now
                if not full:  # let samples gather: one wake-up per POLL_MIN_S at most under traffic,
                    # counted from the last wake-up, so a pass that took that long drains again at once
                    period = POLL_MIN_S if now - last_sample_s < IDLE_AFTER_S else POLL_MAX_S
                    left = woke + period - now
                    if left > 0:
                        self._inbox.wait(left)
        finally:
            ingestor.shutdown()

    def _drain_samples(self) -> tuple[list[tuple[str, zenoh.Encoding, bytes]], bool]:
        """What the demo channel holds (up to the batch limits), and whether a limit cut it short."""
        if self._samples is None:
            return [], False
        batch, nbytes, full = drain(self._samples.try_recv, BATCH_MAX_SAMPLES, BATCH_MAX_BYTES)
        if batch:
            self._note_batch(batch, nbytes)
        return batch, full

    def _note_batch(self, batch: list, nbytes: int) -> None:
        self.batches += 1
        self.batch_max_samples = max(self.batch_max_samples, len(batch))
        self.batch_max_bytes = max(self.batch_max_bytes, nbytes)

    def _guarded(self, what: str, fn, *args) -> None:
        try:
            fn(*args)
        except Exception:  # a bug must cost what was in hand, not the service; it is logged loudly
            log.exception("internal error handling %s", what)
            self.counters.bump("internal_errors")

    def _publish_status(self) -> None:
        try:
            self._session.put(
                self.keys.ingest_status(), self.status().SerializeToString(), encoding=self._status_encoding
            )
        except zenoh.ZError as e:
            log.warning("cannot publish the ingest status: %s", e)

    # -- what the ingest says about itself ------------------------------------------------------------
    def status(self) -> ingest_pb2.IngestStatus:
        return self.counters.to_status(self.ingest_id, time.time_ns())

    @property
    def backpressure_waits(self) -> int:
        """How many times a Zenoh callback had to wait for room in the inbox."""
        return self._inbox.waits


def set_thread_nice(nice: int, *, asked: bool = True) -> int:
    """Give the calling thread `nice` (Linux: a thread's own nice value) where permitted; its nice after.
    A refusal is a warning when the value was `asked` for, else (the default, for a user without the
    privilege) a line at info level.

    Measured on the 2-core bench machine, where stations and router share the ingest's cores
    (docs/benchmarks.md): at nice -10 the writer thread commits more under a burst than at their priority
    (§1; the bare subscriber, the baseline, is slower at -10 than at 0), and with the commit and shard I/O
    threads at -10 too, a commit under 40 stations took 21 ms (median) instead of 44-63 ms (§2).
    """
    tid = threading.get_native_id()
    try:
        current = os.getpriority(os.PRIO_PROCESS, tid)
    except OSError:  # no per-thread priorities here
        return 0
    if nice == current:
        return current
    try:
        os.setpriority(os.PRIO_PROCESS, tid, nice)
    except OSError as e:
        log.log(
            logging.WARNING if asked else logging.INFO,
            "the ingest's threads stay at nice %d: setting [ingest] nice = %d needs CAP_SYS_NICE or a "
            "RLIMIT_NICE that allows it (LimitNICE=%d in the systemd unit): %s",
            current,
            nice,
            nice,
            e.strerror or e,
        )
        return current
    return nice


def serve(
    cfg: ServiceConfig[IngestSettings],
    stop: threading.Event | None = None,
    *,
    home: Path | None = None,
    ready: threading.Event | None = None,
) -> int:
    """Run the ingest until SIGINT/SIGTERM (or `stop` is set); returns the exit status."""
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    service = IngestService(cfg, home=home)
    try:
        try:
            service.start()
        except (SessionError, M2RError, OSError) as e:
            print(f"m2r ingest: {e}", file=sys.stderr)
            return 1
        print(
            f"m2r ingest: {service.ingest_id} ready, fleet {cfg.common.fleet!r}, data under {service.home}",
            flush=True,
        )
        if ready is not None:
            ready.set()
        stop.wait()
        service.stop()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("m2r ingest: stopped", flush=True)
    return 0
