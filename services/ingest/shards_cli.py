"""`m2r shards`: list, show and verify the recorded shards of M2R_HOME's catalog.

    m2r shards ls [--station S] [--status committed|aborted|recovered ...] [--json]
    m2r shards show UID [--json]          UID may be any unique prefix of the episode uid
    m2r shards verify [UID ...] [--json]  re-read shards: CRCs, sha256, per-stream counts vs the catalog

Exit status: 0 ok; 1 verify found a problem (each is named with its file); 2 bad usage, no catalog, or
no such episode. Only the standard library is imported at top level.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_OK = 0
EXIT_MISMATCH = 1
EXIT_USAGE = 2
STATUSES = ("committed", "aborted", "recovered")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--home", type=Path, help="data directory (default: $M2R_HOME, else ./var)")
    sub = parser.add_subparsers(dest="shards_command", metavar="{ls,show,verify}", required=True)
    ls = sub.add_parser("ls", help="list catalogued episodes", description="list catalogued episodes")
    ls.add_argument("--station", help="only this station")
    ls.add_argument("--status", action="append", choices=STATUSES, help="only these statuses (repeatable)")
    show = sub.add_parser("show", help="everything about one episode", description="one episode in full")
    show.add_argument("uid", help="episode uid, or a unique prefix of it")
    verify = sub.add_parser(
        "verify", help="re-read shards and check them against the catalog", description=verify_help()
    )
    verify.add_argument("uids", nargs="*", metavar="UID", help="only these episodes (default: all)")
    for p in (ls, show, verify):
        p.add_argument("--json", action="store_true", help="print JSON")


def verify_help() -> str:
    return (
        "re-read every shard (or the named ones): size and sha256, chunk and data CRCs, per-stream "
        "counts against the catalog and the file's summary, no duplicate seqs; exit 1 naming each problem"
    )


def run(args: argparse.Namespace) -> int:
    from services.common.paths import m2r_home
    from services.ingest.catalog import Catalog, CatalogError

    home = (args.home or m2r_home()).resolve()
    try:
        catalog = Catalog.open_readonly(home)
    except CatalogError as e:
        print(f"m2r shards: {e}", file=sys.stderr)
        return EXIT_USAGE
    with catalog:
        if args.shards_command == "ls":
            return _ls(catalog, args)
        if args.shards_command == "show":
            return _show(catalog, args)
        return _verify(home, catalog, args)


def _ls(catalog, args: argparse.Namespace) -> int:
    records = catalog.episodes(station=args.station, statuses=args.status)
    if args.json:
        print(json.dumps([r.to_dict() for r in records], indent=2))
        return EXIT_OK
    header = (
        "episode",
        "station",
        "status",
        "bottle",
        "task",
        "start (UTC)",
        "dur_s",
        "msgs",
        "lost",
        "dups",
        "MiB",
    )
    rows = [header]
    for r in records:
        duration = (r.end_wall_ns - r.start_wall_ns) / 1e9 if r.start_wall_ns and r.end_wall_ns else 0.0
        rows.append(
            (
                r.episode_uid[:12],
                r.station,
                r.status,
                r.bottle or "-",
                r.task or "-",
                _utc(r.start_wall_ns),
                f"{duration:.1f}",
                str(r.messages),
                str(r.lost),
                str(r.duplicates_dropped),
                f"{r.bytes / (1 << 20):.2f}",
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())
    print(f"{len(records)} episode(s)")
    return EXIT_OK


def _show(catalog, args: argparse.Namespace) -> int:
    matches = catalog.find(args.uid)
    if len(matches) != 1:
        what = "no episode" if not matches else f"{len(matches)} episodes"
        print(f"m2r shards show: {what} matching {args.uid!r}", file=sys.stderr)
        return EXIT_USAGE
    record = matches[0]
    if args.json:
        print(json.dumps(record.to_dict(), indent=2))
        return EXIT_OK
    for name, value in record.to_dict().items():
        if name == "streams":
            print("streams:")
            for stream, s in value.items():
                expected = "?" if s["expected"] is None else s["expected"]
                print(f"  {stream:<8} {s['messages']:>8} of {expected}, lost {s['lost']}")
        elif name == "subtasks":
            print("subtasks:")
            for s in value:
                print(f"  {s['subtask']:<22} at {_utc(s['capture_wall_ns'])} (events seq {s['seq']})")
        else:
            print(f"{name}: {value}")
    return EXIT_OK


def _verify(home: Path, catalog, args: argparse.Namespace) -> int:
    from services.ingest.verify import verify_home

    if args.uids:
        for uid in args.uids:
            if len(catalog.find(uid)) != 1:
                print(f"m2r shards verify: no single episode matches {uid!r}", file=sys.stderr)
                return EXIT_USAGE
    report = verify_home(home, catalog, args.uids or None)
    if args.json:
        print(
            json.dumps(
                {
                    "ok": report.ok,
                    "shards": [
                        {"episode_uid": c.episode_uid, "path": c.path, "ok": c.ok, "problems": c.problems}
                        for c in report.checks
                    ],
                    "open_partials": report.open_partials,
                },
                indent=2,
            )
        )
    else:
        for c in report.checks:
            if c.ok:
                print(f"ok   {c.path}")
            for problem in c.problems:
                print(f"FAIL {c.path}: {problem}")
        for p in report.open_partials:
            print(f"open {p} (being written, or waiting for the ingest's recovery)")
        bad = sum(not c.ok for c in report.checks)
        print(f"{len(report.checks)} shard(s) checked, {bad} with problems")
    return EXIT_OK if report.ok else EXIT_MISMATCH


def _utc(wall_ns: int | None) -> str:
    if not wall_ns:
        return "-"
    import datetime

    return datetime.datetime.fromtimestamp(wall_ns / 1e9, tz=datetime.UTC).strftime("%Y-%m-%d %H:%M:%S")
