"""Alias changes over Zenoh: m2r.v1.AliasChange (proto/m2r/v1/models.proto) on
`m2r/<fleet>/models/<policy>/alias/<alias>`.

    change = current_alias(root, policy, "promoted")     # the alias now, from the registry (None: unset)
    publish_alias_change(session, keys, change)          # `m2r models promote` and `rollback` put it
    server = AliasServer(session, keys, root, policy)    # the trainer service answers queries for it
    query_alias(session, keys, policy, "promoted")       # a robot that starts later asks for it

Only the trainer role may put or serve these keys (deploy/zenoh/router.json5). A change names a version
and nothing more: a robot still fetches that version and verifies its signed manifest before running it,
so a forged change can at worst point at another genuinely signed version.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import zenoh

from m2r.v1 import models_pb2
from services.common import wire
from services.common.errors import M2RError, WireError
from services.common.keys import FleetKeys, check_name
from trainer.registry import aliases, store
from trainer.registry.errors import FetchError, RegistryError

log = logging.getLogger("m2r.trainer.aliases")

_ENCODING = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(wire.schema_name(models_pb2.AliasChange))


def alias_change(policy: str, alias: str, record: dict[str, Any]) -> models_pb2.AliasChange:
    """The message of an alias record (trainer.registry.aliases)."""
    return models_pb2.AliasChange(
        policy=policy,
        alias=alias,
        version=record["version"],
        previous=record.get("replaced", ""),
        changed_wall_ns=int(record.get("updated_wall_ns", 0)),
        action=record.get("action", ""),
    )


def current_alias(root: Path, policy: str, alias: str) -> models_pb2.AliasChange | None:
    """The alias as the registry under `root` holds it now; None when it was never set."""
    record = aliases.read_alias(store.policy_dir(root, policy), alias)
    return None if record is None else alias_change(policy, alias, record)


def encode_alias_change(change: models_pb2.AliasChange) -> bytes:
    return wire.encode(change)


def decode_alias_change(payload: bytes) -> models_pb2.AliasChange:
    """A received change, checked: names that can be key chunks, version names that are versions.
    Raises WireError naming what was wrong."""
    change = wire.decode(models_pb2.AliasChange, payload)
    try:
        check_name("policy", change.policy)
        check_name("alias", change.alias)
        store.version_number(change.version)
        if change.previous:
            store.version_number(change.previous)
    except M2RError as e:
        raise WireError(f"alias change {change.policy}/{change.alias}: {e}") from None
    return change


def publish_alias_change(session: zenoh.Session, keys: FleetKeys, change: models_pb2.AliasChange) -> str:
    """Put the change on its alias key; returns the key."""
    key = keys.model_alias(change.policy, change.alias)
    session.put(
        key,
        encode_alias_change(change),
        encoding=_ENCODING,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )
    return key


class AliasServer:
    """Answers queries for one policy's aliases from the registry directory, read at each query, so
    whoever asks hears what the last `m2r models promote` or `rollback` on this registry wrote."""

    def __init__(self, session: zenoh.Session, keys: FleetKeys, root: Path, policy: str) -> None:
        self.keys, self.root, self.policy = keys, Path(root), policy
        self.queries = 0
        self.bad_queries = 0
        self.queryable = session.declare_queryable(keys.model_aliases(policy), self._on_query, complete=True)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self._answer(query)
        finally:
            query.drop()  # final now, not when Python collects the object

    def _answer(self, query: zenoh.Query) -> None:
        asked = [
            a for a in aliases.ALIASES if query.key_expr.intersects(self.keys.model_alias(self.policy, a))
        ]
        try:
            changes = [c for c in (current_alias(self.root, self.policy, a) for a in asked) if c is not None]
        except RegistryError as e:
            self.bad_queries += 1
            log.error("cannot answer alias query %s: %s", query.key_expr, e)
            query.reply_err(str(e).encode())
            return
        if not changes:
            self.bad_queries += 1
            known = ", ".join(aliases.ALIASES)
            query.reply_err(
                f"{query.key_expr}: no such alias is set for {self.policy} (aliases: {known})".encode()
            )
            return
        self.queries += 1
        for change in changes:
            key = self.keys.model_alias(self.policy, change.alias)
            query.reply(key, encode_alias_change(change), encoding=_ENCODING)

    def close(self) -> None:
        self.queryable.undeclare()


def query_alias(
    session: zenoh.Session, keys: FleetKeys, policy: str, alias: str, *, timeout_s: float = 5.0
) -> models_pb2.AliasChange | None:
    """The alias as the fleet's registry server has it. None: the server answered that it is not set.
    FetchError: nobody answered (no trainer service serving the registry, or not routed yet)."""
    key = keys.model_alias(policy, alias)
    try:
        replies = list(session.get(key, timeout=timeout_s))
    except zenoh.ZError as e:
        raise FetchError(f"{key}: query failed: {e}") from None
    unset = None
    for reply in replies:
        if reply.ok is None:
            unset = reply.err.payload.to_bytes().decode("utf-8", errors="replace")
            continue
        try:
            change = decode_alias_change(reply.ok.payload.to_bytes())
        except WireError as e:
            raise FetchError(f"{key}: a bad reply: {e}") from None
        if (change.policy, change.alias) == (policy, alias):
            return change
    if unset is not None:
        log.info("%s: %s", key, unset)
        return None
    raise FetchError(f"{key}: no reply within {timeout_s} s (is a trainer service serving the registry?)")
