"""Alias changes over Zenoh through a real router: `m2r models promote` / `rollback` announce them, the
trainer service answers for them, and a promote with no router in reach says the robots were not told."""

from __future__ import annotations

import json
import queue
from pathlib import Path

import pytest
import zenoh

from m2r.v1 import models_pb2
from services.cli import main as cli
from services.common.config import CommonConfig, ServiceConfig, ZenohSettings
from services.common.errors import WireError
from services.common.keys import FleetKeys
from services.common.session import open_session
from tests.conftest import free_port, wait_until
from tests.trainer.conftest import POLICY, make_version
from trainer.registry import aliases, signing, store
from trainer.registry.alias_wire import (
    current_alias,
    decode_alias_change,
    encode_alias_change,
    query_alias,
)
from trainer.registry.errors import FetchError
from trainer.service import TrainerService
from trainer.settings import TrainerSettings

FLEET = "test"
KEYS = FleetKeys(FLEET)
PROBE = b"probe"


def client(router) -> zenoh.Session:
    return open_session(ZenohSettings(connect=[router.endpoint], connect_timeout_s=10.0))


def models(home: Path, *args: str) -> int:
    return cli.main(["models", "--home", str(home), *args])


def test_the_alias_key_and_records_say_what_moved_the_alias(home: Path) -> None:
    assert KEYS.model_alias(POLICY, "promoted") == "m2r/test/models/bottle-cap/alias/promoted"
    assert KEYS.model_aliases(POLICY) == "m2r/test/models/bottle-cap/alias/*"
    root = store.models_root(home)
    for _ in range(2):
        make_version(home)
    keys = signing.trusted_keys(home / "keys")
    assert current_alias(root, POLICY, "promoted") is None
    latest = current_alias(root, POLICY, "latest")
    assert (latest.version, latest.previous, latest.action) == ("v0002", "v0001", "write")
    aliases.promote(root, POLICY, "1", keys)
    aliases.promote(root, POLICY, "2", keys)
    aliases.rollback(root, POLICY, keys)
    change = current_alias(root, POLICY, "promoted")
    assert (change.policy, change.alias, change.version) == (POLICY, "promoted", "v0001")
    assert (change.previous, change.action) == ("v0002", "rollback") and change.changed_wall_ns > 0
    assert decode_alias_change(encode_alias_change(change)) == change
    bad = models_pb2.AliasChange(policy=POLICY, alias="promoted", version="newest")
    with pytest.raises(WireError, match="'newest' is not a version name"):
        decode_alias_change(encode_alias_change(bad))


def subscribe_changes(router, session: zenoh.Session) -> queue.Queue:
    """AliasChanges of `promoted` as they arrive, once the subscription is known to be routed."""
    got: queue.Queue = queue.Queue()
    key = KEYS.model_alias(POLICY, "promoted")
    probed: list[bytes] = []

    def on_sample(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if payload == PROBE:
            probed.append(payload)
        else:
            got.put(decode_alias_change(payload))

    session.declare_subscriber(key, on_sample)
    with client(router) as prober:
        assert wait_until(lambda: prober.put(key, PROBE) or bool(probed), 10.0, 0.1)
    return got


def test_cli_promote_and_rollback_announce_the_alias(router, home: Path, capsys) -> None:
    make_version(home)
    make_version(home)
    to_router = ("--connect", router.endpoint, "--fleet", FLEET)
    with client(router) as robot:
        got = subscribe_changes(router, robot)
        assert models(home, "promote", "1", *to_router) == 0
        out = capsys.readouterr().out
        assert "'promoted' is now v0001" in out
        assert f"announced on {KEYS.model_alias(POLICY, 'promoted')}" in out
        first = got.get(timeout=10)
        assert (first.policy, first.version, first.previous, first.action) == (POLICY, "v0001", "", "promote")
        assert models(home, "promote", "2", "--json", *to_router) == 0
        shown = json.loads(capsys.readouterr().out)
        assert shown["announced"] is True and shown["version"] == "v0002" and shown["error"] == ""
        second = got.get(timeout=10)
        assert (second.version, second.previous, second.action) == ("v0002", "v0001", "promote")
        assert second.changed_wall_ns > first.changed_wall_ns
        assert models(home, "rollback", *to_router) == 0
        third = got.get(timeout=10)
        assert (third.version, third.previous, third.action) == ("v0001", "v0002", "rollback")
        # Promoting what is promoted changes nothing and tells the robots again.
        assert models(home, "promote", "1", *to_router) == 0
        again = got.get(timeout=10)
        assert again == third
    assert aliases.resolve(store.models_root(home), POLICY, "promoted") == "v0001"


def test_cli_with_no_router_keeps_the_change_and_says_the_robots_were_not_told(
    home: Path, tmp_path: Path, capsys
) -> None:
    make_version(home)
    config = tmp_path / "unreachable.toml"
    config.write_text(
        f'fleet = "{FLEET}"\n[zenoh]\nconnect = ["tcp/127.0.0.1:{free_port()}"]\nconnect_timeout_s = 0.5\n'
    )
    assert models(home, "promote", "1", "--config", str(config)) == 3
    captured = capsys.readouterr()
    assert "'promoted' is now v0001" in captured.out
    assert "the robots were NOT told" in captured.err and "Unable to connect" in captured.err
    assert "run `m2r models promote v0001` again" in captured.err
    assert aliases.resolve(store.models_root(home), POLICY, "promoted") == "v0001"  # the change stands


def test_cli_with_a_bad_config_changes_nothing(home: Path, tmp_path: Path, capsys) -> None:
    make_version(home)
    config = tmp_path / "typo.toml"
    config.write_text('fleet = "lab"\n[zenoh]\nconect = ["tcp/127.0.0.1:7447"]\n')
    assert models(home, "promote", "1", "--config", str(config)) == 2
    err = capsys.readouterr().err
    assert "m2r models: bad configuration" in err and "conect" in err
    assert aliases.read_alias(store.policy_dir(store.models_root(home), POLICY), "promoted") is None


def first_answer(session: zenoh.Session, timeout_s: float = 10.0):
    """query_alias once the server's queryable is routed (until then nobody answers: FetchError)."""
    answers: list = []

    def ask() -> bool:
        try:
            answers.append(query_alias(session, KEYS, POLICY, "promoted", timeout_s=2.0))
        except FetchError:
            return False
        return True

    assert wait_until(ask, timeout_s, 0.2), "the trainer service never answered for the alias"
    return answers[0]


def test_the_trainer_service_answers_for_the_alias(router, home: Path) -> None:
    make_version(home)
    make_version(home)
    root, keys = store.models_root(home), signing.trusted_keys(home / "keys")
    zs = ZenohSettings(connect=[router.endpoint], connect_timeout_s=10.0)
    cfg = ServiceConfig(CommonConfig(fleet=FLEET, zenoh=zs), TrainerSettings(policy=POLICY))
    with client(router) as trainer_session, client(router) as robot:
        service = TrainerService(cfg, home=home, session=trainer_session)
        service.start(long_running=True)  # what `m2r trainer --watch` and `--serve-only` do
        try:
            assert first_answer(robot) is None  # the server answered: nothing is promoted yet
            aliases.promote(root, POLICY, "2", keys)
            change = query_alias(robot, KEYS, POLICY, "promoted")
            assert (change.version, change.previous, change.action) == ("v0002", "", "promote")
            aliases.promote(root, POLICY, "1", keys)  # read at each query: the registry as it is now
            change = query_alias(robot, KEYS, POLICY, "promoted")
            assert (change.version, change.previous) == ("v0001", "v0002")
            assert query_alias(robot, KEYS, POLICY, "latest").version == "v0002"
            unknown = list(robot.get(KEYS.model_alias(POLICY, "nightly"), timeout=5.0))
            assert len(unknown) == 1 and unknown[0].ok is None
            assert "no such alias is set" in unknown[0].err.payload.to_bytes().decode()
        finally:
            service.close()
        with pytest.raises(FetchError, match=r"no reply within 1\.0 s"):
            query_alias(robot, KEYS, POLICY, "promoted", timeout_s=1.0)
