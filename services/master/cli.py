"""`m2r master --station ID --rig sim|replay|hardware`: one demonstration station's agent."""

from __future__ import annotations

import argparse

from services.common.cli_args import add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--station", help="station id (default: [master] station)")
    parser.add_argument(
        "--rig", choices=("sim", "replay", "hardware"), help="rig backend (default: [master] rig)"
    )
    parser.add_argument(
        "--episodes", type=int, metavar="N", help="record N episodes, wait for their acks, exit"
    )
    parser.add_argument(
        "--ack-timeout",
        type=float,
        default=300.0,
        metavar="S",
        help="with --episodes: how long to wait for acks",
    )
    parser.add_argument("--pace", type=float, help="sim/replay: capture clock × real time (0: flat out)")
    parser.add_argument(
        "--calibration",
        metavar="FILE",
        help="calibration artifact applied to FK(encoders) (default: [master])",
    )
    sim = parser.add_argument_group("sim rig")
    sim.add_argument("--bottle", choices=("A", "B", "C"), default="A", help="bottle of the simulated task")
    sim.add_argument("--seed", type=int, default=0, help="seed of the first simulated episode")
    replay = parser.add_argument_group("replay rig")
    replay.add_argument("--shard", action="append", metavar="FILE", help="MCAP shard to replay (repeatable)")


def run(args: argparse.Namespace) -> int:
    import logging
    import signal
    import sys
    import threading

    from services.common.cli_args import load_service_config
    from services.common.errors import M2RError
    from services.common.keys import check_name
    from services.common.paths import m2r_home
    from services.master.agent import MasterAgent
    from services.master.rigs import make_rig
    from services.master.settings import MasterSettings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = load_service_config(args, "master", MasterSettings)
    if cfg is None:
        return 2
    if args.episodes is not None and args.episodes < 1:
        print("m2r master: --episodes must be at least 1", file=sys.stderr)
        return 2
    s = cfg.service
    s.station = args.station or s.station
    try:  # a --station replaces what MasterSettings checked: it names the spool directory
        check_name("station", s.station)
    except M2RError as e:
        print(f"m2r master: {e}", file=sys.stderr)
        return 2
    s.rig = args.rig or s.rig
    s.pace = s.pace if args.pace is None else args.pace
    s.calibration = args.calibration or s.calibration
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        rig = make_rig(s, args)
        agent = MasterAgent(cfg, rig, m2r_home())
        return agent.run(stop, episodes=args.episodes, ack_timeout_s=args.ack_timeout)
    except M2RError as e:
        print(f"m2r master: {e}", file=sys.stderr)
        return 1
