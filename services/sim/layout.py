"""Where everything stands in the world frame (metres; z up, x from the torso towards the table).

The two UR5 bases sit upright on the torso's shelf at the table's near edge, yawed by π so that the DH zero
pose (arm stretched along the base's −x) points at the table. The robot's right arm is on −y. The head
(stereo camera) is above the operator's head in the master variant and at the same pose on the robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

ARMS = ("left", "right")


@dataclass(frozen=True)
class BottleRegion:
    """Initial bottle pose, drawn uniformly per episode: centre x, y on the table and yaw about z."""

    x_m: tuple[float, float] = (0.44, 0.50)
    y_m: tuple[float, float] = (-0.05, 0.03)
    yaw_rad: tuple[float, float] = (-math.pi / 6, math.pi / 6)


@dataclass(frozen=True)
class Layout:
    table_top_z_m: float = 0.75
    table_centre_xy_m: tuple[float, float] = (0.62, 0.0)
    table_half_xy_m: tuple[float, float] = (0.40, 0.55)
    # Base frame (DH frame 0) of each arm in the world; yaw about z.
    base_xyz_m: dict[str, tuple[float, float, float]] = field(
        default_factory=lambda: {"left": (0.0, 0.34, 0.76), "right": (0.0, -0.34, 0.76)}
    )
    base_yaw_rad: float = math.pi
    # The head: midpoint between the two eyes, and the point the paper's crop centres look at.
    head_xyz_m: tuple[float, float, float] = (-0.10, 0.0, 1.40)
    head_target_xyz_m: tuple[float, float, float] = (0.47, -0.01, 0.87)
    stereo_baseline_m: float = 0.063  # ZED Mini
    bottle_region: BottleRegion = field(default_factory=BottleRegion)

    def world_from_base(self, arm: str) -> np.ndarray:
        """4x4 pose of the arm's base (DH frame 0) in the world: at base_xyz_m, yawed by base_yaw_rad."""
        c, s = math.cos(self.base_yaw_rad), math.sin(self.base_yaw_rad)
        out = np.eye(4)
        out[:2, :2] = [[c, -s], [s, c]]
        out[:3, 3] = self.base_xyz_m[arm]
        return out
