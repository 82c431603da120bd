"""Which version the next episode runs, from the registry: promote and rollback at the next episode,
fixed versions, and versions that fail verification refused while the current one keeps running."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from services.common.keys import FleetKeys
from services.robot.watcher import ModelWatcher
from tests.robot.conftest import POLICY, smoke_version
from trainer.registry import aliases, signing, store

KEYS = FleetKeys("test")


def watcher(home: Path, selector: str, tmp_path: Path) -> ModelWatcher:
    trusted = signing.trusted_keys(home / "keys")
    return ModelWatcher(None, KEYS, POLICY, selector, trusted, store.models_root(home), tmp_path / "cache")


def corrupt(path: Path, name: str) -> None:
    os.chmod(path, 0o755)
    target = path / name
    os.chmod(target, 0o644)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))


def test_promote_and_rollback_take_effect_at_the_next_selection(home: Path, tmp_path: Path) -> None:
    smoke_version(home)
    smoke_version(home)
    root, trusted = store.models_root(home), signing.trusted_keys(home / "keys")
    w = watcher(home, "promoted", tmp_path)
    assert w.select() == (None, False)  # nothing promoted yet: nothing to run
    aliases.promote(root, POLICY, "v0001", trusted)
    loaded, changed = w.select()
    assert (loaded.version, changed) == ("v0001", True)
    assert w.select() == (loaded, False)  # same version: the same loaded networks, no reload
    aliases.promote(root, POLICY, "v0002", trusted)
    assert w.select()[0].version == "v0002" and w.counters.swaps == 1
    aliases.rollback(root, POLICY, trusted)
    loaded, changed = w.select()
    assert (loaded.version, changed) == ("v0001", True) and w.counters.swaps == 2


def test_latest_follows_the_registry_and_a_fixed_version_stays(home: Path, tmp_path: Path) -> None:
    smoke_version(home)
    latest, fixed = watcher(home, "latest", tmp_path), watcher(home, "v0001", tmp_path)
    assert latest.select()[0].version == "v0001" and fixed.select()[0].version == "v0001"
    smoke_version(home)
    assert latest.select()[0].version == "v0002"
    assert fixed.select() == (fixed.current, False) and fixed.current.version == "v0001"


@pytest.mark.parametrize("damaged", ["GraspCap.local.safetensors", "config.json", "manifest.json"])
def test_a_version_that_does_not_verify_is_refused_and_the_current_keeps_running(
    home: Path, tmp_path: Path, damaged: str
) -> None:
    smoke_version(home)
    w = watcher(home, "latest", tmp_path)
    assert w.select()[0].version == "v0001"
    bad = smoke_version(home)
    corrupt(bad, damaged)
    loaded, changed = w.select()
    assert (loaded.version, changed) == ("v0001", False)
    assert w.counters.refused_versions == 1 and "v0002" in w.counters.refused
    assert w.select() == (loaded, False) and w.counters.refused_versions == 1  # not tried again
    smoke_version(home)  # a good v0003 after the bad one is taken
    assert w.select()[0].version == "v0003"


def test_a_version_signed_by_an_untrusted_key_is_refused(home: Path, tmp_path: Path) -> None:
    smoke_version(home)
    stranger = signing.load_or_create_signer(tmp_path / "stranger")
    w = ModelWatcher(None, KEYS, POLICY, "latest", [stranger.public], store.models_root(home), tmp_path / "c")
    assert w.select() == (None, False)
    assert "does not verify" in w.counters.refused["v0001"]
    assert w.counters.trusted_key_rereads == 0  # a given set of keys has no directory to read again


def test_a_malformed_version_selector_is_refused_up_front(home: Path, tmp_path: Path) -> None:
    from trainer.registry.errors import RegistryError

    with pytest.raises(RegistryError, match="not a version name"):
        watcher(home, "newest", tmp_path)


def test_a_version_that_reads_more_f_t_rows_than_the_robot_keeps_is_refused(
    home: Path, tmp_path: Path
) -> None:
    """Checked against the robot's observation spec when the version loads, not at its first episode."""
    from services.robot.robot import ObservationSpec
    from trainer.profiles import get_profile

    smoke_version(home)  # reads 50 rows a step: a control period of its F/T history at 500 Hz
    trusted = signing.trusted_keys(home / "keys")
    spec = ObservationSpec(wrench_window=56)
    w = ModelWatcher(
        None, KEYS, POLICY, "latest", trusted, store.models_root(home), tmp_path / "c", observation_spec=spec
    )
    assert w.select()[0].version == "v0001"
    smoke_version(home, profile=get_profile("smoke", wrench_window=60))
    loaded, changed = w.select()
    assert (loaded.version, changed) == ("v0001", False) and w.counters.refused_versions == 1
    assert "reads 60 F/T samples per step; the robot keeps 56" in w.counters.refused["v0002"]


def test_the_counters_change_under_the_lock_and_a_repeated_alias_change_counts_once(
    home: Path, tmp_path: Path
) -> None:
    from types import SimpleNamespace

    from services.robot.watcher import WatcherCounters

    smoke_version(home)
    w = watcher(home, "promoted", tmp_path)

    class Guarded(WatcherCounters):
        def __setattr__(self, name, value) -> None:
            assert w._lock.locked(), f"{name} changed without the lock"
            super().__setattr__(name, value)

    with w._lock:
        w.counters = Guarded()
    bad = SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: b"\xff not a message"), key_expr="k")
    w._on_announcement(bad)
    w._on_alias_change(bad)
    change = SimpleNamespace(
        policy=POLICY, alias="promoted", version="v0001", changed_wall_ns=5, previous="", action="promote"
    )
    w._take_alias(change, "announced")
    w._take_alias(change, "asked for")  # the answer to asking, the same change: not another one
    assert w.counters.alias_changes == 1
    assert (w.counters.bad_announcements, w.counters.bad_alias_changes) == (1, 1)
    assert w.select()[0].version == "v0001"
    w._take_alias(SimpleNamespace(**{**vars(change), "changed_wall_ns": 6}), "announced")
    assert w.counters.alias_changes == 2
