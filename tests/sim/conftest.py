"""Shared simulated episodes: run once per session, reused by the contract and stream tests."""

from __future__ import annotations

import pytest

from services.sim.rig import RigConfig, SimRig

SEED = 0  # a seed whose demonstration succeeds (asserted in test_detectors.py)


@pytest.fixture(scope="session")
def master_episode() -> list:
    """Every sample of one full demonstration (bottle A, no images)."""
    with SimRig(RigConfig(render=False)) as rig:
        return list(rig.episode(SEED))


@pytest.fixture(scope="session")
def calibration_session():
    """A short simulated calibration session (10 sweep waypoints) on the master rig."""
    from services.sim.calibration_session import calibrate

    with SimRig(RigConfig(render=False)) as rig:
        return calibrate(rig, waypoints=10, seed=3)
