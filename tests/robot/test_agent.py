"""The agent's episode loop without Zenoh: a version the robot cannot run is refused, never crashes it."""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

from services.common.config import CommonConfig, ServiceConfig
from services.common.keys import FleetKeys
from services.robot.agent import RobotAgent
from services.robot.settings import RobotSettings
from services.robot.watcher import ModelWatcher
from tests.robot.conftest import POLICY, smoke_version
from tests.robot.fakes import KinematicRobot
from trainer.profiles import get_profile
from trainer.registry import signing, store

KEPT_ROWS = 56  # F/T rows the robot keeps: the smoke profile reads 50 a step, a 60-row window more


class ShortRingRobot(KinematicRobot):
    @property
    def observation_spec(self):
        return replace(super().observation_spec, wrench_window=KEPT_ROWS)


def agent_on(home: Path) -> RobotAgent:
    settings = RobotSettings(policy="latest", pace=0.0, episode_pause_s=0.0)
    for name in ("grasp_bottle_budget_s", "grasp_cap_budget_s", "rotate_budget_s"):
        setattr(settings.transitions, name, 0.2)  # 2-step episodes
    return RobotAgent(ServiceConfig(CommonConfig(fleet="test"), settings), ShortRingRobot(), home)


def episodes(agent: RobotAgent, n: int) -> int:
    with agent.robot:
        return agent._episodes(threading.Event(), n)


def test_the_agents_watcher_refuses_a_version_the_robot_cannot_feed(home: Path) -> None:
    smoke_version(home)
    agent = agent_on(home)
    agent.watcher = agent.make_watcher(None)
    assert agent.watcher.observation_spec.wrench_window == KEPT_ROWS
    assert episodes(agent, 1) == 0
    smoke_version(home, profile=get_profile("smoke", wrench_window=60))
    assert episodes(agent, 3) == 0
    assert agent.versions_run == ["v0001"] * 3 and agent.outcomes == ["timeout"] * 3
    assert "the robot keeps 56" in agent.watcher.counters.refused["v0002"]
    assert agent.watcher.counters.swaps == 0


def test_a_version_failing_at_episode_start_is_refused_and_the_previous_keeps_running(home: Path) -> None:
    """Should a version get past the watcher's checks (here: a watcher told nothing of the robot) and fail
    where its runtime is made, the agent refuses it and goes on with the version before it."""
    smoke_version(home)
    agent = agent_on(home)
    trusted = signing.trusted_keys(home / "keys")
    agent.watcher = ModelWatcher(
        None, FleetKeys("test"), POLICY, "latest", trusted, store.models_root(home), home / "cache"
    )
    assert episodes(agent, 1) == 0
    smoke_version(home, profile=get_profile("smoke", wrench_window=60))
    assert episodes(agent, 3) == 0
    assert agent.versions_run == ["v0001"] * 3
    w = agent.watcher
    assert w.current.version == "v0001" and w.counters.refused_versions == 1 and w.counters.swaps == 0
    assert "F/T samples per step" in w.counters.refused["v0002"]
    assert agent.runtime.policy.version == "v0001"


def test_a_first_version_failing_at_episode_start_leaves_the_agent_waiting(home: Path) -> None:
    smoke_version(home, profile=get_profile("smoke", wrench_window=60))
    agent = agent_on(home)
    trusted = signing.trusted_keys(home / "keys")
    agent.watcher = ModelWatcher(
        None, FleetKeys("test"), POLICY, "latest", trusted, store.models_root(home), home / "cache"
    )
    stop = threading.Event()
    threading.Timer(1.0, stop.set).start()
    with agent.robot:
        assert agent._episodes(stop, 1) == 0
    assert agent.versions_run == [] and agent.watcher.current is None and agent.runtime is None
    assert agent.watcher.counters.refused_versions == 1 and agent.mode == "idle"
