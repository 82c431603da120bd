"""Safety rules as properties: whatever the policy outputs, no command sent exceeds the limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.kinematics.fk import fk_tip
from services.kinematics.state import apply_action7, state7_from_tip, tip_from_state7
from services.robot import safety
from services.robot.robot import ARMS, Command
from services.robot.safety import Box, InterventionCounter, SafetyLimits, clamp_target, rotation_angle
from services.robot.ur5 import HOME_Q_RAD
from tests.robot.fakes import KinematicRobot

LIMITS = SafetyLimits()
EPS = 1e-9

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
wild = st.one_of(
    st.floats(min_value=-0.2, max_value=0.2),  # plausible actions
    st.floats(min_value=-1e6, max_value=1e6),  # absurd ones
    any_float,  # anything at all
)
action7 = arrays(np.float64, (7,), elements=wild)


def inside(box: Box, rng_u: np.ndarray) -> np.ndarray:
    lo, hi = np.asarray(box.min_m), np.asarray(box.max_m)
    return lo + rng_u * (hi - lo)


prev_states = st.builds(
    lambda arm, u, rpy, g: (arm, np.concatenate([inside(LIMITS.workspace[arm], u), rpy, [g]])),
    st.sampled_from(ARMS),
    arrays(np.float64, (3,), elements=st.floats(0.0, 1.0)),
    arrays(np.float64, (3,), elements=st.floats(-math.pi, math.pi)),
    st.floats(0.0, 0.085),
)


def check_limits(prev7: np.ndarray, out7: np.ndarray, arm: str, limits: SafetyLimits = LIMITS) -> None:
    assert np.all(np.isfinite(out7))
    assert np.linalg.norm(out7[:3] - prev7[:3]) <= limits.max_step_m + EPS
    assert rotation_angle(prev7[3:6], out7[3:6]) <= limits.max_step_rad + 1e-7
    assert abs(out7[6] - prev7[6]) <= limits.max_gripper_step_m + EPS
    assert limits.gripper_min_m <= out7[6] <= limits.gripper_max_m
    assert limits.workspace[arm].contains(out7[:3], tol=1e-9)


@given(prev=prev_states, target=arrays(np.float64, (7,), elements=st.floats(-1e3, 1e3)))
@settings(max_examples=300, deadline=None)
def test_clamped_targets_never_exceed_a_limit(prev, target) -> None:
    arm, prev7 = prev
    out, why = clamp_target(prev7, target, LIMITS, arm)
    check_limits(prev7, out, arm)
    if not why:
        assert np.allclose(out, target)


@given(prev=prev_states, target=arrays(np.float64, (7,), elements=st.floats(-1e3, 1e3)))
@settings(max_examples=100, deadline=None)
def test_clamping_twice_changes_nothing_more(prev, target) -> None:
    arm, prev7 = prev
    once, _ = clamp_target(prev7, target, LIMITS, arm)
    twice, why = clamp_target(prev7, once, LIMITS, arm)
    assert np.allclose(once, twice, atol=1e-9)
    assert "workspace" not in why and "clamp_position_step" not in why


@pytest.fixture(scope="module")
def robot():
    r = KinematicRobot()
    r.connect()
    yield r
    r.disconnect()


@given(
    actions=st.lists(st.one_of(action7, st.just(np.zeros(5)), st.just(np.array("x"))), min_size=1, max_size=8)
)
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_whatever_the_policy_outputs_no_command_exceeds_the_limits(robot, actions) -> None:
    """The runtime's path: target = state + Δ (refused when Δ is not finite (7,)), then Robot.act."""
    robot.begin_episode(0)
    prev = robot.last_sent or robot.hold("stalled_policy")
    arm = "left"
    for delta in actions:
        obs = robot.observe()
        if safety.invalid_vector(delta, (7,)):
            sent = robot.hold("invalid_action")
        else:
            sent = robot.act(Command({arm: apply_action7(obs.state7[arm], delta)}))
        for a in ARMS:
            check_limits(prev.target7[a], sent.target7[a], a)
            step = np.abs(sent.q_rad[a] - prev.q_rad[a])
            assert np.all(step <= LIMITS.max_joint_step_rad + EPS)
            assert np.all(sent.q_rad[a] >= np.asarray(LIMITS.joint_min_rad) - EPS)
            assert np.all(sent.q_rad[a] <= np.asarray(LIMITS.joint_max_rad) + EPS)
            # what is sent is what the joints do: the tip of the joint command is the target (or held)
            tip = state7_from_tip(fk_tip(sent.q_rad[a], robot.dh), sent.target7[a][6])
            assert np.allclose(tip[:3], sent.target7[a][:3], atol=1e-6)
        prev = sent


def test_the_kinematic_robot_starts_inside_the_workspace() -> None:
    for arm in ARMS:
        tip = fk_tip(np.asarray(HOME_Q_RAD[arm]), "ur5")[:3, 3]
        assert LIMITS.workspace[arm].contains(tip)


def test_from_outside_the_box_a_target_is_approached_at_the_step_limit() -> None:
    arm = "right"
    box = LIMITS.workspace[arm]
    prev = np.array([box.max_m[0] + 0.2, -0.2, 0.1, math.pi, 0.0, 0.0, 0.05])  # 20 cm outside in x
    out, why = clamp_target(prev, prev.copy(), LIMITS, arm)
    assert "workspace" in why and "clamp_position_step" in why
    assert np.linalg.norm(out[:3] - prev[:3]) == pytest.approx(LIMITS.max_step_m)
    assert out[0] < prev[0]  # towards the box


def test_unreachable_and_jumping_targets_make_the_arm_hold() -> None:
    q = np.asarray(HOME_Q_RAD["left"])
    far = tip_from_state7(np.array([-3.0, 0.0, 0.3, math.pi, 0.0, 0.0, 0.0]))[0]
    got, why = safety.resolve_joints(far, q, safety_robot(), LIMITS)
    assert why == "ik_failure" and np.array_equal(got, q)
    near = fk_tip(q, "ur5")
    turned = near.copy()
    turned[:3, :3] = near[:3, :3] @ np.diag([-1.0, -1.0, 1.0])  # half a turn of the wrist in one step
    got, why = safety.resolve_joints(turned, q, safety_robot(), LIMITS)
    assert why == "joint_step" and np.array_equal(got, q)
    got, why = safety.resolve_joints(near, q, safety_robot(), LIMITS)
    assert why == "" and np.allclose(got, q, atol=1e-9)


def test_joint_limits_are_enforced() -> None:
    q = np.asarray(HOME_Q_RAD["right"]).copy()
    q[2] = 2.85  # elbow near its 2.9 rad limit
    tight = SafetyLimits(joint_max_rad=(6.3, 6.3, 2.86, 6.3, 6.3, 6.3))
    tip = fk_tip(np.asarray([*q[:2], 2.88, *q[3:]]), "ur5")
    _, why = safety.resolve_joints(tip, q, safety_robot(), tight)
    assert why == "joint_limit"


def safety_robot():
    from services.kinematics.dh import UR5

    return UR5


@pytest.mark.parametrize(
    ("value", "problem"),
    [(np.zeros(7), ""), (np.zeros(6), "shape"), ([np.nan] * 7, "NaN"), ("seven", "numeric"), (None, "shape")],
)
def test_invalid_vectors_are_named(value, problem: str) -> None:
    got = safety.invalid_vector(value, (7,))
    assert (problem in got) if problem else got == ""


def test_stale_observations_and_stalls_by_the_clock() -> None:
    period = 0.1
    assert not safety.is_stale(0, int(0.2e9), LIMITS)
    assert safety.is_stale(0, int(0.2e9) + 1, LIMITS)
    assert not safety.is_stalled(0, int(2 * period * 1e9), period, LIMITS)
    assert safety.is_stalled(0, int(2 * period * 1e9) + 1, period, LIMITS)


def test_every_intervention_is_counted_by_rule_and_rules_are_known() -> None:
    c = InterventionCounter()
    c.count(["workspace", "workspace", "clamp_position_step"])
    c.count(["workspace"])
    assert c.snapshot() == {"workspace": 2, "clamp_position_step": 1} and c.total() == 3
    with pytest.raises(ValueError, match="unknown safety rule"):
        c.count(["teleport"])


def test_limits_reject_nonsense() -> None:
    with pytest.raises(ValueError, match="max_step_m"):
        SafetyLimits(max_step_m=float("nan"))
    with pytest.raises(ValueError, match="min < max"):
        Box((0, 0, 0), (0, 1, 1))
