"""Mutual TLS and the access-control list of deploy/zenoh/, over the doc's router on loopback.

Every session is opened the way services open theirs: the installed TOML's [zenoh] (with its json5
config_file) through services.common.session. A denied put returns normally on the sender, so every
ACL check is made on the receiving side: the denied samples are sent first, then allowed ones; once the
allowed ones have arrived (same links, in order) and a further wait has passed, nothing denied may have.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from services.common.config import ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import SessionError, demo_publisher, open_session
from services.master.agent import MasterAgent
from services.master.settings import MasterSettings
from tests.conftest import REPO, m2r_command, wait_until
from tests.deploy.conftest import ConfigRouter, Deployment, router_command
from tests.master.synthetic_rig import SyntheticRig
from tests.trainer.conftest import POLICY, make_version

KEYS = FleetKeys("lab")  # the fleet every deploy file names (checked in test_deploy_files)
SETTLE_S = 1.0  # how long to keep listening for denied samples after the allowed ones arrived


class Received:
    """(key, payload) of every sample a subscriber got."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> set[bytes]:
        with self.lock:
            return {p for _, p in self.samples}


def until_received(received: Received, wanted: set[bytes], send: Callable[[], None], timeout_s=15.0) -> None:
    """Call `send` every 0.2 s until every payload in `wanted` was received (subscriptions propagate
    asynchronously), then keep listening SETTLE_S."""

    def sent_and_arrived() -> bool:
        send()
        return wanted <= received.payloads()

    assert wait_until(sent_and_arrived, timeout_s, interval_s=0.2), f"missing {wanted - received.payloads()}"
    time.sleep(SETTLE_S)


# -- mutual TLS -------------------------------------------------------------------------------------------


def test_a_client_with_a_fleet_certificate_connects_and_a_put_round_trips(
    deployment: Deployment, tls_router: ConfigRouter
) -> None:
    got = Received()
    with deployment.session("ingest") as ingest, deployment.session("station-1") as station:
        ingest.declare_subscriber(KEYS.all_master_streams(), got)
        key = KEYS.master_stream("station-1", "joints")
        until_received(got, {b"hello"}, lambda: station.put(key, b"hello"))
    assert {k for k, _ in got.samples} == {key}


def refused(settings: ZenohSettings) -> str:
    with pytest.raises(SessionError) as e:
        open_session(dataclasses.replace(settings, connect_timeout_s=1.5)).close()
    return str(e.value)


def test_a_client_without_a_certificate_cannot_connect(
    deployment: Deployment, tls_router: ConfigRouter
) -> None:
    # The station's own config, trusting the router, but presenting no certificate.
    text = deployment.client_json5("station-1")
    anonymous, n = re.subn(r"\n\s*connect_(certificate|private_key): .*", "", text)
    anonymous = anonymous.replace("enable_mtls: true", "enable_mtls: false")
    assert n == 2 and "enable_mtls: false" in anonymous
    deployment.add_client("station-1-anon", like="station-1", json5_text=anonymous)
    assert "Unable to connect" in refused(deployment.zenoh_settings("station-1-anon"))
    # Nor in clear: the router listens on TLS only.
    assert "Unable to connect" in refused(ZenohSettings(connect=[f"tcp/127.0.0.1:{deployment.port}"]))


def test_a_certificate_from_another_ca_cannot_connect(
    deployment: Deployment, tls_router: ConfigRouter
) -> None:
    other = deployment.workdir / "pki-other"
    subprocess.run([REPO / "deploy/certs/make-test-ca.sh", "-s", "1", other], check=True, capture_output=True)
    # The right common name (station-1) and the fleet's CA as trust root, but signed by another CA.
    text = deployment.client_json5("station-1")
    text = text.replace(f"{deployment.etc}/certs/station-1", f"{other}/station-1")
    assert text.count(str(other)) == 2
    deployment.add_client("station-1-forged", like="station-1", json5_text=text)
    assert "Unable to connect" in refused(deployment.zenoh_settings("station-1-forged"))


def test_the_router_refuses_to_listen_in_clear(deployment: Deployment, tls_router: ConfigRouter) -> None:
    command = [*router_command(deployment), "--listen", "tcp/127.0.0.1:0"]
    result = subprocess.run(m2r_command(*command), capture_output=True, text=True, cwd=REPO, timeout=30)
    assert result.returncode == 1 and "listening" not in result.stdout
    assert "Unsupported protocol: tcp" in result.stderr


# -- the access-control list ------------------------------------------------------------------------------


def test_a_station_publishes_only_under_its_own_keys(
    deployment: Deployment, tls_router: ConfigRouter
) -> None:
    """The master's own publishers (declared, reliable, BLOCK): station-2's keys and models are refused."""
    streams, models = Received(), Received()
    with (
        deployment.session("ingest") as ingest,
        deployment.session("robot-1") as robot,
        deployment.session("station-1") as station,
    ):
        ingest.declare_subscriber(KEYS.all_master_streams(), streams)
        robot.declare_subscriber(f"{KEYS.prefix}/models/**", models)
        own = demo_publisher(station, KEYS.master_stream("station-1", "joints"), "m2r.v1.JointState")
        spoof = demo_publisher(station, KEYS.master_stream("station-2", "joints"), "m2r.v1.JointState")
        spoof_events = demo_publisher(
            station, KEYS.master_stream("station-2", "events"), "m2r.v1.EpisodeEvent"
        )
        model = demo_publisher(station, KEYS.model_announce("gaze"), "m2r.v1.ModelAnnouncement")

        def send() -> None:
            spoof.put(b"station-2 joints from station-1")
            spoof_events.put(b"station-2 events from station-1")
            model.put(b"model from station-1")
            station.put(KEYS.model_file("gaze", "v9", "weights.safetensors"), b"model file from station-1")
            own.put(b"own joints")

        until_received(streams, {b"own joints"}, send)
    assert {k for k, _ in streams.samples} == {KEYS.master_stream("station-1", "joints")}
    assert models.samples == []


def test_the_trainer_alone_publishes_and_serves_models(
    deployment: Deployment, tls_router: ConfigRouter
) -> None:
    announced = Received()
    files = KEYS.model_files("gaze", "v1")
    with (
        deployment.session("robot-1") as robot,
        deployment.session("trainer") as trainer,
        deployment.session("station-1") as station,
    ):
        robot.declare_subscriber(f"{KEYS.prefix}/models/**", announced)
        trainer.declare_queryable(files, lambda q: q.reply(q.key_expr, b"trainer's weights"))
        station.declare_queryable(files, lambda q: q.reply(q.key_expr, b"station's weights"))
        announce = demo_publisher(trainer, KEYS.model_announce("gaze"), "m2r.v1.ModelAnnouncement")
        until_received(announced, {b"gaze v1"}, lambda: announce.put(b"gaze v1"))
        key = KEYS.model_file("gaze", "v1", "weights.safetensors")
        replies = [r.ok.payload.to_bytes() for r in robot.get(key, timeout=5.0) if r.ok is not None]
    assert announced.payloads() == {b"gaze v1"}
    assert replies == [b"trainer's weights"]


def test_the_trainer_alone_announces_and_answers_for_aliases(
    deployment: Deployment, tls_router: ConfigRouter, tmp_path
) -> None:
    """The real `m2r models promote` on the trainer's installed config reaches the robot; the robot's
    query for the alias is answered by the trainer's alias server, never by a station's queryable."""
    from services.cli import main as cli
    from trainer.registry import store
    from trainer.registry.alias_wire import AliasServer, decode_alias_change

    home = tmp_path / "registry"
    make_version(home)
    changes = Received()
    key = KEYS.model_alias(POLICY, "promoted")
    promote = ["models", "--home", str(home), "promote", "1", "--config", str(deployment.toml("trainer"))]
    with (
        deployment.session("robot-1") as robot,
        deployment.session("trainer") as trainer,
        deployment.session("station-1") as station,
    ):
        robot.declare_subscriber(key, changes)
        server = AliasServer(trainer, KEYS, store.models_root(home), POLICY)
        station.declare_queryable(
            KEYS.model_aliases(POLICY), lambda q: q.reply(q.key_expr, b"station's alias")
        )

        def promoted() -> bool:  # the robot's subscription propagates asynchronously: promote again
            assert cli.main(promote) == 0
            return any(decode_alias_change(p).version == "v0001" for p in changes.payloads())

        assert wait_until(promoted, 15.0, 0.5)
        replies = list(robot.get(key, timeout=5.0))
        server.close()
    (answer,) = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
    assert decode_alias_change(answer).version == "v0001"  # the trainer's, not the station's


# (writer, key) pairs the router must drop: nobody but the owner writes a key.
DENIED = [
    ("station-1", KEYS.ack("station-1")),  # a station cannot acknowledge its own episodes
    ("station-1", KEYS.robot_status("robot-1")),
    ("station-1", KEYS.ingest_status()),
    ("robot-1", KEYS.master_stream("station-1", "joints")),
    ("robot-1", KEYS.model_announce("gaze")),
    ("robot-1", KEYS.robot_status("robot-2")),
    ("ingest", KEYS.master_stream("station-1", "joints")),
    ("ingest", KEYS.model_announce("gaze")),
    ("robot-1", KEYS.model_alias("gaze", "promoted")),  # a robot cannot promote for the fleet
    ("dashboard", KEYS.model_alias("gaze", "promoted")),
    ("trainer", KEYS.master_stream("station-1", "events")),
    ("trainer", KEYS.ack("station-1")),
    ("station-3", KEYS.master_stream("station-3", "joints")),  # a fleet certificate no rule names
]
ALLOWED = [
    ("station-1", KEYS.master_stream("station-1", "events")),
    ("ingest", KEYS.ack("station-1")),
    ("ingest", KEYS.ingest_status()),
    ("trainer", KEYS.model_announce("gaze")),
    ("trainer", KEYS.model_alias("gaze", "promoted")),
    ("robot-1", KEYS.robot_status("robot-1")),
]


def test_every_role_writes_only_its_own_keys(deployment: Deployment, tls_router: ConfigRouter) -> None:
    """The dashboard may receive everything under m2r/lab/**, so what it misses the router dropped."""
    if not deployment.toml("station-3").exists():
        subprocess.run(
            [REPO / "deploy/certs/make-test-ca.sh", "-n", "station-3", deployment.pki],
            check=True,
            capture_output=True,
        )
        for suffix in ("", "-key"):
            (deployment.etc / "certs" / f"station-3{suffix}.pem").write_bytes(
                (deployment.pki / f"station-3{suffix}.pem").read_bytes()
            )
        deployment.add_client("station-3", like="station-1")
    writers = sorted({w for w, _ in DENIED + ALLOWED})
    seen = Received()
    sessions = {w: deployment.session(w) for w in writers}
    try:
        with deployment.session("dashboard") as dashboard:
            dashboard.declare_subscriber(f"{KEYS.prefix}/**", seen)

            def send() -> None:
                for writer, key in DENIED + ALLOWED:
                    sessions[writer].put(key, json.dumps([writer, key]).encode())

            until_received(seen, {json.dumps(p).encode() for p in ALLOWED}, send)
    finally:
        for s in sessions.values():
            s.close()
    assert {tuple(json.loads(p)) for p in seen.payloads()} == set(ALLOWED)


def test_the_delivery_protocol_passes_the_acl(deployment: Deployment, tls_router: ConfigRouter) -> None:
    """The real `m2r ingest` (the doc's command) and a master agent on station-1's installed config: the
    episode is recorded before the ingest is up, so the ingest learns it from the repeated end event,
    fetches it all from the station's spool, commits and acks; the master then exits 0."""
    home = deployment.root / "var" / "lib" / "m2r"
    home.mkdir(parents=True, exist_ok=True)
    ingest_toml = deployment.toml("ingest")
    agent_cfg = load_master(deployment)
    agent = MasterAgent(agent_cfg, SyntheticRig(episodes=1, duration_s=0.3), home / "station-1-box")
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(agent.run(threading.Event(), 1, 40.0)))
    thread.start()
    log = open(home / "ingest.log", "wb")  # noqa: SIM115 - closed below
    ingest = subprocess.Popen(
        m2r_command("ingest", "--config", str(ingest_toml)),
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "M2R_HOME": str(home)},
        cwd=REPO,
    )
    try:
        thread.join(timeout=60)
        assert result == [0], (home / "ingest.log").read_text()
    finally:
        ingest.send_signal(signal.SIGTERM)
        rc = ingest.wait(timeout=30)
        log.close()
        thread.join(timeout=5)
    assert rc == 0, (home / "ingest.log").read_text()
    listed = subprocess.run(
        m2r_command("shards", "--home", str(home), "ls", "--json"), capture_output=True, text=True, cwd=REPO
    )
    (record,) = json.loads(listed.stdout)
    assert record["station"] == "station-1" and record["status"] == "committed"
    assert record["gaps_requested"] > 0  # it came through the spool queryable


def load_master(d: Deployment):
    from services.common.config import load_service_config

    cfg = load_service_config(d.toml("station-1"), "master", MasterSettings)
    cfg.service.pace = 0.0
    cfg.service.end_repeat_s = 0.3
    return cfg
