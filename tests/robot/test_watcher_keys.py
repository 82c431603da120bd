"""Trainer key rotation: a robot started trusting K1 re-reads its trusted keys when a signature does not
verify, so a version signed by K2 (copied into keys/trusted/ later) is taken at the next episode without a
restart, while one signed by a key it does not trust is still refused and the current keeps running."""

from __future__ import annotations

from pathlib import Path

from services.common.config import ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import open_session
from services.robot.watcher import ModelWatcher
from tests.conftest import wait_until
from tests.robot.conftest import POLICY, smoke_version
from trainer.registry import signing, store
from trainer.registry.publish import publish_announcement, serve_version

KEYS = FleetKeys("test")


def rotate_key(home: Path) -> signing.PublicKey:
    """The trainer makes a fresh signing key (the old one is gone); its public key."""
    for suffix in (".key", ".pub"):
        (home / "keys" / f"{signing.KEY_NAME}{suffix}").unlink()
    return signing.load_or_create_signer(home / "keys").public


def trust(keys_dir: Path, name: str, key: signing.PublicKey) -> None:
    (keys_dir / "trusted").mkdir(parents=True, exist_ok=True)
    (keys_dir / "trusted" / f"{name}.pub").write_bytes(key.pem())


def test_a_rotated_key_is_trusted_at_the_next_episode_and_a_stranger_still_refused(
    router, tmp_path: Path
) -> None:
    trainer_home, robot_keys = tmp_path / "trainer", tmp_path / "robot" / "keys"
    v1 = smoke_version(trainer_home)
    k1 = signing.load_or_create_signer(trainer_home / "keys").public
    k2 = rotate_key(trainer_home)
    v2 = smoke_version(trainer_home)
    k3 = rotate_key(trainer_home)  # the robot never trusts this one
    v3 = smoke_version(trainer_home)
    trust(robot_keys, "trainer", k1)
    zs = ZenohSettings(connect=[router.endpoint], connect_timeout_s=10.0)
    with open_session(zs) as trainer, open_session(zs) as robot:
        servers = [serve_version(trainer, KEYS, v) for v in (v1, v2, v3)]
        w = ModelWatcher(
            robot,
            KEYS,
            POLICY,
            "latest",
            signing.trusted_keys(robot_keys),
            None,
            tmp_path / "robot" / "cache",
            trusted_keys_dir=robot_keys,
            key_reread_s=0.0,  # every signature failure re-reads (the rate limit: the next test)
        )
        w.start()

        def announce_until(path: Path, done) -> bool:
            # The first put may beat the robot's subscription through the router.
            signers = [k1, k2, k3]
            return wait_until(
                lambda: done() or publish_announcement(trainer, KEYS, path, signers) or done(), 30, 0.3
            )

        try:
            assert announce_until(v1, lambda: w.desired() == "v0001")
            assert w.select()[0].version == "v0001" and w.counters.trusted_key_rereads == 0

            trust(robot_keys, "trainer-2", k2)  # the operator copies the rotated key to the robot
            assert announce_until(v2, lambda: w.desired() == "v0002")
            loaded, swapped = w.select()
            assert (loaded.version, swapped) == ("v0002", True)
            assert w.counters.trusted_key_rereads >= 1 and w.counters.refused == {}

            assert announce_until(v3, lambda: "v0003" in w.counters.refused)
            assert w.select() == (loaded, False)  # the current keeps running
            why = w.counters.refused["v0003"]
            assert (
                "does not verify with any trusted key" in why
                and f"re-reading the trusted keys in {robot_keys}" in why
            )
            assert not (tmp_path / "robot" / "cache" / POLICY / "v0003").exists()
        finally:
            w.close()
            for server in servers:
                server.close()


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_the_trusted_keys_are_read_at_most_once_per_interval(home: Path, tmp_path: Path) -> None:
    """A version refused for its signature while a re-read is not due is taken once the keys are read
    again and trust its signer; reading them is rate-limited however often versions fail."""
    smoke_version(home)
    robot_keys = tmp_path / "robot-keys"
    trust(robot_keys, "trainer", signing.load_or_create_signer(home / "keys").public)
    clock = Clock()
    w = ModelWatcher(
        None,
        KEYS,
        POLICY,
        "latest",
        signing.trusted_keys(robot_keys),
        store.models_root(home),
        tmp_path / "cache",
        trusted_keys_dir=robot_keys,
        key_reread_s=60.0,
        clock=clock,
    )
    assert w.select()[0].version == "v0001"
    k2 = rotate_key(home)
    smoke_version(home)  # v0002, signed by a key the robot does not trust yet
    assert w.select()[0].version == "v0001"
    assert "v0002" in w.counters.refused and w.counters.trusted_key_rereads == 1  # read once, in vain
    trust(robot_keys, "trainer-2", k2)
    clock.now += 10.0
    assert w.select()[0].version == "v0001" and w.counters.trusted_key_rereads == 1  # not due yet
    clock.now += 50.0
    loaded, swapped = w.select()  # due: read again, k2 is trusted now, v0002 is tried again
    assert (loaded.version, swapped) == ("v0002", True)
    assert w.counters.trusted_key_rereads == 2 and w.counters.refused == {}
    assert w.counters.refused_versions == 1
