"""`m2r dashboard`: serve the live rerun view of the fleet (or `--save FILE.rrd`) until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse

from services.common.cli_args import add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument(
        "--web-port", type=int, metavar="PORT", help="web viewer port (default 9090; 0: no web viewer)"
    )
    parser.add_argument("--grpc-port", type=int, metavar="PORT", help="rerun gRPC server port (default 9876)")
    parser.add_argument(
        "--bind", metavar="ADDRESS", help="address both servers bind to (default 127.0.0.1: this host only)"
    )
    parser.add_argument(
        "--save", metavar="FILE.rrd", help="record to this .rrd file instead of serving a viewer"
    )


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import sys

    from services.common.cli_args import load_service_config
    from services.common.errors import ConfigError
    from services.dashboard.settings import DashboardSettings

    cfg = load_service_config(args, "dashboard", DashboardSettings)
    if cfg is None:
        return 2
    overrides = {
        name: value
        for name, value in (
            ("web_port", args.web_port),
            ("grpc_port", args.grpc_port),
            ("bind", args.bind),
            ("save", args.save),
        )
        if value is not None
    }
    try:
        settings = _with_overrides(cfg.service, overrides)
    except ConfigError as e:
        print(f"m2r dashboard: bad option: {e}", file=sys.stderr)
        return 2
    cfg = dataclasses.replace(cfg, service=settings)

    from services.dashboard.service import serve

    return serve(cfg)


def _with_overrides(settings, overrides: dict):
    """The settings with command-line values applied, checked by the same limits as the config file."""
    import dataclasses

    from services.common.config import from_mapping

    current = {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)}
    return from_mapping(type(settings), {**current, **overrides}, "dashboard")
