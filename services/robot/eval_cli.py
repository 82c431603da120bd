"""`m2r eval --policy VERSION --bottle A|B|C --trials N --seed S --json FILE`: score a policy in the twin.

    m2r eval --policy promoted --bottle A --trials 50 --seed 0 --json eval.json --markdown eval.md
    m2r eval --policy v0003 --ablation no-force --trials 18 --json e.json --record rollouts/ --ceiling

--policy names a version of M2R_HOME's registry (v0003, 3, latest, promoted; --policy-name picks the
policy when there are several). --ablation, when given, must be the ablation the version was trained
with (it is recorded in the result). --record DIR writes every trial as an MCAP shard (the demos'
schemas) and DIR/rollouts.rrd. --ceiling adds the scripted demonstrator's rows for the same starts.
--until SUBTASK ends every trial when that subtask ends and scores only up to it: how one subtask's
networks (`m2r train --subtask GraspBottle`) are tried in closed loop before a whole policy is trained.
--from SUBTASK hands over to the policy at that subtask (each trial's demonstration drives the robot
before it) and scores from it: `--from Rotate` tries a Rotate-only version on every trial, not only on
those where the learned GraspBottle and GraspCap succeeded.
Exit status: 0 done; 1 the version does not verify; 2 bad usage, or no such policy or version.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.common.cli_args import thread_count, torch_threads
from services.common.task import ABLATIONS, SUBTASKS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True, metavar="VERSION", help="v0003, 3, latest or promoted")
    parser.add_argument("--policy-name", help="the policy (default: the only one in the registry)")
    parser.add_argument("--bottle", choices=("A", "B", "C"), default="A")
    parser.add_argument("--trials", type=int, default=18, help="number of trials (paper: 18)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the choice of initial poses")
    parser.add_argument("--ablation", choices=ABLATIONS, help="check the version is this ablation")
    parser.add_argument("--json", type=Path, required=True, metavar="FILE", help="write the result as JSON")
    parser.add_argument("--markdown", type=Path, metavar="FILE", help="write the paper-style table")
    parser.add_argument("--record", type=Path, metavar="DIR", help="write rollouts (MCAP + rerun .rrd)")
    parser.add_argument("--ceiling", action="store_true", help="add the scripted demonstrator's rows")
    parser.add_argument("--home", type=Path, help="data directory (default: $M2R_HOME, else ./var)")
    parser.add_argument(
        "--config", type=Path, metavar="FILE", help="TOML config ([robot] safety, transitions)"
    )
    parser.add_argument(
        "--threads", type=thread_count, default=1, help="torch threads (default 1; 0: one per core)"
    )
    parser.add_argument(
        "--max-seconds", type=positive_seconds, help="cap every subtask's time budget (s, more than 0)"
    )
    parser.add_argument(
        "--until",
        choices=SUBTASKS,
        default=SUBTASKS[-1],
        help="end each trial when this subtask ends and score only up to it (e.g. a version trained with "
        "`m2r train --subtask GraspBottle`); default: the whole task",
    )
    parser.add_argument(
        "--gaze",
        choices=("policy", "oracle"),
        default="policy",
        help="oracle: cut the foveae where the demonstrator looks (the bottle's grasp point, then the "
        "cap) instead of where the gaze MDN predicts, to tell the gaze's errors from the action nets' "
        "(diagnosis, twin only)",
    )
    parser.add_argument(
        "--starts",
        choices=("validation", "region"),
        default="validation",
        help="where trials start: the version's validation episodes' starts (the paper's way; a version "
        "without them draws from the region), or seeded draws from the bottle region, the same for every "
        "version (to compare versions trained on different splits)",
    )
    parser.add_argument(
        "--from",
        dest="handoff",
        choices=SUBTASKS,
        default=SUBTASKS[0],
        help="the policy acts from this subtask on; before it each trial's demonstration drives the robot "
        "through the same runtime, and success counts from it (scores one subtask's networks on their "
        "own, e.g. a version trained with `m2r train --subtask Rotate`)",
    )


def positive_seconds(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not x > 0:  # NaN too
        raise argparse.ArgumentTypeError(f"{text}: must be more than 0 s")
    return x


def set_torch_threads(requested: int) -> None:
    import torch

    torch.set_num_threads(torch_threads(requested))


def run(args: argparse.Namespace) -> int:
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.trials < 1:
        print("m2r eval: --trials must be at least 1", file=sys.stderr)
        return 2
    return run_guarded("eval", _run, args)


def run_guarded(command: str, fn, args: argparse.Namespace) -> int:
    """`fn(args)`, an M2RError printed as `m2r COMMAND: …` → 1 when the version does not verify, else 2."""
    from services.common.errors import M2RError

    try:
        return fn(args)
    except M2RError as e:
        from trainer.registry.errors import IntegrityError, SignatureError

        print(f"m2r {command}: {e}", file=sys.stderr)
        return 1 if isinstance(e, IntegrityError | SignatureError) else 2


def load_selected_version(args: argparse.Namespace):
    """(home, policy, version, its verified ModelVersion) for --home, --policy-name and --policy."""
    from services.common.paths import m2r_home
    from trainer.registry import aliases, signing, store

    home = (args.home or m2r_home()).resolve()
    root = store.models_root(home)
    policy = _policy_name(root, args.policy_name)
    version = aliases.resolve(root, policy, args.policy)
    mv = store.load_version(store.policy_dir(root, policy) / version, signing.trusted_keys(home / "keys"))
    return home, policy, version, mv


def _run(args: argparse.Namespace) -> int:
    import dataclasses

    from tqdm import tqdm

    from services.common.config import load_service_config
    from services.robot import evaluate as E
    from services.robot.runtime import LoadedPolicy
    from services.robot.settings import RobotSettings
    from services.robot.starts import trial_starts

    set_torch_threads(args.threads)
    settings = load_service_config(args.config, "robot", RobotSettings).service
    home, policy, version, mv = load_selected_version(args)
    config_subtasks = E.EvalConfig(until=args.until, handoff=args.handoff).subtasks
    loaded = LoadedPolicy.from_model_version(mv, subtasks=config_subtasks)
    if args.ablation is not None and args.ablation != loaded.ablation:
        trained = f"{policy}/{version} was trained with ablation {loaded.ablation!r}"
        print(f"m2r eval: {trained}, not {args.ablation!r}", file=sys.stderr)
        return 2
    rule = settings.transitions.rule()
    if args.max_seconds is not None:
        rule = dataclasses.replace(
            rule, budget_s={k: min(v, args.max_seconds) for k, v in rule.budget_s.items()}
        )
    config = E.EvalConfig(
        bottle=args.bottle,
        seed=args.seed,
        rule=rule,
        control_hz=settings.control_hz,
        limits=settings.safety.limits(),
        record_dir=args.record,
        until=args.until,
        handoff=args.handoff,
        gaze=args.gaze,
    )
    starts = trial_starts(mv, home, args.bottle, args.trials, args.seed, source=args.starts)
    with tqdm(total=len(starts), desc=f"eval {version} bottle {args.bottle}", file=sys.stderr) as bar:
        evaluation = E.evaluate(loaded, config, starts, progress=lambda _t: bar.update())
    if args.ceiling:
        from services.robot.ceiling import demonstrator_ceiling

        with tqdm(total=len(starts), desc=f"ceiling bottle {args.bottle}", file=sys.stderr) as bar:
            evaluation.ceiling = demonstrator_ceiling(args.bottle, starts, config, progress=bar.update)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(evaluation.to_json() + "\n")
    table = evaluation.to_markdown()
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(table + "\n")
    print(table)
    return 0


def _policy_name(root: Path, name: str | None) -> str:
    """The named policy, or the registry's only one."""
    from trainer.registry import store
    from trainer.registry.errors import RegistryError

    if name:
        if not store.policy_dir(root, name).is_dir():
            raise RegistryError(f"no policy {name!r} under {root}")
        return name
    found = store.list_policies(root)
    if len(found) != 1:
        what = (
            "no policies"
            if not found
            else f"several policies ({', '.join(found)}): pick one with --policy-name"
        )
        raise RegistryError(f"{what} under {root}")
    return found[0]
