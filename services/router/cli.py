"""`m2r router --listen ENDPOINT`: run a Zenoh router until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse

from services.common.cli_args import add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447, or [router] listen)",
    )


def run(args: argparse.Namespace) -> int:
    from services.common.cli_args import load_service_config
    from services.router.service import serve
    from services.router.settings import RouterSettings

    cfg = load_service_config(args, "router", RouterSettings)
    if cfg is None:
        return 2
    if args.listen:
        cfg.service.listen = list(args.listen)
    return serve(cfg)
