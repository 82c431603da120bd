"""The agent with a real hardware rig (a fake pedal): a stop aborts the episode being recorded and is a
normal exit, and `--episodes N` waits for no press after the Nth episode."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import pytest

from services.common.config import ZenohSettings
from services.common.session import open_session
from services.master.agent import MasterAgent
from services.master.rigs.hardware import HardwareRig
from services.master.spool import Spool
from tests.conftest import wait_until
from tests.master.hardware.fakes import PtyDevice
from tests.master.hardware.test_pedal import A, B, C, pedal_only, press_later
from tests.master.test_agent import FakeIngest, closing_event, config, run_in_thread


@pytest.fixture
def pedal():
    device = PtyDevice()
    yield device
    device.close()


def start_agent(router, home: Path, rig: HardwareRig, stop: threading.Event, episodes: int | None):
    agent = MasterAgent(config(router), rig, home)
    runner, result = run_in_thread(agent, stop, episodes)
    assert wait_until(lambda: rig.merger is not None, timeout_s=20)  # the pedal is read: press now
    return agent, runner, result


def events_spooled(agent: MasterAgent) -> list[int]:
    return [agent.spool.count(uid, "events") for uid in agent.spool.episodes()]


def test_a_stop_mid_episode_aborts_it_and_exits_0(
    router, tmp_path: Path, pedal: PtyDevice, caplog: pytest.LogCaptureFixture
) -> None:
    stop = threading.Event()
    with open_session(ZenohSettings(connect=[router.endpoint])) as session:
        FakeIngest(session, ack=False)
        agent, runner, result = start_agent(router, tmp_path, pedal_only(pedal), stop, None)
        press_later(pedal, [A, B])  # start, then GraspCap; the operator's end press never comes
        assert wait_until(lambda: events_spooled(agent) == [3])  # start, GraspBottle, GraspCap
        with caplog.at_level(logging.WARNING, logger="m2r.master"):
            stop.set()  # what the SIGTERM handler does
            runner.join(timeout=20)
    assert not runner.is_alive() and result == [0]
    assert "stay in the spool" in caplog.text
    (uid,) = Spool(tmp_path / "spool" / "st-1", 1 << 30).episodes()
    event = closing_event(tmp_path, uid)
    assert event.WhichOneof("kind") == "abort" and "stopped" in event.abort.reason


def test_with_episodes_n_no_press_is_awaited_after_the_nth(router, tmp_path: Path, pedal: PtyDevice) -> None:
    stop = threading.Event()
    with open_session(ZenohSettings(connect=[router.endpoint])) as session:
        ingest = FakeIngest(session)
        _, runner, result = start_agent(router, tmp_path, pedal_only(pedal), stop, 1)
        press_later(pedal, [A, B, B, C])  # one whole episode
        runner.join(timeout=20)
        waited_for_a_press = runner.is_alive()
        stop.set()
        runner.join(timeout=20)
    assert not waited_for_a_press and result == [0]
    assert list(ingest.closed.values()) == ["end"]
