"""The robot agent process: episode after episode of the policy the fleet says, its status on the wire.

    agent = RobotAgent(cfg, robot, home)        # cfg: ServiceConfig[RobotSettings]
    agent.run(stop, episodes=None)              # until `stop` (SIGINT/SIGTERM in `m2r robot`)

At each episode start the watcher (services.robot.watcher) says which version runs; a new one is swapped
in only there, never during an episode. With no version yet the agent waits (mode IDLE). A protective
stop ends the episode and parks the agent in PROTECTIVE_STOP (no new episode) until it is restarted.

On the wire (proto/KEYS.md): `m2r/<fleet>/robot/<id>/status` (RobotStatus, status_hz, put with
congestion control DROP: the newest status matters, an old one may go), the liveliness token
`m2r/<fleet>/alive/robot/<id>`, and the watcher's subscription to model announcements (following
`promoted`: also to the alias's changes, and a query for it at start).

Trusted keys are M2R_HOME/keys (the trainer's own public key, keys/trusted/*.pub), read at start and again
when a version's signature does not verify (a key rotated in later), unless `trusted` is given.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from pathlib import Path

from m2r.v1 import robot_pb2
from services.common import wire
from services.common.config import ServiceConfig
from services.common.errors import ConfigError
from services.common.keys import FleetKeys
from services.common.session import open_session
from services.robot.robot import Robot
from services.robot.runtime import PolicyRuntime
from services.robot.settings import RobotSettings
from services.robot.transitions import SUBTASK_ENUM
from services.robot.watcher import ModelWatcher

log = logging.getLogger("m2r.robot")

MODE_ENUM = {
    "idle": robot_pb2.RobotMode.ROBOT_MODE_IDLE,
    "running": robot_pb2.RobotMode.ROBOT_MODE_RUNNING,
    "holding": robot_pb2.RobotMode.ROBOT_MODE_HOLDING,
    "protective_stop": robot_pb2.RobotMode.ROBOT_MODE_PROTECTIVE_STOP,
}
WAIT_FOR_POLICY_S = 0.5


class RobotAgent:
    def __init__(
        self, cfg: ServiceConfig[RobotSettings], robot: Robot, home: Path, *, trusted: list | None = None
    ) -> None:
        from trainer.registry import signing, store

        self.cfg = cfg
        self.settings = s = cfg.service
        self.robot = robot
        self.home = Path(home)
        self.keys = FleetKeys(cfg.common.fleet)
        self.trusted = trusted if trusted is not None else signing.trusted_keys(self.home / "keys")
        # Given keys are a fixed set; read from the home, they are read again after a key rotation.
        self.trusted_keys_dir = None if trusted is not None else self.home / "keys"
        self.registry_root = Path(s.registry) if s.registry else store.models_root(self.home)
        self.cache_root = Path(s.cache) if s.cache else self.home / "robot" / "models"
        self.rule = s.transitions.rule()
        self.counters: Counter[str] = Counter()
        self.episode = 0
        self.mode = "idle"
        self.hold_reason = ""
        self.runtime: PolicyRuntime | None = None
        self.watcher: ModelWatcher | None = None
        self.outcomes: list[str] = []
        self.versions_run: list[str] = []  # the version of each episode, in order

    # -- status ---------------------------------------------------------------------------------------
    def status(self) -> robot_pb2.RobotStatus:
        rt, w = self.runtime, self.watcher
        mode, reason = self.mode, self.hold_reason
        if rt is not None and mode == "running":
            mode, reason = rt.mode, rt.hold_reason
        msg = robot_pb2.RobotStatus(
            robot_id=self.settings.robot_id,
            stamp_wall_ns=time.time_ns(),
            policy_version=w.current.version if w is not None and w.current is not None else "",
            subtask=SUBTASK_ENUM.get(rt.subtask, 0) if rt is not None and mode != "idle" else 0,
            episode=self.episode,
            mode=MODE_ENUM.get(mode, robot_pb2.RobotMode.ROBOT_MODE_UNSPECIFIED),
            hold_reason=reason,
        )
        counters = dict(self.counters)
        if w is not None:
            c = w.counters
            counters.update(
                swaps=c.swaps,
                refused_versions=c.refused_versions,
                fetched=c.fetched,
                fetch_failures=c.fetch_failures,
                announcements=c.announcements,
                alias_changes=c.alias_changes,
                trusted_key_rereads=c.trusted_key_rereads,
            )
        if rt is not None:
            counters["steps"] = rt.steps_total + self.counters.get("steps", 0)
            msg.inference_p50_ms, msg.inference_p99_ms = rt.inference.percentiles()
        msg.counters.update({k: int(v) for k, v in counters.items()})
        msg.interventions.update({k: int(v) for k, v in self.robot.interventions.snapshot().items()})
        return msg

    def _publish_status(self, publisher, stop: threading.Event) -> None:
        period = 1.0 / self.settings.status_hz
        while True:
            publisher.put(wire.encode(self.status()))
            if stop.wait(period):
                publisher.put(wire.encode(self.status()))  # the last word: how it ended
                return

    # -- the episode loop -----------------------------------------------------------------------------
    def make_watcher(self, session) -> ModelWatcher:
        """The watcher of the configured policy, refusing versions this robot cannot feed."""
        s = self.settings
        return ModelWatcher(
            session,
            self.keys,
            s.policy_name,
            s.policy,
            self.trusted,
            self.registry_root,
            self.cache_root,
            fetch_timeout_s=s.fetch_timeout_s,
            device=s.device,
            trusted_keys_dir=self.trusted_keys_dir,
            observation_spec=self.robot.observation_spec,
            control_hz=s.control_hz,
        )

    def run(self, stop: threading.Event, episodes: int | None = None) -> int:
        """Run until `stop` or `episodes` episodes; 0 when it ended in order, 1 after a protective stop."""
        import zenoh

        s = self.settings
        with open_session(self.cfg.common.zenoh) as session:
            token = session.liveliness().declare_token(self.keys.alive("robot", s.robot_id))
            publisher = session.declare_publisher(
                self.keys.robot_status(s.robot_id),
                encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(
                    wire.schema_name(robot_pb2.RobotStatus)
                ),
                congestion_control=zenoh.CongestionControl.DROP,
            )
            self.watcher = self.make_watcher(session)
            self.watcher.start()
            status_stop = threading.Event()
            status_thread = threading.Thread(
                target=self._publish_status,
                args=(publisher, status_stop),
                name="m2r-robot-status",
                daemon=True,
            )
            status_thread.start()
            try:
                with self.robot:
                    return self._episodes(stop, episodes)
            finally:
                self.mode = "protective_stop" if self.mode == "protective_stop" else "idle"
                status_stop.set()
                status_thread.join(5.0)
                self.watcher.close()
                publisher.undeclare()
                token.undeclare()

    def _episodes(self, stop: threading.Event, episodes: int | None) -> int:
        s = self.settings
        waiting_logged = False
        while not stop.is_set() and (episodes is None or self.episode < episodes):
            loaded, swapped = self.watcher.select()
            if loaded is None:
                if not waiting_logged:
                    log.info("no version of %s to run yet (%s): waiting", s.policy_name, s.policy)
                    waiting_logged = True
                self.mode = "idle"
                stop.wait(WAIT_FOR_POLICY_S)
                continue
            waiting_logged = False
            if self.runtime is None or swapped:
                pace = s.pace if s.backend == "twin" else 1.0
                try:
                    runtime = PolicyRuntime(
                        self.robot,
                        loaded,
                        rule=self.rule,
                        control_hz=s.control_hz,
                        wall_period_s=(1.0 / s.control_hz / pace) if pace > 0 else None,
                    )
                except ConfigError as e:
                    # The watcher checks this as it loads; should a version still fail here, it is refused
                    # like one that failed loading, and the version before it (if any) keeps running.
                    self.watcher.refuse_current(str(e))
                    continue
                if self.runtime is not None:
                    self.counters["steps"] += self.runtime.steps_total
                self.runtime = runtime
            seed = s.seed + self.episode
            self.episode += 1
            self.versions_run.append(loaded.version)
            log.info("episode %d (seed %d) with %s/%s", self.episode, seed, s.policy_name, loaded.version)
            self.mode = "running"
            self.robot.begin_episode(seed)
            result = self.runtime.run_episode(stop=stop)
            end = getattr(self.robot, "end_episode", None)
            if end is not None and result.outcome != "protective_stop":
                end()
            self.counters[f"episodes_{result.outcome}"] += 1
            self.outcomes.append(result.outcome)
            log.info(
                "episode %d: %s after %d steps (reached %s)",
                self.episode,
                result.outcome,
                result.steps,
                result.reached,
            )
            if result.outcome == "protective_stop":
                self.mode, self.hold_reason = "protective_stop", self.runtime.hold_reason
                log.error("protective stop: no further episodes until the agent is restarted")
                stop.wait()
                return 1
            self.mode = "idle"
            if stop.wait(s.episode_pause_s):
                break
        return 0
