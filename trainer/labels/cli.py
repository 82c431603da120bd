"""`m2r label`: the paper's global/local labelling workflow for GraspCap (trainer.labels).

    m2r label show --episode UID [--frames DIR]       the episode's GraspCap steps and labels; --frames
                                                      writes each step's stereo frame DIR/<step>-<eye>.jpg
    m2r label mark --episode UID --switch-step K      hand mark: steps < K global, from K on local
    m2r label mark --file frames.csv                  many marks: lines "episode_uid,switch_step"
    m2r label train [--profile smoke|cpu|paper]       train the classifier on the hand-marked episodes
    m2r label auto                                    label every other episode (M2R_HOME/labels/<uid>.json)
    m2r label review [--min-switches N]               auto-labelled episodes that switch local → global
                                                      (default 1: the paper's "more than one transition")

Step K is the K-th instant of the episode's GraspCap steps at --rate-hz (default 10), as `show` lists
them. An episode can be named by a unique prefix of its uid. Simulated episodes carry ground-truth labels,
which `m2r train --labels auto` prefers; `--labels files` trains on these label files instead.
Exit status: 0 ok (review: also when it lists episodes); 1 data or labels failed; 2 bad usage.
Only the standard library is imported at top level.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

COMMANDS = ("show", "mark", "train", "auto", "review")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--data", type=Path, help="the data directory, M2R_HOME (default: $M2R_HOME, else ./var)"
    )
    common.add_argument("--rate-hz", type=float, default=10.0, help="control rate of the steps (default 10)")
    common.add_argument("--json", action="store_true", help="print JSON")
    sub = parser.add_subparsers(dest="label_command", metavar="{" + ",".join(COMMANDS) + "}", required=True)
    p = sub.add_parser("show", parents=[common], help="an episode's GraspCap steps and labels")
    p.add_argument("--episode", required=True, metavar="UID")
    p.add_argument("--frames", type=Path, metavar="DIR", help="write each step's stereo JPEGs here")
    p = sub.add_parser("mark", parents=[common], help="mark the global → local switch by hand")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--episode", metavar="UID")
    which.add_argument("--file", type=Path, metavar="CSV", help='lines "episode_uid,switch_step"')
    p.add_argument("--switch-step", type=int, metavar="K", help="the first local step (with --episode)")
    p = sub.add_parser("train", parents=[common], help="train the classifier on the hand-marked episodes")
    p.add_argument("--profile", choices=("paper", "cpu", "smoke"), default="cpu", help="default cpu")
    p.add_argument("--epochs", type=int, help="override the profile's epochs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: every core)")
    p = sub.add_parser("auto", parents=[common], help="auto-label the episodes without hand marks")
    p.add_argument("--keep-auto", action="store_true", help="do not replace existing auto labels")
    p = sub.add_parser("review", parents=[common], help="episodes to re-annotate")
    p.add_argument(
        "--min-switches", type=int, default=1, metavar="N", help="local→global switches (default 1)"
    )


def run(args: argparse.Namespace) -> int:
    import logging

    from services.common.errors import M2RError
    from services.common.paths import m2r_home

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    home = (args.data or m2r_home()).resolve()
    try:
        if args.label_command == "mark":
            return _mark(home, args)
        if args.label_command == "show":
            return _show(home, args)
        if args.label_command == "train":
            return _train(home, args)
        if args.label_command == "auto":
            return _auto(home, args)
        return _review(home, args)
    except M2RError as e:
        print(f"m2r label: {e}", file=sys.stderr)
        return 1


def _record(home: Path, uid_prefix: str):
    from services.ingest.catalog import Catalog, CatalogError
    from trainer.dataset.build import TRAINABLE_STATUSES
    from trainer.dataset.episode import DatasetError

    try:
        with Catalog.open_readonly(home) as catalog:
            found = [r for r in catalog.find(uid_prefix) if r.status in TRAINABLE_STATUSES]
    except CatalogError as e:
        raise DatasetError(str(e)) from None
    if len(found) != 1:
        what = "no committed episode" if not found else f"{len(found)} episodes"
        raise DatasetError(f"{what} with uid starting {uid_prefix!r} under {home}")
    return found[0]


def _steps(home: Path, record, rate_hz: float):
    from trainer.dataset.episode import DatasetError
    from trainer.labels.classifier import episode_table
    from trainer.profiles import get_profile

    table = episode_table(home, record, get_profile("smoke"), rate_hz)  # step times only: smallest images
    if table is None:
        raise DatasetError(f"episode {record.episode_uid} has no GraspCap steps")
    return table


def _mark(home: Path, args: argparse.Namespace) -> int:
    from trainer.labels.store import EpisodeLabels, phase_from_switch, write_labels

    if args.episode is not None:
        if args.switch_step is None:
            print("m2r label mark: --episode needs --switch-step K", file=sys.stderr)
            return 2
        marks = [(args.episode, args.switch_step)]
    else:
        if args.switch_step is not None:
            print("m2r label mark: --switch-step goes with --episode, not --file", file=sys.stderr)
            return 2
        marks = _read_marks(args.file)
    done = []
    for uid_prefix, switch in marks:
        record = _record(home, uid_prefix)
        table = _steps(home, record, args.rate_hz)
        labels = EpisodeLabels(
            episode_uid=record.episode_uid,
            source="manual",
            rate_hz=args.rate_hz,
            phase=phase_from_switch(len(table), switch),
            first_step_mono_ns=int(table.t_ns[0]),
            switch_step=switch,
        )
        path = write_labels(home, labels)
        done.append(
            {"episode_uid": record.episode_uid, "switch_step": switch, "steps": len(table), "path": str(path)}
        )
    if args.json:
        print(json.dumps(done, indent=2))
    else:
        for d in done:
            print(
                f"{d['episode_uid']}: global before step {d['switch_step']}, "
                f"local from it on ({d['steps']} steps)"
            )
    return 0


def _read_marks(path: Path) -> list[tuple[str, int]]:
    from trainer.dataset.episode import DatasetError

    marks = []
    try:
        with open(path, newline="") as f:
            for n, row in enumerate(csv.reader(f), start=1):
                cells = [c.strip() for c in row]
                if not cells or not cells[0] or cells[0].startswith("#"):
                    continue
                if n == 1 and not cells[-1].lstrip("-").isdigit():
                    continue  # a header line
                if len(cells) != 2 or not cells[1].isdigit():
                    raise DatasetError(f"{path}:{n}: expected 'episode_uid,switch_step', got {row!r}")
                marks.append((cells[0], int(cells[1])))
    except OSError as e:
        raise DatasetError(f"cannot read {path}: {e}") from None
    if not marks:
        raise DatasetError(f"{path}: no marks")
    return marks


def _show(home: Path, args: argparse.Namespace) -> int:
    from trainer.labels.store import read_labels

    record = _record(home, args.episode)
    table = _steps(home, record, args.rate_hz)
    labels = read_labels(home, record.episode_uid)
    t0 = int(table.t_ns[0])
    rows = []
    for i in range(len(table)):
        row = {"step": i, "t_s": round((int(table.t_ns[i]) - t0) / 1e9, 3), "truth": int(table.truth[i])}
        if labels is not None and labels.steps == len(table):
            row[labels.source] = labels.phase[i]
            if labels.p_local is not None:
                row["p_local"] = labels.p_local[i]
        rows.append(row)
    if args.frames is not None:
        _write_frames(home, record, table, args.frames)
    if args.json:
        print(json.dumps({"episode_uid": record.episode_uid, "steps": rows}, indent=2))
        return 0
    src = f"{labels.source} labels" if labels is not None else "no label file"
    print(f"{record.episode_uid}: {len(table)} GraspCap steps at {args.rate_hz:g} Hz, {src}")
    print("  step    t_s  truth  label  p_local")
    for r in rows:
        label = r.get("manual", r.get("auto", "-"))
        truth = {1: "local", 0: "global"}.get(r["truth"], "-")
        label = {1: "local", 0: "global"}.get(label, "-")
        print(f"  {r['step']:>4} {r['t_s']:>6.2f}  {truth:>6} {label:>6}  {r.get('p_local', '-')}")
    return 0


def _write_frames(home: Path, record, table, out: Path) -> None:
    """The stereo JPEGs (as recorded) of each step, for a human to find the switch in."""
    import numpy as np

    from services.common import wire
    from services.ingest.shard_reader import read_shard

    frames = [
        wire.decode(wire.STREAM_MESSAGES["stereo"], p)
        for _, p in read_shard(home / record.path).messages["stereo"]
    ]
    times = np.array([f.header.capture_mono_ns for f in frames])
    out.mkdir(parents=True, exist_ok=True)
    for i, t in enumerate(table.t_ns):
        frame = frames[int(np.searchsorted(times, t, side="right")) - 1]
        for eye in ("left", "right"):
            (out / f"{i:04d}-{eye}.jpg").write_bytes(getattr(frame, eye).jpeg)


def _train(home: Path, args: argparse.Namespace) -> int:
    import torch

    from trainer.labels.classifier import train_classifier
    from trainer.profiles import get_profile

    torch.set_num_threads(args.threads or max(1, torch.get_num_threads()))
    overrides = {"epochs": args.epochs} if args.epochs else {}
    info = train_classifier(
        home,
        get_profile(args.profile, **overrides),
        rate_hz=args.rate_hz,
        seed=args.seed,
        progress=not args.json,
    )
    if args.json:
        print(json.dumps(info.to_dict(), indent=2))
        return 0
    shown = "  ".join(
        f"{k}={v:.4g}" for k, v in info.metrics.items() if "accuracy" in k or k.endswith("loss")
    )
    print(
        f"m2r label: classifier trained on {len(info.trained_on)} episodes ({info.steps} steps), "
        f"validated on {len(info.validated_on)}; {shown}\n  saved in {info.path}"
    )
    return 0


def _auto(home: Path, args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from trainer.labels.classifier import auto_label

    results = auto_label(home, replace_auto=not args.keep_auto)
    if args.json:
        print(json.dumps([asdict(r) for r in results], indent=2))
        return 0
    labelled = [r for r in results if not r.skipped]
    print(f"m2r label: auto-labelled {len(labelled)} episodes ({len(results) - len(labelled)} skipped)")
    for r in results:
        if r.skipped:
            print(f"  {r.episode_uid}  skipped: {r.skipped}")
            continue
        agree = f"  agrees with sim truth on {r.truth_agreement:.0%}" if r.truth_agreement is not None else ""
        print(
            f"  {r.episode_uid}  {r.local_steps}/{r.steps} local, switches g→l {r.global_to_local} "
            f"l→g {r.local_to_global}{agree}"
        )
    return 0


def _review(home: Path, args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from trainer.labels.classifier import review

    rows = review(home, min_local_to_global=args.min_switches)
    if args.json:
        print(json.dumps([asdict(r) for r in rows], indent=2))
        return 0
    if not rows:
        print("m2r label: no auto-labelled episode needs re-annotation")
        return 0
    print(f"m2r label: {len(rows)} episode(s) to re-annotate (m2r label mark --episode UID --switch-step K):")
    for r in rows:
        print(
            f"  {r.episode_uid}  {r.local_to_global} local→global switch(es) "
            f"at steps {r.switch_steps} of {r.steps}"
        )
    return 0
