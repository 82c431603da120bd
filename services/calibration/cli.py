"""`m2r calibrate --pairs FILE|--sim --out FILE`: fit the paper's master-to-robot calibration."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--pairs", type=Path, metavar="FILE", help="paired readings (CSV, see docs/calibration.md)"
    )
    source.add_argument(
        "--sim", action="store_true", help="collect pairs from the simulated master and the twin"
    )
    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help="calibration artifact (JSON)")
    parser.add_argument("--bottle", choices=("A", "B", "C"), default="A", help="--sim: the scene's bottle")
    parser.add_argument("--waypoints", type=int, default=40, help="--sim: poses swept per arm (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="--sim: seed of the sweep")
    parser.add_argument("--save-pairs", type=Path, metavar="FILE", help="--sim: also write the pairs as CSV")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from services.calibration.artifact import CalibrationError
    from services.calibration.session import calibrate_pairs, sim_pairs

    try:
        axes = None
        if args.sim:
            pairs, axes = sim_pairs(args.bottle, args.waypoints, args.seed)
        else:
            from services.calibration.pairs import read_pairs

            pairs = read_pairs(args.pairs)
        if args.save_pairs is not None:
            from services.calibration.pairs import write_pairs

            write_pairs(args.save_pairs, pairs)
        calibration, tables = calibrate_pairs(pairs, axes)
    except CalibrationError as e:
        print(f"m2r calibrate: {e}", file=sys.stderr)
        return 1
    calibration.save(args.out)
    if args.json:
        print(json.dumps({"version": calibration.version, "out": str(args.out), "errors": tables}, indent=2))
    else:
        from services.calibration.report import markdown

        print(f"calibration {calibration.version} written to {args.out}")
        print(markdown(tables))
    return 0
