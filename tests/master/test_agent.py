"""The agent over a real router: publishes, serves resends from its spool, frees it only on ack."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
import zenoh

from m2r.v1 import delivery_pb2, events_pb2
from services.common import wire
from services.common.config import CommonConfig, ServiceConfig, ZenohSettings
from services.common.errors import ConfigError, M2RError
from services.common.keys import FleetKeys
from services.common.session import open_session
from services.master.agent import MasterAgent
from services.master.settings import MasterSettings
from services.master.spool import Spool
from tests.conftest import wait_until
from tests.master.synthetic_rig import SyntheticRig

KEYS = FleetKeys("t")


def config(router, **settings) -> ServiceConfig[MasterSettings]:
    common = CommonConfig(fleet="t", zenoh=ZenohSettings(connect=[router.endpoint]))
    return ServiceConfig(common, MasterSettings(station="st-1", pace=0.0, end_repeat_s=0.2, **settings))


class FakeIngest:
    """Collects what the master publishes and acks each episode whose closing event it sees."""

    def __init__(self, session: zenoh.Session, ack: bool = True) -> None:
        self.session = session
        self.messages: list[tuple[str, bytes]] = []
        self.closed: dict[str, str] = {}
        self.ack = ack
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(KEYS.all_master_streams(), self.on_sample)

    def on_sample(self, sample: zenoh.Sample) -> None:
        _, stream = KEYS.parse_master_stream(str(sample.key_expr))
        payload = sample.payload.to_bytes()
        with self.lock:
            self.messages.append((stream, payload))
        if stream == "events":
            event = events_pb2.EpisodeEvent.FromString(payload)
            kind = event.WhichOneof("kind")
            if kind in ("end", "abort"):
                with self.lock:
                    self.closed[event.header.episode_uid] = kind
                if self.ack:
                    ack = delivery_pb2.Ack(station="st-1", episode_uid=event.header.episode_uid)
                    self.session.put(KEYS.ack("st-1"), wire.encode(ack))


def test_episodes_are_published_acked_and_the_spool_emptied(router, tmp_path: Path) -> None:
    with open_session(ZenohSettings(connect=[router.endpoint])) as session:
        ingest = FakeIngest(session)
        agent = MasterAgent(config(router), SyntheticRig(episodes=2, duration_s=0.5), tmp_path)
        assert agent.run(threading.Event(), episodes=2, ack_timeout_s=30) == 0
    assert len(ingest.closed) == 2 and set(ingest.closed.values()) == {"end"}
    assert agent.stats.episodes_acked == 2
    assert Spool(tmp_path / "spool" / "st-1", 1 << 20).episodes() == []
    wrench = [wire.decode(wire.STREAM_MESSAGES["wrench"], p) for s, p in ingest.messages if s == "wrench"]
    assert len(wrench) == 2 * 250  # nothing lost on a quiet loopback, and nothing sent twice


def test_unacked_episodes_time_out_with_a_non_zero_exit_and_stay_spooled(router, tmp_path: Path) -> None:
    with open_session(ZenohSettings(connect=[router.endpoint])) as session:
        ingest = FakeIngest(session, ack=False)
        agent = MasterAgent(config(router), SyntheticRig(episodes=1, duration_s=0.2), tmp_path)
        assert agent.run(threading.Event(), episodes=1, ack_timeout_s=1.0) == 1
        # The closing event was put again while waiting for the ack.
        ends = [
            p
            for s, p in ingest.messages
            if s == "events" and events_pb2.EpisodeEvent.FromString(p).end.streams
        ]
        assert len(ends) >= 2 and len(set(ends)) == 1
    assert len(Spool(tmp_path / "spool" / "st-1", 1 << 20).episodes()) == 1


def test_resend_queries_return_the_original_bytes(router, tmp_path: Path) -> None:
    stop = threading.Event()
    with open_session(ZenohSettings(connect=[router.endpoint])) as session:
        ingest = FakeIngest(session, ack=False)
        agent = MasterAgent(config(router), SyntheticRig(episodes=1, duration_s=0.2), tmp_path)
        runner = threading.Thread(target=agent.run, args=(stop, None, 60.0))
        runner.start()
        assert wait_until(lambda: len(ingest.closed) == 1, timeout_s=20)
        uid = next(iter(ingest.closed))
        live = [p for s, p in ingest.messages if s == "gaze"]
        request = delivery_pb2.ResendRequest(
            station="st-1",
            episode_uid=uid,
            stream=wire.STREAM_ENUM["gaze"],
            ranges=[delivery_pb2.SeqRange(first=2, last=4), delivery_pb2.SeqRange(first=10, last=10_000)],
        )
        replies = session.get(
            KEYS.spool("st-1", uid, "gaze"),
            payload=wire.encode(request),
            consolidation=zenoh.ConsolidationMode.NONE,  # every reply shares the key: keep them all
            timeout=10,
        )
        got = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
        assert got == live[2:5] + live[10:]
        bad = list(session.get(KEYS.spool("st-1", uid, "gaze"), payload=b"\xff\xff", timeout=10))
        assert bad and bad[0].err is not None and agent.stats.bad_queries == 1
        stop.set()
        runner.join(timeout=20)
    assert not runner.is_alive()


def test_a_restarted_master_aborts_the_episode_it_was_cut_from(router, tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool" / "st-1", 1 << 20)
    for _ in range(5):
        spool.append("cut0episode", "joints", b"")
    spool.close()
    with open_session(ZenohSettings(connect=[router.endpoint])) as session:
        ingest = FakeIngest(session)
        agent = MasterAgent(config(router), SyntheticRig(episodes=0), tmp_path)
        stop = threading.Event()
        runner = threading.Thread(target=agent.run, args=(stop, None, 60.0))
        runner.start()
        assert wait_until(lambda: "cut0episode" in ingest.closed, timeout_s=20)
        assert wait_until(lambda: agent.stats.episodes_acked == 1, timeout_s=10)
        stop.set()
        runner.join(timeout=20)
    assert ingest.closed["cut0episode"] == "abort"
    abort = next(events_pb2.EpisodeEvent.FromString(p) for s, p in ingest.messages if s == "events")
    extent = {wire.STREAM_NAME[c.stream]: c.count for c in abort.abort.streams}
    assert extent["joints"] == 5 and extent["events"] == 1
    assert Spool(tmp_path / "spool" / "st-1", 1 << 20).episodes() == []


def run_in_thread(
    agent: MasterAgent, stop: threading.Event, episodes: int | None
) -> tuple[threading.Thread, list]:
    result: list[int] = []
    runner = threading.Thread(target=lambda: result.append(agent.run(stop, episodes, 30.0)))
    runner.start()
    return runner, result


def closing_event(home: Path, uid: str) -> events_pb2.EpisodeEvent:
    return events_pb2.EpisodeEvent.FromString(Spool(home / "spool" / "st-1", 1 << 30).last(uid, "events"))


def test_a_stop_in_continuous_mode_is_a_normal_exit(router, tmp_path: Path) -> None:
    stop = threading.Event()
    with open_session(ZenohSettings(connect=[router.endpoint])) as session:
        FakeIngest(session, ack=False)
        agent = MasterAgent(config(router), SyntheticRig(episodes=10, duration_s=30.0), tmp_path)
        runner, result = run_in_thread(agent, stop, None)
        assert wait_until(lambda: any(agent.spool.count(u, "wrench") for u in agent.spool.episodes()))
        stop.set()  # what the SIGTERM handler does, mid-episode
        runner.join(timeout=20)
    assert result == [0]
    (uid,) = Spool(tmp_path / "spool" / "st-1", 1 << 30).episodes()  # aborted, spooled for the next start
    assert closing_event(tmp_path, uid).WhichOneof("kind") == "abort"


def test_a_station_name_that_is_no_key_chunk_is_refused_before_the_spool_is_opened(tmp_path: Path) -> None:
    log = tmp_path / "logs" / "router.log"
    log.parent.mkdir()
    log.write_bytes(b"\xff\xff\xff\x7f a log line, not a spool record\n")
    with pytest.raises(ConfigError, match="station"):
        MasterSettings(station="..")
    settings = MasterSettings()
    settings.station = ".."  # as a --station flag sets it, after the settings were built
    cfg = ServiceConfig(CommonConfig(fleet="t"), settings)
    with pytest.raises(M2RError, match="station"):
        MasterAgent(cfg, SyntheticRig(episodes=0), tmp_path)
    assert log.read_bytes().endswith(b"not a spool record\n")
    assert not (tmp_path / "spool").exists()
