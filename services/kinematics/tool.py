"""The 1-DoF gripper mounted on the flange: where its fingertip centre is, and how far it opens.

The simulated gripper (services/sim) is built to match these numbers, and the master rig's handle is
calibrated to the same tip point, so one constant ties demonstrations, the twin and the robot together.
"""

from __future__ import annotations

import math

import numpy as np

from services.kinematics.errors import KinematicsInputError

# Flange → centre between the fingertips, along the flange's z axis (the tool axis), in metres.
GRIPPER_TIP_FROM_FLANGE_M = 0.16

# Finger opening (distance between the finger pads), metres: 0 = closed, 0.085 = fully open (2F-85 class).
GRIPPER_OPEN_MIN_M = 0.0
GRIPPER_OPEN_MAX_M = 0.085


def check_tip_distance(tip_from_flange_m: float) -> float:
    """The flange→tip distance as a float; a clear error for NaN, inf or a non-number."""
    try:
        value = float(tip_from_flange_m)
    except (TypeError, ValueError):
        raise KinematicsInputError(
            f"tip_from_flange_m must be a number of metres, got {tip_from_flange_m!r}"
        ) from None
    if not math.isfinite(value):
        raise KinematicsInputError(f"tip_from_flange_m must be finite, got {value}")
    return value


def flange_from_tip(tip_from_flange_m: float = GRIPPER_TIP_FROM_FLANGE_M) -> np.ndarray:
    """The tip frame in flange coordinates (4x4): same orientation, moved along the flange z axis.

    base_from_tip = base_from_flange @ flange_from_tip(L); base_from_flange = base_from_tip @ inv(...).
    """
    flange_from_tip_4x4 = np.eye(4)
    flange_from_tip_4x4[2, 3] = check_tip_distance(tip_from_flange_m)
    return flange_from_tip_4x4


def tip_from_flange(tip_from_flange_m: float = GRIPPER_TIP_FROM_FLANGE_M) -> np.ndarray:
    """The inverse of flange_from_tip: the flange frame in tip coordinates (4x4)."""
    tip_from_flange_4x4 = np.eye(4)
    tip_from_flange_4x4[2, 3] = -check_tip_distance(tip_from_flange_m)
    return tip_from_flange_4x4
