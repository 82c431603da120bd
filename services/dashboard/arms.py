"""The arm skeleton the 3-D view draws: DH frame origins from the encoders, then the gripper tip.

Forward kinematics is services/kinematics/fk.py's `joint_frames` when that module is there; otherwise
the chain is computed here from the DH table in services/kinematics/dh.py (the same convention).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from services.kinematics.dh import DHTable, table

# Flange → fingertip centre along the flange z axis, m (services/kinematics/tool.py, when present).
DEFAULT_TIP_FROM_FLANGE_M = 0.16
# Arm bases in the world when neither the settings nor services/sim/layout.py say (m, rad).
DEFAULT_BASE_XYZ_M = {"left": (0.0, 0.34, 0.76), "right": (0.0, -0.34, 0.76)}
DEFAULT_BASE_YAW_RAD = math.pi


def arm_bases(
    left_xyz_m: Sequence[float] | None = None,
    right_xyz_m: Sequence[float] | None = None,
    yaw_rad: float | None = None,
) -> dict[str, tuple[tuple[float, ...], float]]:
    """arm → (base xyz in the world, yaw about z): the given values, else the sim layout's."""
    try:
        from services.sim.layout import Layout

        layout = Layout()
        xyz, yaw = dict(layout.base_xyz_m), layout.base_yaw_rad
    except ImportError:
        xyz, yaw = dict(DEFAULT_BASE_XYZ_M), DEFAULT_BASE_YAW_RAD
    given = {"left": left_xyz_m, "right": right_xyz_m}
    yaw = yaw if yaw_rad is None else yaw_rad
    return {
        arm: (tuple(given[arm] if given[arm] is not None else xyz[arm]), yaw) for arm in ("left", "right")
    }


def _dh_frames(q_rad: np.ndarray, dh: DHTable) -> list[np.ndarray]:
    """base_from_link_i for i = 0..6 (standard DH: Rz(q)·Tz(d)·Tx(a)·Rx(alpha)), each (4, 4)."""
    frames = [np.eye(4)]
    for q, d, a, alpha in zip(q_rad, dh.d_m, dh.a_m, dh.alpha_rad, strict=True):
        ct, st, ca, sa = np.cos(q), np.sin(q), np.cos(alpha), np.sin(alpha)
        link = np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
        )
        frames.append(frames[-1] @ link)
    return frames


def chain_function(robot: str = "ur5") -> Callable[[np.ndarray], np.ndarray]:
    """A function q_rad (6,) → (8, 3): base, the six DH frame origins up to the flange, and the tip, m."""
    dh = table(robot)
    try:
        from services.kinematics.fk import joint_frames
    except ImportError:
        joint_frames = None
    try:
        from services.kinematics.tool import GRIPPER_TIP_FROM_FLANGE_M as tip_m
    except ImportError:
        tip_m = DEFAULT_TIP_FROM_FLANGE_M

    def chain(q_rad: np.ndarray) -> np.ndarray:
        q = np.asarray(q_rad, dtype=np.float64).reshape(6)
        frames = joint_frames(q, dh) if joint_frames is not None else _dh_frames(q, dh)
        flange = frames[6]
        tip = flange[:3, 3] + tip_m * flange[:3, 2]
        return np.vstack([np.stack([f[:3, 3] for f in frames]), tip])

    return chain
