"""Forward kinematics of the UR family from a standard DH table: link frames, flange, tool tip, Jacobian.

All functions take a batch of joint vectors q_rad of shape (..., 6) and return (..., 4, 4) transforms
(or (..., 6, 6) Jacobians); a single (6,) vector gives a single (4, 4).
"""

from __future__ import annotations

import numpy as np

from services.kinematics.dh import UR5, DHTable, table
from services.kinematics.errors import KinematicsInputError
from services.kinematics.tool import GRIPPER_TIP_FROM_FLANGE_M, flange_from_tip
from services.kinematics.validate import finite_array


def as_table(robot: DHTable | str) -> DHTable:
    """A DHTable from a table or a robot name ("ur5", "ur5e")."""
    if isinstance(robot, DHTable):
        return robot
    if isinstance(robot, str):
        try:
            return table(robot)
        except ValueError as err:
            raise KinematicsInputError(str(err)) from None
    raise KinematicsInputError(f"robot must be a DHTable or a robot name, got {robot!r}")


def check_q(q_rad, name: str = "q_rad") -> np.ndarray:
    """Joint angles as a float array of shape (..., 6), finite; raises naming `name` otherwise."""
    return finite_array(q_rad, name, (6,))


def link_transforms(q_rad, robot: DHTable | str = UR5) -> np.ndarray:
    """(..., 6) → (..., 6, 4, 4): T_i = Rz(q_i) · Tz(d_i) · Tx(a_i) · Rx(alpha_i), link i-1 → link i."""
    q = check_q(q_rad)
    d, a, alpha = as_table(robot).as_arrays()
    ct, st = np.cos(q), np.sin(q)
    ca, sa = np.cos(alpha), np.sin(alpha)
    out = np.zeros((*q.shape, 4, 4))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2], out[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2], out[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    out[..., 2, 1], out[..., 2, 2], out[..., 2, 3] = sa, ca, d
    out[..., 3, 3] = 1.0
    return out


def joint_frames(q_rad, robot: DHTable | str = UR5) -> list[np.ndarray]:
    """The 7 DH frames base_from_link_i for i = 0..6, each (..., 4, 4).

    frames[0] is the base (identity); frames[i] is attached to link i; joint i+1 turns about frames[i]'s
    z axis through its origin; frames[6] is the flange. A scene builder places link i's body at frames[i].
    """
    links = link_transforms(q_rad, robot)
    frame = np.broadcast_to(np.eye(4), (*links.shape[:-3], 4, 4)).copy()
    frames = [frame]
    for i in range(6):
        frame = frame @ links[..., i, :, :]
        frames.append(frame)
    return frames


def fk_flange(q_rad, robot: DHTable | str = UR5) -> np.ndarray:
    """base_from_flange (..., 4, 4) for joint angles q_rad (..., 6)."""
    return joint_frames(q_rad, robot)[6]


def fk_tip(
    q_rad, robot: DHTable | str = UR5, tip_from_flange_m: float = GRIPPER_TIP_FROM_FLANGE_M
) -> np.ndarray:
    """base_from_tip (..., 4, 4): the flange frame moved tip_from_flange_m along its own z axis."""
    return fk_flange(q_rad, robot) @ flange_from_tip(tip_from_flange_m)


def jacobian(q_rad, robot: DHTable | str = UR5, tip_from_flange_m: float = 0.0) -> np.ndarray:
    """Geometric Jacobian (..., 6, 6) in the base frame: rows vx, vy, vz (m/s), wx, wy, wz (rad/s).

    Column i is joint i+1's effect on the point tip_from_flange_m along the flange z axis (0 = the flange
    origin): z × (p_point − p_joint) for the linear part and the joint axis z for the angular part.
    """
    frames = joint_frames(q_rad, robot)
    point = (frames[6] @ flange_from_tip(tip_from_flange_m))[..., :3, 3]
    axes = np.stack([f[..., :3, 2] for f in frames[:6]], axis=-1)  # (..., 3, 6)
    origins = np.stack([f[..., :3, 3] for f in frames[:6]], axis=-1)
    linear = np.cross(axes, point[..., :, None] - origins, axis=-2)
    return np.concatenate([linear, axes], axis=-2)
