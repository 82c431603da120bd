"""Flags every service shares (`--config`, `--connect`) and how they combine with the config file, and the
`--threads` of the commands that run torch, and counts that must be positive and shares."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def _count(text: str, minimum: int, note: str = "") -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if n < minimum:
        raise argparse.ArgumentTypeError(f"{n}: must be >= {minimum}{note}")
    return n


def thread_count(text: str) -> int:
    """argparse type of --threads: a count of torch threads, 0 for one per core (torch_threads)."""
    return _count(text, 0, " (0: one per core)")


def positive_count(text: str) -> int:
    """argparse type of a count that must be at least 1 (--candidates, --select-trials)."""
    return _count(text, 1)


def fraction(text: str) -> float:
    """argparse type of a share in [0, 1) (--select-split)."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 <= x < 1:
        raise argparse.ArgumentTypeError(f"{x:g}: must be in [0, 1)")
    return x


def torch_threads(requested: int) -> int:
    """The torch threads for --threads `requested`: itself, or for 0 the cores shared among the
    processes of a distributed run (WORLD_SIZE)."""
    if requested > 0:
        return requested
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return max(1, (os.cpu_count() or 1) // world)


def add_service_arguments(
    parser: argparse.ArgumentParser,
    *,
    config_help: str | None = None,
    connect_help: str | None = None,
    fleet_help: str | None = None,
) -> None:
    """--config, --connect and --fleet; the helps for a command whose flags mean more than a client's."""
    parser.add_argument(
        "--config", type=Path, metavar="FILE", help=config_help or "TOML config file (see deploy/)"
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=connect_help
        or "Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; replaces [zenoh] connect)",
    )
    parser.add_argument(
        "--fleet", help=fleet_help or "fleet name, the second chunk of every key (default: from config)"
    )


def load_service_config(args: argparse.Namespace, section: str, cls: type[T]):
    """The validated config for a service, with command-line flags applied over the file.

    Returns None after printing the error when the config or a flag is invalid: callers exit with 2.
    """
    from services.common.config import load_service_config as load
    from services.common.errors import M2RError
    from services.common.keys import check_name

    try:
        cfg = load(args.config, section, cls)
        if args.connect:
            cfg.common.zenoh = dataclasses.replace(cfg.common.zenoh, connect=list(args.connect))
        if args.fleet:
            cfg.common.fleet = args.fleet
        check_name("fleet", cfg.common.fleet)
        return cfg
    except M2RError as e:
        print(f"m2r {section}: bad configuration: {e}", file=sys.stderr)
        return None
