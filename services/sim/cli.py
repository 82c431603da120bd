"""`m2r sim`: the simulated world's tools.

    m2r sim demo-check --bottle A --episodes 50 --seed 0 [--variant master|robot] [--no-ft-adaptation]
                       [--no-calibration] [--json]
    m2r sim render --variant master|robot [--bottle A] [--seed 0] [--at-s 8.0] [--full|--mask] --out FILE.png

Only the standard library is imported here; MuJoCo and numpy load inside run().
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="TOOL", required=True)
    check = sub.add_parser("demo-check", help="run the scripted demonstrator and report per-subtask success")
    check.add_argument("--bottle", choices=("A", "B", "C"), default="A")
    check.add_argument("--episodes", type=int, default=50)
    check.add_argument("--seed", type=int, default=0)
    check.add_argument(
        "--variant",
        choices=("master", "robot"),
        default="master",
        help="master: the demonstrations; robot: their calibrated replay on the twin",
    )
    check.add_argument("--no-ft-adaptation", action="store_true", help="demonstrator ignores the F/T torque")
    check.add_argument(
        "--no-calibration", action="store_true", help="robot variant: replay FK(encoders) as is"
    )
    check.add_argument("--json", action="store_true", help="print the report as JSON")
    render = sub.add_parser("render", help="write a side-by-side stereo picture of the scene")
    render.add_argument("--variant", choices=("master", "robot"), default="master")
    render.add_argument("--bottle", choices=("A", "B", "C"), default="A")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--at-s", type=float, default=8.0, help="demonstration time to show (s)")
    render.add_argument(
        "--full", action="store_true", help="full 1280×720 frames instead of the 256×256 crops"
    )
    render.add_argument(
        "--mask", action="store_true", help="paint both arms out, as the cpu profile's GraspCap views are"
    )
    render.add_argument("--out", required=True, help="PNG file to write")


def run(args: argparse.Namespace) -> int:
    if args.sim_command == "demo-check":
        return _demo_check(args)
    return _render(args)


def _demo_check(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.sim.democheck import DemoCheckConfig, run

    if args.episodes < 1:
        print("m2r sim demo-check: --episodes must be at least 1", file=sys.stderr)
        return 2
    config = DemoCheckConfig(
        bottle=args.bottle,
        episodes=args.episodes,
        seed=args.seed,
        variant=args.variant,
        ft_adaptation=not args.no_ft_adaptation,
        calibrated=not args.no_calibration,
    )
    with tqdm(total=args.episodes, desc=f"demo-check {args.variant} {args.bottle}", file=sys.stderr) as bar:
        report = run(config, progress=bar.update).to_dict()
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(
            f"bottle {report['bottle']}, {report['variant']}, "
            f"{report['episodes']} episodes, seed {report['seed']}"
        )
        for name, rate in report["cumulative"].items():
            print(f"  {name:12s} success {report['success'][name]:.2f}  cumulative {rate:.2f}")
    return 0


def _render(args: argparse.Namespace) -> int:
    from services.sim.picture import render_picture

    if args.mask and args.full:
        print("m2r sim render: --mask paints the 256×256 global views; leave out --full", file=sys.stderr)
        return 2
    path = render_picture(args.variant, args.bottle, args.seed, args.at_s, args.full, args.out, args.mask)
    print(path)
    return 0
