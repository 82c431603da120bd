"""The master-rig agent process: records a rig's episodes into the spool and onto Zenoh, serves resends,
re-announces unacknowledged episodes, and drops an episode's spool only when the ingest acks it.
The protocol is docs/delivery.md."""

from __future__ import annotations

import itertools
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from m2r.v1 import delivery_pb2, events_pb2
from services.calibration.artifact import Calibration
from services.common import wire
from services.common.config import ServiceConfig
from services.common.keys import STREAMS, FleetKeys, check_name
from services.common.session import demo_publisher, open_session
from services.master.recorder import EpisodeRecorder
from services.master.rig import Rig
from services.master.settings import MasterSettings
from services.master.spool import Spool, SpoolFullError

log = logging.getLogger("m2r.master")

# One resend request may not ask for more than this many messages (a sane bound on a reply burst).
MAX_RESEND_PER_QUERY = 200_000


@dataclass
class AgentStats:
    episodes_recorded: int = 0
    episodes_acked: int = 0
    messages_published: int = 0
    resend_queries: int = 0
    messages_resent: int = 0
    bad_queries: int = 0
    spool_full: int = 0
    acked: list[str] = field(default_factory=list)


class MasterAgent:
    def __init__(self, cfg: ServiceConfig[MasterSettings], rig: Rig, home: Path) -> None:
        self.cfg = cfg
        self.settings = cfg.service
        # Checked again here: the station names the spool directory, and a flag may have replaced it.
        self.station = check_name("station", self.settings.station)
        self.rig = rig
        self.keys = FleetKeys(cfg.common.fleet)
        self.spool = Spool(home / "spool" / self.station, self.settings.spool_max_bytes)
        self.calibration = (
            Calibration.load(Path(self.settings.calibration)) if self.settings.calibration else None
        )
        self.stats = AgentStats()
        self._lock = threading.Lock()
        # Closing event bytes (end or abort) of every episode not yet acknowledged, re-put periodically.
        self._unacked: dict[str, bytes] = {}
        self._acked_event = threading.Condition(self._lock)

    # -- Zenoh callbacks (Zenoh's threads) ---------------------------------------------------------------
    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = wire.decode(delivery_pb2.Ack, sample.payload.to_bytes())
        except wire.WireError as e:
            log.warning("ignoring a bad ack: %s", e)
            return
        if ack.station != self.station:
            return
        # The spool first: once the episode leaves _unacked, run() may return, and its files must be gone.
        dropped = self.spool.delete(ack.episode_uid)
        with self._lock:
            known = self._unacked.pop(ack.episode_uid, None) is not None
            if known:
                self.stats.episodes_acked += 1
                self.stats.acked.append(ack.episode_uid)
            self._acked_event.notify_all()
        if dropped:
            status = delivery_pb2.EpisodeStatus.Name(ack.status)
            log.info("episode %s acknowledged (%s); spool dropped", ack.episode_uid, status)

    def _on_resend(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        parts = key.split("/")
        try:
            if len(parts) != 7 or parts[4] != "spool" or parts[6] not in STREAMS:
                raise wire.WireError(f"not a spool key: {key}", "bad_key")
            episode_uid, stream = parts[5], parts[6]
            request = wire.decode(
                delivery_pb2.ResendRequest, query.payload.to_bytes() if query.payload else b""
            )
            wanted = (s for r in request.ranges for s in range(r.first, r.last + 1))
            seqs = list(itertools.islice(wanted, MAX_RESEND_PER_QUERY))
        except wire.WireError as e:
            self.stats.bad_queries += 1
            log.warning("bad resend query %s: %s", key, e)
            query.reply_err(str(e).encode())
            return
        resent = 0
        for payload in self.spool.iter_read(episode_uid, stream, seqs):  # read as it is replied
            query.reply(query.key_expr, payload)
            resent += 1
        self.stats.resend_queries += 1
        self.stats.messages_resent += resent

    # -- the recording loop ------------------------------------------------------------------------------
    def run(self, stop: threading.Event, episodes: int | None = None, ack_timeout_s: float = 300.0) -> int:
        """Record `episodes` (None: until the rig runs out or `stop`), then wait for every ack.

        Returns 0 when everything recorded was acknowledged or when stopped (what is unacknowledged stays
        spooled for the next start), 1 when some episode was not acknowledged in time."""
        zenoh_settings = self.cfg.common.zenoh
        with open_session(zenoh_settings) as session:
            publishers = {
                s: demo_publisher(session, self.keys.master_stream(self.station, s), wire.schema_name(m))
                for s, m in wire.STREAM_MESSAGES.items()
            }

            def publish(stream: str, payload: bytes) -> None:
                publishers[stream].put(payload)
                self.stats.messages_published += 1

            token = session.liveliness().declare_token(self.keys.alive("master", self.station))
            queryable = session.declare_queryable(self.keys.spool_queryable(self.station), self._on_resend)
            ack_sub = session.declare_subscriber(self.keys.ack(self.station), self._on_ack)
            self._adopt_spooled_episodes(publish)
            repeater = threading.Thread(target=self._repeat_unacked, args=(publish, stop), daemon=True)
            repeater.start()
            try:
                self._record(publish, stop, episodes)
                status = self._wait_for_acks(stop, ack_timeout_s)
            finally:
                stop.set()
                repeater.join()
                ack_sub.undeclare()
                queryable.undeclare()
                token.undeclare()
                self.spool.close()
        return status

    def _adopt_spooled_episodes(self, publish) -> None:
        """Episodes left in the spool by an earlier run: re-announce their end, or abort the unfinished."""
        for uid in self.spool.episodes():
            last = self.spool.last(uid, "events")
            event = events_pb2.EpisodeEvent.FromString(last) if last else None
            if event is not None and event.WhichOneof("kind") in ("end", "abort"):
                closing = last
            else:
                recorder = EpisodeRecorder(
                    self.station, self.spool, publish, self.calibration, episode_uid=uid
                )
                # Its seq (the events count) is not one the ingest may already hold: each record is in
                # the OS before it is published, so a kill loses none that was, and a torn last record
                # never was. Only a power cut mid-episode could still lose some (just closes are fsynced).
                closing = recorder.abort(0, "master restarted before the episode ended")
                log.warning("episode %s was cut short by a master restart: aborted", uid)
            with self._lock:
                self._unacked[uid] = closing

    def _record(self, publish, stop: threading.Event, episodes: int | None) -> None:
        self.rig.connect()
        # A rig that blocks waiting for its operator (the hardware pedal) is told to stop when we are.
        rig_stop = getattr(self.rig, "stop", None)
        if rig_stop is not None:

            def stop_rig_when_stopped() -> None:
                stop.wait()
                rig_stop()

            threading.Thread(target=stop_rig_when_stopped, daemon=True).start()
        try:
            rig_episodes = iter(self.rig.episodes())
            while episodes is None or self.stats.episodes_recorded < episodes:
                # Asked for only when wanted: the hardware rig's next episode waits for a pedal press.
                episode = next(rig_episodes, None)
                if episode is None or stop.is_set():
                    break
                recorder = EpisodeRecorder(self.station, self.spool, publish, self.calibration)
                closing = self._record_episode(recorder, episode, stop)
                with self._lock:
                    self._unacked[recorder.episode_uid] = closing
                self.stats.episodes_recorded += 1
                log.info(
                    "episode %s closed (%d recorded)", recorder.episode_uid, self.stats.episodes_recorded
                )
        finally:
            self.rig.disconnect()

    def _record_episode(self, recorder: EpisodeRecorder, episode, stop: threading.Event) -> bytes:
        """Record one episode; returns its closing event (end, or abort when stopped or the spool fills)."""
        pace = self.settings.pace
        info = episode.info
        recorder.start(info, self.rig.name, self.rig.rates_hz, episode.start_mono_ns)
        log.info("episode %s started (bottle %s, seed %d)", recorder.episode_uid, info.bottle, info.seed)
        t0_real = time.monotonic_ns()
        last_mono = episode.start_mono_ns
        try:
            for sample in episode:
                if stop.is_set():
                    return recorder.abort(last_mono, "master stopped")
                # Play simulated or recorded time back at `pace` × real time; hardware is real time already.
                if pace > 0 and sample.capture_wall_ns is None:
                    due = t0_real + (sample.capture_mono_ns - episode.start_mono_ns) / pace
                    delay_s = (due - time.monotonic_ns()) / 1e9
                    if delay_s > 0:
                        time.sleep(delay_s)
                recorder.record(sample)
                last_mono = sample.capture_mono_ns
            # A stopped hardware rig ends its episode quietly, as if it were complete: it says so in
            # ended_by, which outranks a stop that came after its operator's end press.
            ended_by = getattr(episode, "ended_by", None)
            if ended_by == "stopped" or (ended_by is None and stop.is_set()):
                return recorder.abort(last_mono, "master stopped")
        except SpoolFullError as e:
            self.stats.spool_full += 1
            log.error("SPOOL FULL, aborting episode %s: %s", recorder.episode_uid, e)
            return self._abort_when_room(recorder, last_mono, stop)
        return recorder.end(last_mono, task_success=bool(episode.task_success))

    def _abort_when_room(self, recorder: EpisodeRecorder, mono_ns: int, stop: threading.Event) -> bytes:
        """The abort event itself needs spool room: wait for acks to free some, loudly."""
        while True:
            try:
                return recorder.abort(mono_ns, "spool full")
            except SpoolFullError:
                log.error("spool still full; waiting for the ingest to acknowledge episodes")
                if stop.wait(5.0):
                    raise

    def _repeat_unacked(self, publish, stop: threading.Event) -> None:
        while not stop.wait(self.settings.end_repeat_s):
            with self._lock:
                pending = list(self._unacked.values())
            for payload in pending:
                publish("events", payload)

    def _wait_for_acks(self, stop: threading.Event, timeout_s: float) -> int:
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._unacked and time.monotonic() < deadline and not stop.is_set():
                self._acked_event.wait(timeout=min(0.5, max(deadline - time.monotonic(), 0.01)))
            missing = sorted(self._unacked)
            timed_out = time.monotonic() >= deadline
        if missing and stop.is_set() and not timed_out:
            # A stop (SIGTERM, Ctrl-C) is a normal exit: nothing is lost, the next start carries on.
            log.warning(
                "stopping with %d episode(s) not yet acknowledged: they stay in the spool and are announced "
                "again at the next start: %s",
                len(missing),
                ", ".join(missing),
            )
            return 0
        if missing:
            log.error(
                "%d episode(s) not acknowledged after %.0f s: %s", len(missing), timeout_s, ", ".join(missing)
            )
            return 1
        log.info("all %d episode(s) acknowledged", self.stats.episodes_recorded)
        return 0
