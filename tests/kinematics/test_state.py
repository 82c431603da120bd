"""The paper's 7-D state, its 10-D encoding and the wrapped actions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.kinematics.errors import KinematicsInputError
from services.kinematics.rotations import matrix_from_rpy
from services.kinematics.state import (
    ENCODE10_NAMES,
    STATE7_NAMES,
    STATE_FRAME_TURN_RAD,
    action7,
    apply_action7,
    decode10,
    encode10,
    state7_from_tip,
    tip_from_state7,
)

PI = math.pi
states = st.tuples(
    st.floats(-1, 1),
    st.floats(-1, 1),
    st.floats(-1, 1),
    st.floats(-PI + 1e-9, PI),
    st.floats(-PI / 2 + 1e-3, PI / 2 - 1e-3),
    st.floats(-PI + 1e-9, PI),
    st.floats(0, 0.085),
).map(np.array)


@settings(max_examples=200, deadline=None)
@given(state=states)
def test_state7_round_trips_through_the_tip_pose(state):
    base_from_tip, gripper_m = tip_from_state7(state)
    # the angles are the state frame's: the tip frame turned a quarter turn about its own z axis
    turn = matrix_from_rpy([0.0, 0.0, STATE_FRAME_TURN_RAD])
    np.testing.assert_allclose(base_from_tip[:3, :3] @ turn, matrix_from_rpy(state[3:6]), atol=1e-15)
    np.testing.assert_allclose(state7_from_tip(base_from_tip, gripper_m), state, atol=1e-9)
    np.testing.assert_allclose(decode10(encode10(state)), state, atol=1e-12)


def test_gripper_pointing_down_has_roll_near_pi():
    base_from_tip = np.eye(4)
    base_from_tip[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tip z axis pointing at the table
    base_from_tip[:3, 3] = [0.4, -0.1, 0.2]
    state = state7_from_tip(base_from_tip, 0.05)
    np.testing.assert_allclose(state, [0.4, -0.1, 0.2, PI, 0.0, -PI / 2, 0.05], atol=1e-15)


def test_a_sideways_approach_is_far_from_the_angles_singularity():
    """GraspBottle's grasp: tip z horizontal (the approach), tip x pointing down. In the tip frame's own
    X-Y-Z angles that is pitch = 90°, where roll and yaw are undefined; the state frame keeps pitch at 0."""
    approach = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    x_axis = np.array([0.0, 0.0, -1.0])
    base_from_tip = np.eye(4)
    base_from_tip[:3, :3] = np.column_stack([x_axis, np.cross(approach, x_axis), approach])
    state = state7_from_tip(base_from_tip, 0.05)
    assert abs(state[4]) < 1e-9  # pitch
    # a small turn about the approach axis is a small change of one angle, not ±π swings of two
    nudged = base_from_tip.copy()
    nudged[:3, :3] = base_from_tip[:3, :3] @ matrix_from_rpy([0.0, 0.0, 0.01])
    step = action7(state, state7_from_tip(nudged, 0.05))
    assert np.abs(step[3:6]).max() == pytest.approx(0.01, abs=1e-9)


def test_encode10_layout():
    state = np.array([0.1, 0.2, 0.3, PI / 2, 0.0, -PI / 2, 0.04])
    enc = encode10(state)
    assert len(ENCODE10_NAMES) == enc.shape[-1] == 10 and len(STATE7_NAMES) == 7
    np.testing.assert_allclose(enc, [0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.04], atol=1e-15)
    # A network's (sin, cos) output need not be unit length: only the direction counts.
    scaled = enc.copy()
    scaled[3:9] *= 2.5
    np.testing.assert_allclose(decode10(scaled), state, atol=1e-15)


def test_roll_crossing_pi_is_a_small_action():
    now = np.array([0.4, 0.0, 0.2, 3.1, 0.0, -3.1, 0.03])
    nxt = np.array([0.41, 0.0, 0.2, -3.1, 0.0, 3.1, 0.02])
    act = action7(now, nxt)
    np.testing.assert_allclose(act, [0.01, 0.0, 0.0, 2 * PI - 6.2, 0.0, 6.2 - 2 * PI, -0.01], atol=1e-12)
    np.testing.assert_allclose(apply_action7(now, act), nxt, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(now=states, nxt=states)
def test_apply_action7_inverts_action7(now, nxt):
    act = action7(now, nxt)
    assert np.all(np.abs(act[3:6]) <= PI)
    out = apply_action7(now, act)
    np.testing.assert_allclose(out[[0, 1, 2, 6]], nxt[[0, 1, 2, 6]], atol=1e-12)
    # Angles agree as angles (π and −π are one).
    np.testing.assert_allclose(np.cos(out[3:6] - nxt[3:6]), 1.0, atol=1e-12)
    assert np.all(out[3:6] > -PI) and np.all(out[3:6] <= PI)


def test_batches_broadcast_the_gripper():
    rng = np.random.default_rng(11)
    rpy = rng.uniform(-1, 1, (5, 3))
    base_from_tip = np.tile(np.eye(4), (5, 1, 1))
    base_from_tip[:, :3, :3] = matrix_from_rpy(rpy) @ matrix_from_rpy([0.0, 0.0, -STATE_FRAME_TURN_RAD])
    state = state7_from_tip(base_from_tip, 0.02)
    assert state.shape == (5, 7)
    np.testing.assert_allclose(state[:, 3:6], rpy, atol=1e-12)
    np.testing.assert_array_equal(state[:, 6], 0.02)
    assert encode10(state.reshape(5, 1, 7)).shape == (5, 1, 10)
    assert action7(state, state[:1]).shape == (5, 7)


def test_bad_state_shapes_are_refused_by_name():
    with pytest.raises(KinematicsInputError, match="state7"):
        encode10(np.zeros(6))
    with pytest.raises(KinematicsInputError, match="encoded10"):
        decode10(np.zeros(7))
    with pytest.raises(KinematicsInputError, match="gripper_m holds NaN"):
        state7_from_tip(np.eye(4), float("nan"))
