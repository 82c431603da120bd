"""`m2r up`: the embedded default: the whole fleet on this machine."""

from __future__ import annotations

import argparse

from services.common.cli_args import add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # Every service here is a client of the fleet's own router at --port: the flags mean that.
    add_service_arguments(
        parser,
        config_help="TOML config file (see deploy/), validated whole and given to every service, each "
        "reading its own section; 127.0.0.1 at --port replaces [router] listen and [zenoh] connect",
        connect_help="another router for the fleet's router to mesh with (repeatable; replaces [router] "
        "connect)",
        fleet_help="fleet name, the second chunk of every key (default: from --config, else local)",
    )
    parser.add_argument("--masters", type=int, default=3, help="simulated master stations (default 3)")
    parser.add_argument(
        "--episodes", type=int, metavar="N", help="episodes per master (default: until Ctrl-C)"
    )
    parser.add_argument(
        "--exit-when-done",
        action="store_true",
        help="with --episodes: once all are in, train a policy, evaluate it in the twin, print the table",
    )
    parser.add_argument(
        "--profile",
        choices=("cpu", "smoke", "paper"),
        default="cpu",
        help="--exit-when-done: the training profile (default cpu)",
    )
    parser.add_argument(
        "--trials", type=int, default=10, help="--exit-when-done: evaluation trials (default 10)"
    )
    parser.add_argument(
        "--no-learning", action="store_true", help="continuous runs: no trainer service and no robot agent"
    )
    parser.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (default 7447)")
    parser.add_argument("--bottle", choices=("A", "B", "C"), default="A")
    parser.add_argument("--pace", type=float, default=1.0, help="sim time × real time (0: flat out)")
    parser.add_argument("--no-dashboard", action="store_true", help="do not start the rerun dashboard")
    parser.add_argument("--web-port", type=int, default=9090, help="dashboard viewer port on 127.0.0.1")
    parser.add_argument("--grpc-port", type=int, default=9876, help="dashboard gRPC port on 127.0.0.1")
    parser.add_argument("--calibration", metavar="FILE", help="calibration artifact every station applies")


def run(args: argparse.Namespace) -> int:
    import signal
    import sys
    import threading

    from services.common.config import load_service_config
    from services.common.errors import M2RError
    from services.common.keys import check_name
    from services.common.paths import m2r_home
    from services.fleet.up import UpOptions, run_up
    from services.router.settings import RouterSettings

    try:
        # Any section would do: the whole file is validated, the way every service does.
        cfg = load_service_config(args.config, "router", RouterSettings)
        fleet = check_name("fleet", args.fleet or (cfg.common.fleet if args.config else "local"))
    except M2RError as e:
        print(f"m2r up: bad configuration: {e}", file=sys.stderr)
        return 2
    if args.masters < 1 or (args.episodes is not None and args.episodes < 1):
        print("m2r up: --masters and --episodes must be at least 1", file=sys.stderr)
        return 2
    if args.exit_when_done and args.episodes is None:
        print("m2r up: --exit-when-done needs --episodes N", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    opts = UpOptions(
        home=m2r_home().resolve(),
        masters=args.masters,
        episodes=args.episodes,
        port=args.port,
        bottle=args.bottle,
        pace=args.pace,
        dashboard=not args.no_dashboard,
        fleet=fleet,
        config=str(args.config.resolve()) if args.config else "",
        connect=list(args.connect or []),
        zenoh=cfg.common.zenoh,
        calibration=args.calibration or "",
        learning=not args.no_learning,
        dashboard_ports=(args.web_port, args.grpc_port),
        exit_when_done=args.exit_when_done,
        profile=args.profile,
        trials=args.trials,
    )
    return run_up(opts, stop)
