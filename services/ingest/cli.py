"""`m2r ingest [--config FILE] [--connect EP] [--fleet F]`: run the ingest until SIGINT or SIGTERM.

Data lives under M2R_HOME (default ./var): shards in M2R_HOME/shards/<station>/, the catalog in
M2R_HOME/catalog.sqlite. Exit status: 0 after a clean stop, 1 if it cannot start, 2 for bad configuration.
"""

from __future__ import annotations

import argparse

from services.common.cli_args import add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument(
        "--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="default INFO"
    )


def run(args: argparse.Namespace) -> int:
    import logging

    from services.common.cli_args import load_service_config
    from services.ingest.service import serve
    from services.ingest.settings import IngestSettings

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = load_service_config(args, "ingest", IngestSettings)
    if cfg is None:
        return 2
    return serve(cfg)
