"""`m2r router --listen ENDPOINT`: run a Zenoh router until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse

from services.common.cli_args import add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # A router is nobody's client: its --connect names the routers it meshes with.
    add_service_arguments(
        parser,
        connect_help="another router to mesh with, e.g. tcp/10.0.0.2:7447 (repeatable; replaces [router] "
        "connect)",
    )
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
    if args.connect:  # the helper put it in [zenoh] connect, which the router does not use
        cfg.service.connect = list(args.connect)
    return serve(cfg)
