"""Rig backends: `sim` (the scripted demonstrator in the master variant), `replay`, `hardware`."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from services.common.errors import M2RError

if TYPE_CHECKING:  # at run time, settings imports this package's hardware settings: no cycle
    from services.master.rig import Rig
    from services.master.settings import MasterSettings


def make_rig(settings: MasterSettings, args: argparse.Namespace) -> Rig:
    """The rig a station's settings and flags ask for; imports only the backend used."""
    if settings.rig == "sim":
        from services.master.rigs.sim import SimRig

        return SimRig(
            bottle=args.bottle, first_seed=args.seed, rates=settings.rates_hz, demo=settings.sim.demo_config()
        )
    if settings.rig == "replay":
        from services.master.rigs.replay import ReplayRig

        if not args.shard:
            raise M2RError("--rig replay needs at least one --shard FILE")
        return ReplayRig(args.shard)
    if settings.rig == "hardware":
        from services.master.rigs.hardware import HardwareRig

        return HardwareRig(settings)
    raise M2RError(f"unknown rig {settings.rig!r}")
