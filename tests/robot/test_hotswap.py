"""Hot swap through a real router: a running robot agent (twin) fetches each newly announced version over
Zenoh and runs it from the next episode on; a tampered version is refused and the old one keeps running.
Status and liveliness are on the wire throughout."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path

from m2r.v1 import robot_pb2
from services.common import wire
from services.common.config import CommonConfig, ServiceConfig, ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import open_session
from services.robot.agent import RobotAgent
from services.robot.settings import RobotSettings
from services.robot.twin import TwinRobot
from tests.conftest import wait_until
from tests.robot.conftest import POLICY, smoke_version
from trainer.registry import signing
from trainer.registry.publish import publish_announcement, serve_version

KEYS = FleetKeys("test")
ROBOT_ID = "twin-1"


def tampered_copy(path: Path, root: Path, name: str) -> Path:
    copy = root / POLICY / path.name
    shutil.copytree(path, copy)
    os.chmod(copy, 0o755)
    target = copy / name
    os.chmod(target, 0o644)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))
    return copy


def announce_until(session, path: Path, trusted, done, timeout_s: float = 30.0) -> bool:
    """Announce until `done()`: the first put may beat the agent's subscription through the router."""
    return wait_until(
        lambda: done() or publish_announcement(session, KEYS, path, trusted) or done(), timeout_s, 0.5
    )


def test_a_running_agent_swaps_at_the_next_episode_and_refuses_a_tampered_version(
    router, tmp_path: Path
) -> None:
    trainer_home, robot_home = tmp_path / "trainer", tmp_path / "robot"
    v1 = smoke_version(trainer_home)
    trusted = signing.trusted_keys(trainer_home / "keys")
    (robot_home / "keys" / "trusted").mkdir(parents=True)
    shutil.copy(
        trainer_home / "keys" / "trainer-ed25519.pub", robot_home / "keys" / "trusted" / "trainer.pub"
    )

    settings = RobotSettings(
        robot_id=ROBOT_ID, policy="latest", pace=0.0, episode_pause_s=0.05, status_hz=10.0
    )
    for name in ("grasp_bottle_budget_s", "grasp_cap_budget_s", "rotate_budget_s"):
        setattr(settings.transitions, name, 0.3)  # 3-step episodes
    zs = ZenohSettings(connect=[router.endpoint], connect_timeout_s=10.0)
    agent = RobotAgent(
        ServiceConfig(CommonConfig(fleet="test", zenoh=zs), settings), TwinRobot("A"), robot_home
    )
    stop = threading.Event()
    exit_code: list[int] = []
    thread = threading.Thread(target=lambda: exit_code.append(agent.run(stop)), daemon=True)

    statuses: list[robot_pb2.RobotStatus] = []
    with open_session(zs) as trainer:
        sub = trainer.declare_subscriber(
            KEYS.robot_status(ROBOT_ID),
            lambda s: statuses.append(wire.decode(robot_pb2.RobotStatus, s.payload.to_bytes())),
        )
        servers = [serve_version(trainer, KEYS, v1, chunk_bytes=4096)]
        try:
            thread.start()
            assert announce_until(trainer, v1, trusted, lambda: "v0001" in agent.versions_run)
            assert agent.watcher.counters.fetched == 1  # over Zenoh: the robot's home has no registry
            assert (robot_home / "robot" / "models" / POLICY / "v0001" / "manifest.json").is_file()

            v2 = smoke_version(trainer_home)
            servers.append(serve_version(trainer, KEYS, v2))
            assert announce_until(trainer, v2, trusted, lambda: "v0002" in agent.versions_run)
            runs = list(agent.versions_run)
            first_v2 = runs.index("v0002")
            assert set(runs[:first_v2]) == {"v0001"} and set(runs[first_v2:]) == {"v0002"}

            v3 = smoke_version(trainer_home)  # genuine, signed, announced; served with a flipped byte
            served = tampered_copy(v3, tmp_path / "served", "GraspBottle.global.safetensors")
            servers.append(serve_version(trainer, KEYS, served))
            refused = lambda: agent.watcher.counters.refused_versions == 1  # noqa: E731
            assert announce_until(trainer, v3, trusted, refused)
            assert "GraspBottle.global.safetensors" in agent.watcher.counters.refused["v0003"]
            n = len(agent.versions_run)
            assert wait_until(lambda: len(agent.versions_run) >= n + 3, 30.0)
            assert set(agent.versions_run[first_v2:]) == {"v0002"}  # the old one keeps running
            assert not (robot_home / "robot" / "models" / POLICY / "v0003").exists()

            alive = list(trainer.liveliness().get(KEYS.alive("robot", ROBOT_ID), timeout=5.0))
            assert [str(r.ok.key_expr) for r in alive if r.ok is not None] == [KEYS.alive("robot", ROBOT_ID)]
            assert wait_until(lambda: statuses and statuses[-1].counters["refused_versions"] == 1, 5.0)
        finally:
            stop.set()
            thread.join(30.0)
            for server in servers:
                server.close()
            sub.undeclare()
    assert exit_code == [0]
    last = statuses[-1]
    assert last.robot_id == ROBOT_ID and last.policy_version == "v0002"
    assert last.counters["swaps"] == 1 and last.counters["refused_versions"] == 1
    assert last.counters["fetched"] == 2 and last.counters["steps"] >= 3 * (
        len(agent.versions_run) - 1
    )  # the last one was cut short
    assert last.episode == len(agent.versions_run) and last.mode == robot_pb2.RobotMode.ROBOT_MODE_IDLE
    assert last.inference_p50_ms > 0 and last.inference_p99_ms >= last.inference_p50_ms
    assert any(s.mode == robot_pb2.RobotMode.ROBOT_MODE_RUNNING for s in statuses)
