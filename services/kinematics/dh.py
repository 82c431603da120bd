"""Standard (Denavit–Hartenberg) parameter tables of the UR arms the master controller copies.

Values are Universal Robots' published DH parameters, in metres and radians. The master controller of
the paper is built with the UR5's table, so one table serves both the master and the robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DHTable:
    """Standard DH convention: T_i = Rz(theta_i) · Tz(d_i) · Tx(a_i) · Rx(alpha_i).

    UR's published tables have no joint offsets: theta_i is the controller's joint angle q_i as it is.
    """

    name: str
    d_m: tuple[float, ...]
    a_m: tuple[float, ...]
    alpha_rad: tuple[float, ...]
    # Joint limits of the controller (UR arms: ±2π on every joint).
    q_min_rad: tuple[float, ...] = (-2 * math.pi,) * 6
    q_max_rad: tuple[float, ...] = (2 * math.pi,) * 6

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.d_m), np.array(self.a_m), np.array(self.alpha_rad)


UR5 = DHTable(
    name="ur5",
    d_m=(0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823),
    a_m=(0.0, -0.425, -0.39225, 0.0, 0.0, 0.0),
    alpha_rad=(math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0),
)

UR5E = DHTable(
    name="ur5e",
    d_m=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
    a_m=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
    alpha_rad=(math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0),
)

TABLES: dict[str, DHTable] = {t.name: t for t in (UR5, UR5E)}


def table(name: str) -> DHTable:
    """The DH table for a robot name ("ur5" or "ur5e"); a clear error for anything else."""
    try:
        return TABLES[name.lower()]
    except KeyError:
        raise ValueError(f"unknown robot {name!r}: expected one of {sorted(TABLES)}") from None
