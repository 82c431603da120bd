"""The paper's robot state: 7-D (x, y, z, roll, pitch, yaw, gripper), its 10-D network encoding, and
actions as state differences.

state7 = [x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad, gripper_m] of the gripper tip in the robot base
frame, angles as extrinsic X-Y-Z (R = Rz(yaw)·Ry(pitch)·Rx(roll)), gripper_m the finger opening.
A gripper pointing down has roll near ±π, so a small motion can flip roll from +3.1 to −3.1: actions wrap
their angle components to (-π, π], and the network sees each angle as (sin, cos), which has no jump.
Every function takes leading batch dimensions.

The angles describe the *state frame*: the tip frame turned STATE_FRAME_TURN_RAD about its own z (approach)
axis. X-Y-Z angles are singular where the frame's x axis is vertical (pitch = ±90°), and the tip's x axis
is vertical whenever the gripper approaches from the side, as the right arm does through all of
GraspBottle: there (measured on the demonstrations) pitch sat at 89.6° ± 0.2°, roll and yaw each spread
over ±π, and a 1 mm step carried up to ±1.5 rad of opposite roll and yaw, which no network can regress.
The turned frame's x axis is the tip's y axis, horizontal in every subtask, so the angles stay regular.
The turn is about the tool axis, so rotations between two states (safety's step limits, the Rotate
tracker's turn about tool z) are the same in either frame.
"""

from __future__ import annotations

import numpy as np

from services.kinematics.rotations import matrix_from_rpy, rpy_from_matrix, wrap_angle
from services.kinematics.validate import finite_array

STATE7_NAMES = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad", "gripper_m")
ENCODE10_NAMES = (
    "x_m",
    "y_m",
    "z_m",
    "sin_roll",
    "cos_roll",
    "sin_pitch",
    "cos_pitch",
    "sin_yaw",
    "cos_yaw",
    "gripper_m",
)
ANGLES = slice(3, 6)  # where roll, pitch, yaw sit in state7 and action7
STATE_FRAME_TURN_RAD = np.pi / 2  # the state frame: the tip frame turned about its z axis (see above)
_TIP_FROM_STATE_FRAME = np.array(
    [
        [np.cos(STATE_FRAME_TURN_RAD), -np.sin(STATE_FRAME_TURN_RAD), 0.0],
        [np.sin(STATE_FRAME_TURN_RAD), np.cos(STATE_FRAME_TURN_RAD), 0.0],
        [0.0, 0.0, 1.0],
    ]
)


def state7_from_tip(base_from_tip, gripper_m) -> np.ndarray:
    """(..., 4, 4) tip pose and (...) opening in metres → (..., 7) state; angles in (-π, π]."""
    pose = finite_array(base_from_tip, "base_from_tip", (4, 4))
    grip = finite_array(gripper_m, "gripper_m", ())
    batch = np.broadcast_shapes(pose.shape[:-2], grip.shape)
    rpy = rpy_from_matrix(pose[..., :3, :3] @ _TIP_FROM_STATE_FRAME)
    parts = [pose[..., :3, 3], rpy, grip[..., None]]
    return np.concatenate([np.broadcast_to(p, batch + p.shape[-1:]) for p in parts], axis=-1)


def tip_from_state7(state7) -> tuple[np.ndarray, np.ndarray]:
    """(..., 7) state → (base_from_tip (..., 4, 4), gripper_m (...))."""
    s = finite_array(state7, "state7", (7,))
    base_from_tip = np.zeros((*s.shape[:-1], 4, 4))
    base_from_tip[..., :3, :3] = matrix_from_rpy(s[..., ANGLES]) @ _TIP_FROM_STATE_FRAME.T
    base_from_tip[..., :3, 3] = s[..., :3]
    base_from_tip[..., 3, 3] = 1.0
    return base_from_tip, s[..., 6].copy()


def encode10(state7) -> np.ndarray:
    """(..., 7) → (..., 10): x, y, z, sin/cos of roll, pitch, yaw, gripper (the network's input)."""
    s = finite_array(state7, "state7", (7,))
    angles = s[..., ANGLES]
    sin_cos = np.stack([np.sin(angles), np.cos(angles)], axis=-1).reshape((*s.shape[:-1], 6))
    return np.concatenate([s[..., :3], sin_cos, s[..., 6:]], axis=-1)


def decode10(encoded10) -> np.ndarray:
    """(..., 10) → (..., 7); each angle is atan2(sin, cos), so (sin, cos) pairs need not be unit length."""
    e = finite_array(encoded10, "encoded10", (10,))
    angles = np.arctan2(e[..., 3:9:2], e[..., 4:9:2])
    return np.concatenate([e[..., :3], wrap_angle(angles), e[..., 9:]], axis=-1)


def action7(state_now, state_next) -> np.ndarray:
    """The action that takes state_now to state_next: their difference, angles wrapped to (-π, π]."""
    now = finite_array(state_now, "state_now", (7,))
    nxt = finite_array(state_next, "state_next", (7,))
    delta = nxt - now
    delta[..., ANGLES] = wrap_angle(delta[..., ANGLES])
    return delta


def apply_action7(state7, action) -> np.ndarray:
    """state7 + action, angles wrapped to (-π, π]. The gripper is not clipped: the robot's safety clamps
    own the opening range (tool.GRIPPER_OPEN_MIN_M..GRIPPER_OPEN_MAX_M)."""
    s = finite_array(state7, "state7", (7,))
    a = finite_array(action, "action", (7,))
    out = s + a
    out[..., ANGLES] = wrap_angle(out[..., ANGLES])
    return out
