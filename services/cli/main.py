"""The `m2r` command: one subcommand per service and tool.

Each subcommand lives in its service's package as a module with two functions:

    add_arguments(parser: argparse.ArgumentParser) -> None
    run(args: argparse.Namespace) -> int          # the exit status

Those modules import only the standard library at top level, so `m2r --help` stays fast; heavy imports
(torch, mujoco, zenoh) happen inside `run`. A subcommand whose capability is not built yet is listed with
the reason and exits with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from dataclasses import dataclass

from services.common.cli_args import add_service_arguments

EXIT_NOT_BUILT = 2


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    module: str | None  # None: not built yet
    missing: str = ""  # what capability is missing, for commands not built yet
    service: bool = True  # long-running services (and `up`) take --config and --connect


COMMANDS: tuple[Command, ...] = (
    Command("router", "run a Zenoh router for the fleet", "services.router.cli"),
    Command("master", "run a master-rig agent for one station", "services.master.cli"),
    Command("ingest", "run the ingest service: validate, dedupe, write MCAP shards", "services.ingest.cli"),
    Command("shards", "list, show and verify recorded shards", "services.ingest.shards_cli", service=False),
    Command("dashboard", "serve the live rerun dashboard", "services.dashboard.cli"),
    Command("train", "train the paper's networks on recorded shards", "trainer.train_cli", service=False),
    Command("trainer", "run the retraining service", "trainer.service_cli"),
    Command(
        "label",
        "global/local labels: mark, train the classifier, auto-label, review",
        "trainer.labels.cli",
        service=False,
    ),
    Command(
        "models", "list, show, promote and roll back policy versions", "trainer.registry.cli", service=False
    ),
    Command("robot", "run the robot agent (MuJoCo twin or UR5)", "services.robot.cli"),
    Command("eval", "evaluate a policy in the twin", "services.robot.eval_cli", service=False),
    Command("gap", "a policy on the master's views vs the twin's", "services.robot.gap_cli", service=False),
    Command("calibrate", "fit the master-to-robot calibration", "services.calibration.cli", service=False),
    Command("sim", "the simulated world: demo-check, render", "services.sim.cli", service=False),
    Command("kin", "UR5 forward and inverse kinematics", "services.kinematics.cli", service=False),
    Command("up", "bring the whole local fleet up on this machine", "services.fleet.cli"),
)


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The full parser; only the `selected` command's module is imported (keeps `m2r --help` fast)."""
    parser = argparse.ArgumentParser(
        prog="m2r",
        description="m2r: training robots from robot-free demonstrations, as a Zenoh fleet service.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in COMMANDS:
        if cmd.module is None:
            p = sub.add_parser(
                cmd.name, help=cmd.help, description=f"{cmd.help} (not built yet: {cmd.missing})"
            )
            if cmd.service:
                add_service_arguments(p)
            p.set_defaults(_run=_not_built(cmd))
            continue
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        if selected is None or cmd.name == selected:
            module = importlib.import_module(cmd.module)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser


def _not_built(cmd: Command):
    def run(_args: argparse.Namespace) -> int:
        print(f"m2r {cmd.name}: not built yet: {cmd.missing} is missing", file=sys.stderr)
        return EXIT_NOT_BUILT

    return run


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    names = {c.name for c in COMMANDS}
    selected = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(selected if selected in names else "")
    args = parser.parse_args(argv)
    return args._run(args)


if __name__ == "__main__":
    sys.exit(main())
