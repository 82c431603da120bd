"""`m2r train`: train the paper's networks on M2R_HOME's recorded shards and publish a signed version.

    m2r train [--data M2R_HOME] [--subtask all|GraspBottle|GraspCap|Rotate] [--profile paper|cpu|smoke]
              [--ablation no-force|no-da|no-gaze] [--epochs N] [--policy NAME] [--init-from V] [--json]

Prints the new version and, per network, its validation loss next to the "predict zero motion" and
"predict the mean action" baselines (same loss, same steps). With DDP, every process runs this module:

    torchrun --nproc_per_node 2 -m trainer.train_cli --data M2R_HOME --profile smoke

(gloo on CPU, nccl on GPUs; rank 0 decodes the shards first, publishes and prints). Interrupted runs
resume from M2R_HOME/runs/ when run again with the same arguments and data.
Exit status: 0 published; 1 training or data failed; 2 bad usage.
Only the standard library is imported at top level.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from services.common.cli_args import fraction, positive_count, thread_count, torch_threads
from services.common.task import ABLATIONS, SUBTASKS
from trainer.settings import SELECT_FROM, SELECT_STARTS

SUBTASK_CHOICES = ("all", *SUBTASKS)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data", type=Path, help="the data directory, M2R_HOME (default: $M2R_HOME, else ./var)"
    )
    parser.add_argument("--subtask", choices=SUBTASK_CHOICES, default="all", help="default all")
    parser.add_argument("--profile", choices=("paper", "cpu", "smoke"), default="cpu", help="default cpu")
    parser.add_argument("--ablation", choices=ABLATIONS, default="none", help="default none")
    parser.add_argument("--epochs", type=int, help="override the profile's epochs")
    parser.add_argument("--policy", default="bottle-cap", help="registry policy name (default bottle-cap)")
    parser.add_argument(
        "--init-from", default="", metavar="V", help="fine-tune from version V (v0003, latest)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rate-hz", type=float, default=10.0, help="control rate of the steps (default 10)")
    parser.add_argument(
        "--labels",
        choices=("auto", "truth", "files"),
        default="auto",
        help="global/local labels: sim ground truth else label files (auto), only one of them",
    )
    parser.add_argument(
        "--threads", type=thread_count, default=0, help="torch threads per process (0: cores/processes)"
    )
    parser.add_argument(
        "--candidates",
        type=positive_count,
        default=1,
        metavar="K",
        help="train each subtask's networks K times (seeds seed + 1000·m) and keep the set that succeeds "
        "most often in the twin (--select-starts, --select-split; default 1: no choice)",
    )
    parser.add_argument(
        "--candidates-for",
        nargs="+",
        choices=SUBTASKS,
        default=(),
        metavar="SUBTASK",
        help="with --candidates: only these subtasks (default: every one trained)",
    )
    parser.add_argument(
        "--select-trials",
        type=positive_count,
        default=20,
        metavar="N",
        help="with --candidates: twin trials per candidate and subtask (default 20)",
    )
    parser.add_argument(
        "--select-split",
        type=fraction,
        default=0.0,
        metavar="F",
        help="with --candidates: this share of the episodes is held out of training and validation and "
        "the candidates are chosen there (default 0: on training episodes)",
    )
    parser.add_argument(
        "--select-starts",
        choices=SELECT_STARTS,
        default=SELECT_STARTS[0],
        help="with --candidates: start the trials from those episodes (the default) or from fresh draws "
        "from the bottle region (region: nothing held out; needs --select-from start)",
    )
    parser.add_argument(
        "--select-from",
        choices=SELECT_FROM,
        default=SELECT_FROM[0],
        help="with --candidates: run a candidate from the episode's start behind the sets kept for the "
        "subtasks before it (start, the default), or from the demonstration's hand-over to its subtask",
    )
    parser.add_argument(
        "--keep-best",
        type=positive_count,
        default=1,
        metavar="N",
        help="with --candidates: also run the N best together (the robot acting on the mean of their "
        "actions) and keep them as an ensemble when they beat the best one alone (default 1: the best)",
    )
    parser.add_argument(
        "--keep-checkpoints",
        action="store_true",
        help="keep M2R_HOME/runs/<run> afterwards (the same command with another --keep-best, "
        "--select-trials, --select-from or --select-starts then chooses again without training)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    import logging

    import torch

    from services.common.errors import M2RError
    from services.common.paths import m2r_home
    from trainer import dist
    from trainer.jobs import TrainRequest, metric_rows, publish_outcome, run_training

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.keep_best > args.candidates:
        print(
            f"m2r train: --keep-best ({args.keep_best}) exceeds --candidates ({args.candidates})",
            file=sys.stderr,
        )
        return 2
    if args.epochs is not None and args.epochs < 1:
        print("m2r train: --epochs must be at least 1", file=sys.stderr)
        return 2
    torch.set_num_threads(torch_threads(args.threads))
    home = (args.data or m2r_home()).resolve()
    request = TrainRequest(
        home=home,
        policy=args.policy,
        profile=args.profile,
        subtasks=SUBTASKS if args.subtask == "all" else (args.subtask,),
        ablation=args.ablation,
        epochs=args.epochs,
        seed=args.seed,
        rate_hz=args.rate_hz,
        labels=args.labels,
        init_from=args.init_from,
        keep_checkpoints=args.keep_checkpoints,
        progress=not args.no_progress and not args.json,
        candidates=args.candidates,
        select_trials=args.select_trials,
        select_split=args.select_split,
        candidates_for=tuple(args.candidates_for),
        keep_best=args.keep_best,
        select_from=args.select_from,
        select_starts=args.select_starts,
    )
    env = dist.init()
    try:
        try:
            outcome = run_training(request)
            path = publish_outcome(outcome) if env.is_main else None
        except M2RError as e:
            print(f"m2r train: {e}", file=sys.stderr)
            return 1
        if env.is_main:
            _report(outcome, path, env.world_size, args.json, metric_rows)
        dist.barrier()
    finally:
        dist.shutdown()
    return 0


def _report(outcome, path: Path, world_size: int, as_json: bool, metric_rows) -> None:
    corpus = outcome.corpus
    rows = metric_rows(outcome.metrics)
    result = {
        "policy": path.parent.name,
        "version": path.name,
        "path": str(path),
        "profile": outcome.profile.name,
        "epochs": outcome.profile.epochs,
        "ablation": outcome.request.ablation,
        "parent_version": outcome.parent.version if outcome.parent else "",
        "world_size": world_size,
        "elapsed_s": round(outcome.elapsed_s, 3),
        "data": corpus.summary(),
        "networks": rows,
        "metrics": outcome.metrics,
    }
    if as_json:
        print(json.dumps(result, indent=2))
        return
    data = result["data"]
    print(
        f"m2r train: published {result['policy']}/{result['version']} ({path})\n"
        f"  profile {result['profile']} ({result['epochs']} epochs), ablation {result['ablation']}, "
        f"{world_size} process(es), {outcome.elapsed_s:.1f} s\n"
        f"  data: {data['episodes']} episodes ({data['train_episodes']} train / {data['val_episodes']} val"
        + (f" / {data['select_episodes']} for the choice" if data["select_episodes"] else "")
        + f") at {data['rate_hz']:g} Hz, labels {data['labels']}"
    )
    for s, n in data["steps"].items():
        print(f"    {s:<12} {n['train']:>6} train steps {n['val']:>6} val steps")
    for s, counts in selection_counts(outcome.metrics).items():
        m = outcome.metrics
        kept = [int(m[f"{s}.select/member_{j}"]) for j in range(int(m[f"{s}.select/members"]))]
        together = m.get(f"{s}.select/ensemble_successes")
        best = "" if together is None else f", the best {outcome.request.keep_best} together {int(together)}"
        print(
            f"  {s}: candidates' successes in the twin {counts} of {outcome.request.select_trials}{best}, "
            f"kept {' + '.join(map(str, kept))}"
        )
    print(f"  {'network':<22} {'split':<5} {'loss':>10} {'zero-motion':>12} {'mean-action':>12}  other")
    for r in rows:
        # a mixture's loss is its NLL: its mse is what compares with the zero-motion and mean-action columns
        keys = ("accuracy", "nll", "mse", "err_px") if "nll" in r else ("accuracy", "err_px")
        other = "  ".join(f"{k}={r[k]:.4g}" for k in keys if k in r)
        zero = f"{r['zero_motion_loss']:.4g}" if "zero_motion_loss" in r else "-"
        mean = f"{r['mean_action_loss']:.4g}" if "mean_action_loss" in r else "-"
        loss = f"{r['loss']:.4g}" if r.get("loss") is not None else "-"
        print(f"  {r['network']:<22} {r['split']:<5} {loss:>10} {zero:>12} {mean:>12}  {other}")


def selection_counts(metrics: dict[str, float]) -> dict[str, list[int]]:
    """subtask → each candidate's successes in the twin (trainer.twin_select), for the subtasks chosen."""
    out: dict[str, dict[int, int]] = {}
    for key, value in metrics.items():
        name, _, metric = key.partition("/")
        if name.endswith(".select") and metric.startswith("successes_"):
            out.setdefault(name[: -len(".select")], {})[int(metric.rpartition("_")[2])] = int(value)
    return {s: [c[m] for m in sorted(c)] for s, c in out.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="m2r train", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    from trainer.dist import exit_process

    exit_process(main())
