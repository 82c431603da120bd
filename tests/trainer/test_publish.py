"""Versions over Zenoh through a real router: fetched by another session into another directory, verified
there; a tampered or foreign-signed version is refused naming the file."""

from __future__ import annotations

import os
import queue
import shutil
import time
from pathlib import Path

import pytest
import zenoh

from services.common.config import ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import open_session
from tests.trainer.conftest import POLICY, make_version
from trainer.registry import signing, store
from trainer.registry.announce import decode_announcement
from trainer.registry.errors import FetchError, IntegrityError, SignatureError
from trainer.registry.publish import fetch_version, publish_announcement, serve_version

KEYS = FleetKeys("test")


def client(router) -> zenoh.Session:
    return open_session(ZenohSettings(mode="client", connect=[router.endpoint], connect_timeout_s=10.0))


def test_fetch_over_zenoh_verifies_in_another_directory(router, home: Path, tmp_path: Path) -> None:
    path = make_version(home, subtasks=("GraspBottle", "Rotate"))
    robot_keys = tmp_path / "robot" / "keys" / "trusted"
    robot_keys.mkdir(parents=True)
    shutil.copy(home / "keys" / "trainer-ed25519.pub", robot_keys / "trainer.pub")
    trusted = signing.trusted_keys(robot_keys.parent)
    dest = tmp_path / "robot" / "models"
    with client(router) as trainer_session, client(router) as robot_session:
        server = serve_version(trainer_session, KEYS, path, chunk_bytes=4096)  # many chunks per weight file
        try:
            got = fetch_version(robot_session, KEYS, POLICY, "v0001", dest, trusted, timeout_s=5.0)
        finally:
            server.close()
    assert got == dest / POLICY / "v0001"
    loaded = store.load_version(got, trusted)
    assert (
        loaded.manifest_sha256
        == store.verify_version(path, signing.trusted_keys(home / "keys")).manifest_sha256
    )
    for entry in loaded.manifest["files"]:
        assert (got / entry["path"]).read_bytes() == (path / entry["path"]).read_bytes()
    assert server.queries > len(loaded.manifest["files"]) + 2  # chunked
    assert not [p for p in got.parent.iterdir() if p.name.startswith(".fetch")]
    # fetching again is a no-op that re-verifies
    assert fetch_version(None, KEYS, POLICY, "v0001", dest, trusted) == got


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


def test_fetch_rejects_a_tampered_file_naming_it_and_keeps_nothing(
    router, home: Path, tmp_path: Path
) -> None:
    path = make_version(home)
    served = tampered_copy(path, tmp_path / "served", "GraspBottle.global.safetensors")
    trusted = signing.trusted_keys(home / "keys")
    dest = tmp_path / "robot"
    with client(router) as a, client(router) as b:
        server = serve_version(a, KEYS, served)
        try:
            with pytest.raises(
                IntegrityError, match=r"GraspBottle.global.safetensors: sha256 .* does not match"
            ):
                fetch_version(b, KEYS, POLICY, "v0001", dest, trusted, timeout_s=5.0)
        finally:
            server.close()
    assert list((dest / POLICY).iterdir()) == []


def test_fetch_rejects_a_foreign_signature_before_asking_for_weights(
    router, home: Path, tmp_path: Path
) -> None:
    path = make_version(home)
    stranger = signing.load_or_create_signer(tmp_path / "stranger")
    with client(router) as a, client(router) as b:
        server = serve_version(a, KEYS, path)
        try:
            with pytest.raises(SignatureError, match=r"manifest\.sig: the signature does not verify"):
                fetch_version(b, KEYS, POLICY, "v0001", tmp_path / "robot", [stranger.public], timeout_s=5.0)
        finally:
            server.close()
    assert server.queries == 2  # manifest.json and manifest.sig only
    assert not (tmp_path / "robot" / POLICY / "v0001").exists()


def test_fetch_of_an_unserved_version_fails_clearly(router, home: Path, tmp_path: Path) -> None:
    path = make_version(home)
    with client(router) as a, client(router) as b:
        server = serve_version(a, KEYS, path)
        try:
            with pytest.raises(FetchError, match=r"v0002/manifest.json: no reply within"):
                fetch_version(b, KEYS, POLICY, "v0002", tmp_path / "robot", [], timeout_s=1.0)
            replies = list(b.get(KEYS.model_file(POLICY, "v0001", "secret.txt"), timeout=2.0))
            assert len(replies) == 1 and replies[0].ok is None
            assert "not a file of bottle-cap/v0001" in replies[0].err.payload.to_bytes().decode()
        finally:
            server.close()
    assert server.bad_queries == 1


def test_announcement_reaches_a_subscriber(router, home: Path) -> None:
    path = make_version(home)
    got: queue.Queue[bytes] = queue.Queue()
    with client(router) as a, client(router) as b:
        sub = b.declare_subscriber(KEYS.model_announce(POLICY), lambda s: got.put(s.payload.to_bytes()))
        try:
            time.sleep(0.3)  # let the router learn of the subscriber
            publish_announcement(a, KEYS, path, signing.trusted_keys(home / "keys"))
            ann = decode_announcement(got.get(timeout=5.0))
        finally:
            sub.undeclare()
    assert (ann.policy, ann.version) == (POLICY, "v0001") and len(ann.signature) == 64
