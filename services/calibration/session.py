"""From pairs to a versioned calibration artifact with its error table; pairs from the simulator."""

from __future__ import annotations

import hashlib
import json
import time

import numpy as np

from services.calibration.artifact import Calibration
from services.calibration.fit import fit
from services.calibration.pairs import Pairs
from services.calibration.report import error_table


def calibrate_pairs(pairs: Pairs, axes_from_base: dict[str, np.ndarray] | None = None):
    """Fit every arm; the version names the fit's content, so the same fit always gets the same name."""
    arms, tables = {}, {}
    for arm, (master, robot) in sorted(pairs.items()):
        arms[arm] = fit(master, robot)
        tables[arm] = error_table(master, robot, arms[arm], (axes_from_base or {}).get(arm))
        tables[arm]["pairs"] = len(master)
    digest = hashlib.sha256(
        json.dumps({a: [c.a_p.round(9).tolist(), c.a_o.round(9).tolist()] for a, c in arms.items()}).encode()
    ).hexdigest()[:8]
    version = f"cal-{time.strftime('%Y%m%d', time.gmtime())}-{digest}"
    return Calibration(version=version, arms=arms, residuals=tables), tables


def sim_pairs(bottle: str, waypoints: int, seed: int) -> tuple[Pairs, dict[str, np.ndarray]]:
    """The simulated calibration session (services/sim/calibration_session.py): the operator sweeps each
    master handle while encoders and motion capture record. Returns the pairs and, per arm, the rotation
    world_from_base, so that errors are reported along the world's axes (gravity is −z)."""
    from services.sim.calibration_session import collect_pairs
    from services.sim.rig import RigConfig, SimRig

    with SimRig(RigConfig(bottle=bottle, render=False)) as rig:
        pairs = collect_pairs(rig, waypoints, seed)
        axes = {arm: rig.world.world_from_base(arm)[:3, :3] for arm in pairs}
    return pairs, axes
