"""`m2r models`: list, show, verify, promote and roll back policy versions of M2R_HOME's registry.

    m2r models ls [--json]                 every version of every policy (or --policy P), with aliases
    m2r models show V [--json]             one version in full, verified (V: v0003, 3, latest, promoted)
    m2r models verify V [--json]           signature + every file's sha256; exit 1 naming the bad file
    m2r models promote V [--json]          point `promoted` at V (verified first), then announce it
    m2r models rollback [--json]           point `promoted` back at the version promoted before, announce it
    m2r models key [--json]                the trainer's public key (made on first use), to distribute

--policy P picks the policy (needed only when the registry holds more than one). Versions are verified
against M2R_HOME/keys: the trainer's own public key and keys/trusted/*.pub.

promote and rollback change the registry here, then put the change (m2r.v1.AliasChange) on
m2r/<fleet>/models/<policy>/alias/promoted, so robots following `promoted` switch at their next episode.
They reach the router as the trainer does: --config FILE (its [zenoh], e.g. /etc/m2r/trainer.toml: only
the trainer's certificate may announce) and/or --connect ENDPOINT, --fleet F. Promoting the version
already promoted changes nothing and announces it again.

Exit status: 0 ok; 1 a version failed verification; 2 bad usage or configuration, or no such policy or
version; 3 the alias changed here but no router was reachable, so running robots were not told.
Only the standard library is imported at top level.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

from services.common.cli_args import add_service_arguments

EXIT_OK = 0
EXIT_INVALID = 1
EXIT_USAGE = 2
EXIT_NOT_ANNOUNCED = 3
COMMANDS = ("ls", "show", "verify", "promote", "rollback", "key")
# An operator's command must not hang on a router that is down: the local change is made by then.
ANNOUNCE_CONNECT_TIMEOUT_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--home", type=Path, default=argparse.SUPPRESS, help="data directory (default: $M2R_HOME, else ./var)"
    )
    common.add_argument("--policy", default=argparse.SUPPRESS, help="the policy (default: the only one)")
    common.add_argument("--json", action="store_true", help="print JSON")
    announce = argparse.ArgumentParser(add_help=False)
    add_service_arguments(announce)
    parser.add_argument("--home", type=Path, help="data directory (default: $M2R_HOME, else ./var)")
    parser.add_argument("--policy", help="the policy (default: the only one in the registry)")
    sub = parser.add_subparsers(dest="models_command", metavar="{" + ",".join(COMMANDS) + "}", required=True)
    sub.add_parser("ls", parents=[common], help="list versions and aliases", description="list versions")
    told = " and announce it to the robots over Zenoh (--config/--connect: how to reach the router)"
    for name, text in (
        ("show", "everything about one version, verified"),
        ("verify", "check a version's signature and every file's sha256"),
        ("promote", "point the 'promoted' alias at a version (verified first)"),
    ):
        parents = [common, announce] if name == "promote" else [common]
        description = text + told if name == "promote" else text
        p = sub.add_parser(name, parents=parents, help=text, description=description)
        p.add_argument("version", help="v0003, 3, latest or promoted")
    sub.add_parser(
        "rollback",
        parents=[common, announce],
        help="'promoted' back to the previous promoted version",
        description="point 'promoted' back at the version promoted before the current one" + told,
    )
    sub.add_parser(
        "key",
        parents=[common],
        help="print the trainer's public key (made on first use)",
        description="print the trainer's ed25519 public key; copy it to a robot's keys/trusted/",
    )


def run(args: argparse.Namespace) -> int:
    from services.common.paths import m2r_home
    from trainer.registry import aliases, signing, store
    from trainer.registry.errors import IntegrityError, RegistryError, SignatureError

    home = (args.home or m2r_home()).resolve()
    keys_dir = home / "keys"
    root = store.models_root(home)
    try:
        if args.models_command == "key":
            signer = signing.load_or_create_signer(keys_dir)
            pub = keys_dir / f"{signing.KEY_NAME}.pub"
            if args.json:
                _print_json({"key_id": signer.key_id, "path": str(pub), "pem": signer.public.pem().decode()})
            else:
                print(f"# key id {signer.key_id}, file {pub}")
                print(signer.public.pem().decode(), end="")
            return EXIT_OK
        if args.models_command == "ls":
            return _ls(root, args)
        policy = _pick_policy(root, args.policy)
        trusted = signing.trusted_keys(keys_dir)
        if args.models_command in ("promote", "rollback"):
            # The configuration is checked before the registry changes: a typo must not leave a change
            # that was made but could not be announced.
            common = _announce_config(args)
            if common is None:
                return EXIT_USAGE
        if args.models_command == "rollback":
            record = aliases.rollback(root, policy, trusted)
            return _alias_done(common, policy, "rolled back", record, args.json)
        version = aliases.resolve(root, policy, args.version)
        if args.models_command == "promote":
            record = aliases.promote(root, policy, version, trusted)
            return _alias_done(common, policy, "promoted", record, args.json)
        path = store.policy_dir(root, policy) / version
        try:
            loaded = store.load_version(path, trusted)
        except (IntegrityError, SignatureError) as e:
            if args.json:
                _print_json({"policy": policy, "version": version, "verified": False, "error": str(e)})
            print(f"m2r models: {policy}/{version} does NOT verify: {e}", file=sys.stderr)
            return EXIT_INVALID
        if args.models_command == "verify":
            if args.json:
                _print_json(
                    {
                        "policy": policy,
                        "version": version,
                        "verified": True,
                        "signer_key_id": loaded.signer_key_id,
                    }
                )
            else:
                n_files = len(loaded.manifest["files"])
                print(f"{policy}/{version}: verified (signed by {loaded.signer_key_id}, {n_files} files)")
            return EXIT_OK
        return _show(root, policy, loaded, args.json)
    except (SignatureError, IntegrityError) as e:
        print(f"m2r models: {e}", file=sys.stderr)
        return EXIT_INVALID
    except RegistryError as e:
        print(f"m2r models: {e}", file=sys.stderr)
        return EXIT_USAGE


def _pick_policy(root: Path, policy: str | None) -> str:
    from trainer.registry import store
    from trainer.registry.errors import RegistryError

    if policy:
        if not store.policy_dir(root, policy).is_dir():
            raise RegistryError(f"no policy {policy!r} under {root}")
        return policy
    found = store.list_policies(root)
    if len(found) == 1:
        return found[0]
    if not found:
        raise RegistryError(f"no policies under {root}")
    raise RegistryError(f"several policies under {root} ({', '.join(found)}): pick one with --policy")


def _aliases_of(pdir: Path) -> dict[str, str]:
    from trainer.registry import aliases

    out = {}
    for alias in aliases.ALIASES:
        record = aliases.read_alias(pdir, alias)
        if record is not None:
            out[alias] = record["version"]
    return out


def _row(root: Path, policy: str, version: str, pointers: dict[str, str]) -> dict:
    from trainer.registry import store

    s = store.read_summary(store.policy_dir(root, policy) / version)
    manifest, prov = s["manifest"], s["provenance"]
    return {
        "policy": policy,
        "version": version,
        "created_wall_ns": manifest.get("created_wall_ns"),
        "profile": prov.get("profile", ""),
        "parent_version": prov.get("parent_version", ""),
        "code_version": prov.get("code_version", ""),
        "episodes": len(prov.get("shards", [])),
        "signer_key_id": manifest.get("signer_key_id", ""),
        "aliases": [a for a, v in pointers.items() if v == version],
        "metrics": s["metrics"],
    }


def _ls(root: Path, args: argparse.Namespace) -> int:
    from trainer.registry import store

    policies = [_pick_policy(root, args.policy)] if args.policy else store.list_policies(root)
    rows = []
    for policy in policies:
        pointers = _aliases_of(store.policy_dir(root, policy))
        rows += [_row(root, policy, v, pointers) for v in store.list_versions(root, policy)]
    if args.json:
        _print_json(rows)
        return EXIT_OK
    if not rows:
        print(f"no versions under {root}")
        return EXIT_OK
    header = ("policy", "version", "created (UTC)", "profile", "parent", "episodes", "aliases", "metrics")
    table = [header]
    for r in rows:
        metrics = r["metrics"] if isinstance(r["metrics"], dict) and "error" not in r["metrics"] else {}
        shown = ", ".join(f"{k}={v:.4g}" for k, v in list(metrics.items())[:3])
        more = f" (+{len(metrics) - 3})" if len(metrics) > 3 else ""
        table.append(
            (
                r["policy"],
                r["version"],
                _utc(r["created_wall_ns"]),
                r["profile"],
                r["parent_version"] or "-",
                str(r["episodes"]),
                ",".join(r["aliases"]) or "-",
                shown + more,
            )
        )
    widths = [max(len(row[i]) for row in table) for i in range(len(header) - 1)]
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row[:-1], widths, strict=True)) + "  " + row[-1])
    return EXIT_OK


def _show(root: Path, policy: str, loaded, as_json: bool) -> int:
    from dataclasses import asdict

    from trainer.registry import store

    pointers = _aliases_of(store.policy_dir(root, policy))
    info = {
        "policy": policy,
        "version": loaded.version,
        "path": str(loaded.path),
        "verified": True,
        "signer_key_id": loaded.signer_key_id,
        "manifest_sha256": loaded.manifest_sha256,
        "created_wall_ns": loaded.manifest["created_wall_ns"],
        "aliases": [a for a, v in pointers.items() if v == loaded.version],
        "networks": {n: r["kind"] for n, r in loaded.config["networks"].items()},
        "files": loaded.manifest["files"],
        "metrics": loaded.metrics,
        "provenance": asdict(loaded.provenance),
    }
    if as_json:
        _print_json(info)
        return EXIT_OK
    prov = loaded.provenance
    print(f"{policy}/{loaded.version}  verified, signed by {loaded.signer_key_id}  {loaded.path}")
    print(f"  created   {_utc(info['created_wall_ns'])} UTC   aliases: {', '.join(info['aliases']) or '-'}")
    print(
        f"  profile   {prov.profile or '-'}   parent: {prov.parent_version or '-'}"
        f"   code: {prov.code_version}"
    )
    print(f"  data      {len(prov.shards)} episodes   calibration: {prov.calibration_version or '-'}")
    print("  networks")
    for name, kind in info["networks"].items():
        print(f"    {name:<28} {kind}")
    print("  metrics")
    for k, v in loaded.metrics.items():
        print(f"    {k:<40} {v:.6g}")
    print("  files")
    for e in loaded.manifest["files"]:
        print(f"    {e['path']:<36} {e['size_bytes']:>10} B  {e['sha256'][:16]}")
    return EXIT_OK


def _announce_config(args: argparse.Namespace):
    """The common part of the config (fleet, [zenoh]) the alias change is announced with, flags applied;
    None after printing what was wrong."""
    import dataclasses

    from services.common.config import load_service_config
    from services.common.errors import M2RError
    from services.common.keys import check_name
    from trainer.settings import TrainerSettings

    try:
        # The trainer's TOML: announcing models is the trainer role's (deploy/zenoh/router.json5).
        common = load_service_config(args.config, "trainer", TrainerSettings).common
        if args.connect:
            common.zenoh = dataclasses.replace(common.zenoh, connect=list(args.connect))
        if args.fleet:
            common.fleet = args.fleet
        check_name("fleet", common.fleet)
    except M2RError as e:
        print(f"m2r models: bad configuration: {e}", file=sys.stderr)
        return None
    return common


def _announce(common, policy: str, record: dict) -> tuple[str, str]:
    """Put the alias change; (key, "") when it went out, else (key, why not)."""
    import dataclasses

    import zenoh

    from services.common.errors import M2RError
    from services.common.keys import FleetKeys
    from services.common.session import open_session
    from trainer.registry.alias_wire import alias_change, publish_alias_change

    keys = FleetKeys(common.fleet)
    key = keys.model_alias(policy, "promoted")
    timeout_s = common.zenoh.connect_timeout_s
    if timeout_s < 0 or timeout_s > ANNOUNCE_CONNECT_TIMEOUT_S:
        timeout_s = ANNOUNCE_CONNECT_TIMEOUT_S
    settings = dataclasses.replace(common.zenoh, connect_timeout_s=timeout_s)
    try:
        with open_session(settings) as session:
            publish_alias_change(session, keys, alias_change(policy, "promoted", record))
    except M2RError as e:
        return key, str(e)
    except zenoh.ZError as e:
        return key, f"the put on {key} failed: {e}"
    return key, ""


def _alias_done(common, policy: str, what: str, record: dict, as_json: bool) -> int:
    key, error = _announce(common, policy, record)
    if as_json:
        _print_json({"policy": policy, **record, "announced": not error, "key": key, "error": error})
    else:
        print(f"{policy}: {what}, 'promoted' is now {record['version']}")
        if not error:
            print(f"announced on {key}: robots following 'promoted' switch at their next episode")
    if not error:
        return EXIT_OK
    print(
        f"m2r models: {policy}'s 'promoted' is now {record['version']} in this registry, but the robots "
        f"were NOT told: {error}. Robots that start later ask the trainer service for the alias; to tell "
        f"the running ones, run `m2r models promote {record['version']}` again (same --config/--connect) "
        "once the router is reachable.",
        file=sys.stderr,
    )
    return EXIT_NOT_ANNOUNCED


def _utc(wall_ns: int | None) -> str:
    if not wall_ns:
        return "-"
    return datetime.datetime.fromtimestamp(wall_ns / 1e9, datetime.UTC).strftime("%Y-%m-%d %H:%M:%S")


def _print_json(data) -> None:
    print(json.dumps(data, indent=2))
