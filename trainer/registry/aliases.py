"""Aliases: small JSON pointers next to a policy's versions, replaced atomically under the policy lock.

latest.json     the newest version written (moved by write_version)
promoted.json   the version robots should run, moved only by `promote` and `rollback`:
                {"version": "v0003", "previous": ["v0001", "v0002"]}: rollback goes back one step

Each record also says what moved it ("action": write, promote or rollback) and from where ("replaced":
the version it pointed at before, "" for its first): what an alias change announces over Zenoh
(trainer.registry.alias_wire).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from trainer.fsutil import atomic_write_bytes
from trainer.registry import store
from trainer.registry.errors import RegistryError
from trainer.registry.signing import PublicKey

ALIASES = ("latest", "promoted")
FORMAT = "m2r.model-alias/1"


def _path(pdir: Path, alias: str) -> Path:
    if alias not in ALIASES:
        raise RegistryError(f"unknown alias {alias!r}; known: {', '.join(ALIASES)}")
    return pdir / f"{alias}.json"


def read_alias(pdir: Path, alias: str) -> dict[str, Any] | None:
    """The alias's record, or None when it was never set."""
    path = _path(Path(pdir), alias)
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        return None
    except ValueError as e:
        raise RegistryError(f"{path}: not JSON: {e}") from None
    if data.get("format") != FORMAT:
        raise RegistryError(f"{path}: format {data.get('format')!r} is not {FORMAT!r}")
    return data


def write_alias_locked(
    pdir: Path,
    alias: str,
    version: str,
    previous: list[str] | None = None,
    *,
    action: str = "write",
    replaced: str = "",
) -> dict[str, Any]:
    """Point `alias` at `version`; the caller holds store.policy_lock."""
    record = {
        "format": FORMAT,
        "version": version,
        "previous": previous or [],
        "updated_wall_ns": time.time_ns(),
        "action": action,
        "replaced": replaced,
    }
    atomic_write_bytes(_path(Path(pdir), alias), (json.dumps(record, indent=1) + "\n").encode())
    return record


def resolve(root: Path, policy: str, name: str) -> str:
    """A version name from "latest", "promoted", "v0003" or "3"; RegistryError when there is none."""
    pdir = store.policy_dir(root, policy)
    if name in ALIASES:
        record = read_alias(pdir, name)
        if record is None:
            raise RegistryError(f"policy {policy!r} has no {name!r} version yet")
        version = record["version"]
    else:
        version = store.version_name(int(name)) if name.isdigit() else name
        store.version_number(version)  # raises for a malformed name
    if not (pdir / version).is_dir():
        raise RegistryError(f"policy {policy!r} has no version {version} (under {pdir})")
    return version


def promote(root: Path, policy: str, name: str, trusted: list[PublicKey]) -> dict[str, Any]:
    """Point `promoted` at a version after verifying it; the one it replaces goes onto the rollback stack."""
    version = resolve(root, policy, name)
    store.verify_version(store.policy_dir(root, policy) / version, trusted)
    with store.policy_lock(root, policy) as pdir:
        current = read_alias(pdir, "promoted")
        if current is not None and current["version"] == version:
            return current
        previous = [*current["previous"], current["version"]] if current else []
        replaced = current["version"] if current else ""
        return write_alias_locked(pdir, "promoted", version, previous, action="promote", replaced=replaced)


def rollback(root: Path, policy: str, trusted: list[PublicKey]) -> dict[str, Any]:
    """Point `promoted` back at the version promoted before the current one (verified first)."""
    pdir = store.policy_dir(root, policy)
    with store.policy_lock(root, policy):
        current = read_alias(pdir, "promoted")
        if current is None or not current["previous"]:
            what = (
                "nothing is promoted" if current is None else f"{current['version']} was the first promoted"
            )
            raise RegistryError(f"policy {policy!r}: cannot roll back, {what}")
        target = current["previous"][-1]
        store.verify_version(pdir / target, trusted)
        return write_alias_locked(
            pdir, "promoted", target, current["previous"][:-1], action="rollback", replaced=current["version"]
        )
