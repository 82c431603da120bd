"""`m2r gap --policy VERSION [--episodes N] [--json FILE] [--markdown FILE]`: the master-to-robot gap.

    m2r gap --policy latest --episodes 15 --json gap.json

Drives the twin along the version's validation demonstrations and runs the policy on the master's
recorded view and on the twin's view of the same state (services/robot/gap.py): the gaze MDN's error
and the action error on each, per subtask, and how far a local net steers to its fovea's centre. Open
loop and fast (about 3 s an episode on one core); what it shows is the visual gap alone, before closed
loop compounds it.
Exit status: 0 done; 1 the version does not verify; 2 bad usage, or no such policy or version.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.common.cli_args import thread_count
from services.robot.eval_cli import load_selected_version, run_guarded, set_torch_threads


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True, metavar="VERSION", help="v0003, 3, latest or promoted")
    parser.add_argument("--policy-name", help="the policy (default: the only one in the registry)")
    parser.add_argument("--episodes", type=int, default=15, help="validation episodes to drive (default 15)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the per-step errors as JSON")
    parser.add_argument("--markdown", type=Path, metavar="FILE", help="write the table")
    parser.add_argument("--home", type=Path, help="data directory (default: $M2R_HOME, else ./var)")
    parser.add_argument(
        "--threads", type=thread_count, default=1, help="torch threads (default 1; 0: one per core)"
    )


def run(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        print("m2r gap: --episodes must be at least 1", file=sys.stderr)
        return 2
    return run_guarded("gap", _run, args)


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.robot.gap import measure_gap
    from services.robot.runtime import LoadedPolicy
    from services.robot.transitions import SUBTASKS

    set_torch_threads(args.threads)
    home, _policy, version, mv = load_selected_version(args)
    loaded = LoadedPolicy.from_model_version(mv, subtasks=())
    subtasks = tuple(s for s in SUBTASKS if s in loaded.policy.subtasks)
    with tqdm(total=args.episodes, desc=f"gap {version}", file=sys.stderr) as bar:
        report = measure_gap(
            loaded, home, episodes=args.episodes, subtasks=subtasks, progress=lambda _uid: bar.update()
        )
    table = report.to_markdown()
    for path, text in ((args.json, report.to_json()), (args.markdown, table)):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text + "\n")
    print(table)
    return 0
