"""`m2r trainer [--config FILE] [--connect EP] [--fleet F] [--watch | --once | --serve-only]`: the
retraining service (trainer.service).

    --watch       (the default) a pass every [trainer] poll_s until SIGINT/SIGTERM, serving every version
                  and answering for the policy's aliases
    --once        one pass, then exit: the systemd timer runs this (exit 0 also when there is nothing to do)
    --serve-only  never train: serve and announce the registry's versions and answer for its aliases until
                  stopped (m2r-trainer-serve.service, beside the timer); versions a --once pass adds are
                  served within [trainer] poll_s

Data lives under M2R_HOME (default ./var). Exit status: 0 ok; 1 a pass failed (--once) or no Zenoh
session (--watch); 2 bad configuration.
"""

from __future__ import annotations

import argparse

from services.common.cli_args import add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--watch", action="store_true", help="retrain whenever enough new episodes arrive")
    mode.add_argument("--once", action="store_true", help="one pass, then exit")
    mode.add_argument(
        "--serve-only",
        action="store_true",
        help="serve and announce versions, answer alias queries; never train",
    )
    parser.add_argument(
        "--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="default INFO"
    )


def run(args: argparse.Namespace) -> int:
    import logging

    from services.common.cli_args import load_service_config
    from trainer.service import serve
    from trainer.settings import TrainerSettings

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = load_service_config(args, "trainer", TrainerSettings)
    if cfg is None:
        return 2
    return serve(cfg, once=args.once, train=not args.serve_only)
