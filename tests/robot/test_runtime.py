"""The subtask rule on its own, and the runtime driving a robot through the three subtasks."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from services.kinematics.rotations import matrix_from_rpy, rpy_from_matrix
from services.robot.runtime import PolicyRuntime
from services.robot.transitions import (
    DONE,
    SubtaskTracker,
    TransitionRule,
    gripper_grasped,
    gripper_step,
    holds_still,
    tool_z_turn_rad,
)
from tests.robot.fakes import KinematicRobot, scripted_policy

RULE = TransitionRule()
DOWN = np.array([math.pi, 0.0, 0.0])  # a tool pointing down (z along −world z)


def state(rpy=DOWN, gripper: float = 0.085) -> np.ndarray:
    return np.array([0.0, 0.0, 0.2, *rpy, gripper])


@pytest.mark.parametrize(
    ("command", "gap", "previous", "grasped"),
    [
        (0.060, 0.068, 0.068, True),  # squeezing a bottle, settled
        (0.060, 0.068, 0.075, False),  # still closing
        (0.068, 0.068, 0.068, False),  # at its command: nothing in the way
        (0.000, 0.002, 0.002, False),  # closed on nothing
        (0.060, 0.068, None, False),  # no previous reading yet
    ],
)
def test_a_grasp_is_a_blocked_settled_gripper(command, gap, previous, grasped) -> None:
    assert gripper_grasped(command, gap, previous, RULE) is grasped


def test_the_opening_turn_of_a_down_pointing_tool_is_negative_about_its_z() -> None:
    r0 = matrix_from_rpy(DOWN)
    up = 0.2  # rad counter-clockwise about world z, seen from above: the cap's opening sense
    r1 = np.array([[math.cos(up), -math.sin(up), 0], [math.sin(up), math.cos(up), 0], [0, 0, 1]]) @ r0
    assert tool_z_turn_rad(DOWN, rpy_from_matrix(r1)) == pytest.approx(-up)
    assert RULE.open_sign * tool_z_turn_rad(DOWN, rpy_from_matrix(r1)) > 0


def feed(tracker: SubtaskTracker, right_cmd, right_gap, left_cmd, left_gap, left_rpy=DOWN):
    return tracker.update(
        {"right": state(gripper=right_cmd), "left": state(left_rpy, left_cmd)},
        {"right": right_gap, "left": left_gap},
    )


def test_grasps_then_wrist_rotation_walk_through_the_subtasks() -> None:
    t = SubtaskTracker(RULE, period_s=0.1)
    for _ in range(5):
        assert feed(t, 0.085, 0.085, 0.085, 0.085) is None  # open hands: nothing happens
    trs = [feed(t, 0.060, 0.068, 0.085, 0.085) for _ in range(RULE.hold_steps + 1)]
    # the first closed reading has no settled predecessor, then hold_steps settled ones
    assert trs[:-1] == [None] * RULE.hold_steps
    tr = trs[-1]
    assert tr is not None and (tr.ended, tr.next, tr.reason) == ("GraspBottle", "GraspCap", "grasped")
    while (tr := feed(t, 0.060, 0.068, 0.026, 0.030)) is None:
        pass
    assert (tr.ended, tr.next) == ("GraspCap", "Rotate")
    # Rotate: turning with the fingers open does not count; turning while grasped does.
    rpy = DOWN.copy()
    turned = 0.0
    while True:
        r = np.array([[math.cos(0.1), -math.sin(0.1), 0], [math.sin(0.1), math.cos(0.1), 0], [0, 0, 1]])
        rpy = rpy_from_matrix(r @ matrix_from_rpy(rpy))
        turned += 0.1
        tr = feed(t, 0.060, 0.068, 0.040, 0.040, rpy)  # open: no progress
        assert tr is None and t.rotated_rad == pytest.approx(0.0, abs=1e-9)
        if turned > 0.3:
            break
    while (tr := feed(t, 0.060, 0.068, 0.026, 0.030, rpy)) is None:
        r = np.array([[math.cos(0.1), -math.sin(0.1), 0], [math.sin(0.1), math.cos(0.1), 0], [0, 0, 1]])
        rpy = rpy_from_matrix(r @ matrix_from_rpy(rpy))
    assert (tr.ended, tr.next, tr.reason) == ("Rotate", DONE, "rotated")
    assert t.rotated_rad >= RULE.rotate_done_rad and t.done


def test_a_subtask_past_its_budget_ends_the_episode() -> None:
    rule = TransitionRule(budget_s={"GraspBottle": 0.5, "GraspCap": 1.0, "Rotate": 1.0})
    t = SubtaskTracker(rule, period_s=0.1)
    trs = [feed(t, 0.085, 0.085, 0.085, 0.085) for _ in range(5)]
    assert trs[:4] == [None] * 4 and (trs[4].reason, trs[4].next) == ("timeout", DONE)
    assert feed(t, 0.085, 0.085, 0.085, 0.085) is None and t.done


def close_and_turn(subtask: str, state7: np.ndarray, step: int) -> np.ndarray:
    """A 'policy' that closes the acting gripper, and in Rotate turns the wrist open."""
    a = np.zeros(7)
    a[6] = -0.01 if state7[6] > 0.021 else 0.0
    if subtask == "Rotate":
        a[6] = 0.0
        r0 = matrix_from_rpy(state7[3:6])
        # open sense: negative about the tool's own z
        c, s = math.cos(-0.12), math.sin(-0.12)
        r1 = r0 @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        a[3:6] = rpy_from_matrix(r1) - state7[3:6]
        a[3:6] = (a[3:6] + math.pi) % (2 * math.pi) - math.pi
    return a


def test_the_runtime_switches_subtasks_and_arms_by_the_rule() -> None:
    robot = KinematicRobot(object_width_m={"right": 0.068, "left": 0.03})
    policy = scripted_policy(close_and_turn)
    steps = []
    with robot:
        robot.begin_episode(0)
        runtime = PolicyRuntime(robot, policy)
        result = runtime.run_episode(on_step=steps.append)
    assert result.outcome == "done" and result.reached == DONE
    assert [(t.ended, t.reason) for t in result.transitions] == [
        ("GraspBottle", "grasped"),
        ("GraspCap", "grasped"),
        ("Rotate", "rotated"),
    ]
    subtasks = [s.subtask for s in steps]
    assert subtasks[0] == "GraspBottle" and subtasks[-1] == "Rotate"
    assert subtasks == sorted(subtasks, key=["GraspBottle", "GraspCap", "Rotate"].index)  # never back
    # the acting arm moves, the other holds: right gripper closes in GraspBottle, then stays squeezing
    first_cap = subtasks.index("GraspCap")
    right_grip = [s.sent.target7["right"][6] for s in steps]
    assert right_grip[first_cap - 1] < 0.068 and len(set(np.round(right_grip[first_cap:], 9))) == 1
    assert len(result.inference_ms) == result.steps and all(ms >= 0 for ms in result.inference_ms)
    assert result.inference_subtasks == subtasks  # each inference time with the subtask it acted in
    assert robot.interventions.total() == 0


@pytest.mark.parametrize(
    ("subtask", "command", "gap", "still"),
    [
        ("GraspBottle", 0.060, 0.068, True),  # the fingers on the bottle, closing further: no pushing
        ("GraspBottle", 0.070, 0.070, False),  # still closing in the air: the approach goes on
        ("GraspCap", 0.020, 0.030, True),
        ("GraspCap", 0.000, 0.002, False),  # closed on nothing: free to move and try again
        ("Rotate", 0.020, 0.030, False),  # turning the cap is moving while gripping
    ],
)
def test_the_arm_holds_still_while_its_fingers_grip_in_a_grasp_subtask(subtask, command, gap, still):
    assert holds_still(subtask, command, gap, RULE) is still
    assert not holds_still(subtask, command, gap, TransitionRule(grip_hold=()))


def test_only_grasp_subtasks_can_hold_still_while_gripping() -> None:
    with pytest.raises(ValueError, match="grip_hold"):
        TransitionRule(grip_hold=("Rotate",))


FREE, TOUCHING = (0.085, 0.085), (0.019, 0.020)  # (command, measured opening): in the air, on the cap


@pytest.mark.parametrize(
    ("subtask", "delta", "fingers", "sent"),
    [
        ("GraspCap", -0.0008, FREE, 0.0),  # a regression's small closing bias while reaching: not sent
        ("GraspCap", -0.007, FREE, -0.007),  # the demonstrator's closing at the grasp goes through
        ("GraspCap", 0.0008, FREE, 0.0008),  # opening is never held back
        ("GraspCap", -0.0008, TOUCHING, -0.0008),  # on the cap, a small closing deepens the squeeze
        ("GraspBottle", -0.0008, FREE, -0.0008),  # only the listed subtasks
        ("Rotate", -0.0008, FREE, -0.0008),
    ],
)
def test_small_closings_while_reaching_for_the_cap_are_not_sent(subtask, delta, fingers, sent) -> None:
    assert gripper_step(subtask, delta, *fingers, RULE) == sent
    assert gripper_step(subtask, delta, *fingers, TransitionRule(close_deadband=())) == delta


def test_the_close_dead_band_is_checked() -> None:
    with pytest.raises(ValueError, match="close_deadband"):
        TransitionRule(close_deadband=("Rotate",))
    for bad in (-0.001, 0.06, math.nan):
        with pytest.raises(ValueError, match="close_deadband_m"):
            TransitionRule(close_deadband_m=bad)


def creep_then_close(subtask: str, state7: np.ndarray, step: int) -> np.ndarray:
    """Closes 0.8 mm every step, then 8 mm a step from the fourth; then creeps again from the seventh."""
    return np.array([0, 0, 0, 0, 0, 0, -0.008 if 3 <= step < 6 else -0.0008])


def run_creep(object_width_m: float) -> tuple[list, object]:
    robot = KinematicRobot(object_width_m={"right": object_width_m, "left": 0.0})
    steps = []
    rule = TransitionRule(close_deadband=("GraspBottle",), hold_steps=100)  # stays in the first subtask
    with robot:
        robot.begin_episode(0)
        result = PolicyRuntime(robot, scripted_policy(creep_then_close), rule=rule, max_steps=9).run_episode(
            on_step=steps.append
        )
    return steps, result


def test_a_policy_creeping_its_gripper_shut_keeps_it_open_until_it_closes_for_real() -> None:
    steps, result = run_creep(object_width_m=0.0)  # nothing between the fingers
    grip = [s.sent.target7["right"][6] for s in steps]
    assert grip[:6] == pytest.approx([0.085, 0.085, 0.085, 0.077, 0.069, 0.061])
    assert grip[6:] == pytest.approx([0.061] * 3)  # free again: the creep is held back again
    assert result.deadband_steps == 6
    assert steps[0].action7[6] == pytest.approx(-0.0008)  # the record keeps the policy's own Δ


def test_once_the_fingers_touch_the_object_small_closings_deepen_the_squeeze() -> None:
    steps, result = run_creep(object_width_m=0.066)  # the fingers meet it at the second large step
    grip = [s.sent.target7["right"][6] for s in steps]
    assert grip[5] == pytest.approx(0.061)
    assert grip[6:] == pytest.approx([0.0602, 0.0594, 0.0586])  # measured 0.066, commanded 0.061: touching
    assert result.deadband_steps == 3


def reach_and_close(subtask: str, state7: np.ndarray, step: int) -> np.ndarray:
    """A policy that, like a net that learnt approach and closing as one motion, keeps moving down 5 mm a
    step while it closes the acting gripper 10 mm a step."""
    return np.array([0.0, 0.0, -0.005, 0.0, 0.0, 0.0, -0.01])


@pytest.mark.parametrize("grip_hold", [("GraspBottle", "GraspCap"), ()])
def test_a_policy_closing_on_the_bottle_while_moving_grips_it_without_pushing(grip_hold) -> None:
    robot = KinematicRobot(object_width_m={"right": 0.068, "left": 0.0})
    rule = TransitionRule(grip_hold=grip_hold)
    steps = []
    with robot:
        robot.begin_episode(0)
        result = PolicyRuntime(robot, scripted_policy(reach_and_close), rule=rule, max_steps=6).run_episode(
            on_step=steps.append
        )
    z = [s.sent.target7["right"][2] for s in steps if s.subtask == "GraspBottle"]
    grip = [s.sent.target7["right"][6] for s in steps if s.subtask == "GraspBottle"]
    touching = [
        s.observation.gripper_gap_m["right"] - s.observation.state7["right"][6] >= RULE.squeeze_m
        for s in steps
        if s.subtask == "GraspBottle"
    ]
    assert any(touching) and not all(touching)  # it closed in the air first, then on the bottle
    first = touching.index(True)
    assert first >= 2 and all(b < a for a, b in itertools.pairwise(z[:first]))  # it moves in the air
    assert all(b < a for a, b in itertools.pairwise(grip))  # the gripper follows the policy
    if grip_hold:
        assert np.allclose(z[first:], z[first - 1], atol=1e-6)  # held where it was when they touched
        assert result.grip_held_steps == len(z) - first
    else:
        assert z[-1] < z[first] - 0.004 and result.grip_held_steps == 0  # pushing on


def test_nan_actions_hold_and_are_counted() -> None:
    robot = KinematicRobot()
    policy = scripted_policy(lambda *_: np.full(7, np.nan))
    with robot:
        runtime = PolicyRuntime(
            robot, policy, rule=TransitionRule(budget_s=dict.fromkeys(RULE.budget_s, 0.5))
        )
        result = runtime.run_episode()
    assert result.outcome == "timeout" and result.holds == {"invalid_action": 5}
    assert robot.interventions["invalid_action"] == 5


def test_stale_observations_hold_without_running_the_policy() -> None:
    robot = KinematicRobot()
    policy = scripted_policy(lambda *_: np.zeros(7))
    with robot:
        robot.stale_by_ns = int(0.5e9)
        runtime = PolicyRuntime(robot, policy, max_steps=3)
        result = runtime.run_episode()
    assert result.outcome == "max_steps" and result.holds == {"stale_observation": 3}
    assert policy.policy.calls == []


def test_a_stalled_policy_holds_position() -> None:
    robot = KinematicRobot()

    def slow() -> None:
        robot.clock_ns += int(0.35e9)  # inference outlasts two control periods

    policy = scripted_policy(lambda *_: np.array([0, 0, 0.01, 0, 0, 0, 0]), on_act=slow)
    with robot:
        runtime = PolicyRuntime(robot, policy, max_steps=2)
        result = runtime.run_episode()
    assert result.holds == {"stalled_policy": 2}
    assert robot.interventions["stalled_policy"] == 2


def test_a_protective_stop_ends_the_episode_holding() -> None:
    robot = KinematicRobot()
    policy = scripted_policy(lambda *_: np.zeros(7))
    with robot:
        robot.protective = True
        runtime = PolicyRuntime(robot, policy)
        result = runtime.run_episode()
    assert result.outcome == "protective_stop" and runtime.mode == "protective_stop"
    assert robot.interventions["protective_stop"] == 1 and policy.policy.calls == []


def test_the_real_inference_chain_runs_on_the_twin(loaded_smoke) -> None:
    """The smoke version's networks through trainer.policy.Policy: routes per subtask, gaze reported."""
    from services.robot.twin import TwinRobot

    steps = []
    rule = TransitionRule(budget_s={"GraspBottle": 0.3, "GraspCap": 0.3, "Rotate": 0.3})
    with TwinRobot("A") as robot:
        robot.begin_episode(5)
        result = PolicyRuntime(robot, loaded_smoke, rule=rule).run_episode(on_step=steps.append)
    assert result.outcome == "timeout" and result.steps == 3
    assert {s.route for s in steps} == {"global"}
    assert all(s.gaze is not None and s.gaze.shape == (2, 2) for s in steps)
    assert all(s.action7 is not None and np.all(np.isfinite(s.action7)) for s in steps)
    assert min(result.inference_ms) > 0


@pytest.mark.parametrize(
    ("ablation", "routes"),
    [
        ("no-force", {"GraspBottle": {"global"}, "Rotate": {"global"}}),
        ("no-da", {"GraspCap": {"global"}}),
        ("no-gaze", {"GraspBottle": {"no_gaze"}, "GraspCap": {"no_gaze"}, "Rotate": {"no_gaze"}}),
    ],
)
def test_every_ablation_runs_its_own_route(tmp_path, ablation: str, routes: dict) -> None:
    from services.robot.runtime import LoadedPolicy
    from tests.robot.conftest import smoke_version
    from trainer.registry import signing, store

    home = tmp_path / "home"
    mv = store.load_version(smoke_version(home, ablation=ablation), signing.trusted_keys(home / "keys"))
    loaded = LoadedPolicy.from_model_version(mv)
    assert loaded.ablation == ablation
    robot = KinematicRobot()
    with robot:
        from services.robot.runtime import WrenchInput, view_tensor

        wrench_input = WrenchInput.for_policy(loaded, robot.observation_spec, 0.1)
        for subtask, expected in routes.items():
            obs = robot.observe()
            views = view_tensor(obs, loaded.view_size_for(subtask))
            arm = loaded.arms[subtask]
            action = loaded.policy.act(subtask, views, obs.state7[arm], wrench_input(obs.wrench))
            assert action.route in expected and action.action7.shape == (7,)


def test_a_version_that_needs_more_f_t_rows_than_the_robot_keeps_cannot_make_a_runtime() -> None:
    """Refused where the runtime is made (an episode start), before the robot is told to begin one."""
    from dataclasses import replace

    from services.common.errors import ConfigError

    robot = KinematicRobot()
    greedy = replace(
        scripted_policy(lambda *_: np.zeros(7)), wrench_window=robot.observation_spec.wrench_window + 1
    )
    with pytest.raises(ConfigError, match="F/T samples per step"):
        PolicyRuntime(robot, greedy)
    PolicyRuntime(robot, scripted_policy(lambda *_: np.zeros(7)))  # 8 rows: fine


def test_a_silent_f_t_sensor_holds_the_subtasks_whose_networks_read_it(loaded_smoke) -> None:
    from dataclasses import replace

    assert loaded_smoke.wrench_subtasks == ("Rotate",)  # from the version's routing: the force net
    robot = KinematicRobot()
    reads = replace(scripted_policy(lambda *_: np.zeros(7)), wrench_subtasks=("GraspBottle",))
    blind = scripted_policy(lambda *_: np.zeros(7))  # GraspBottle's networks read no F/T
    with robot:
        robot.wrench_stale_by_ns = int(0.5e9)  # views and joints fresh
        held = PolicyRuntime(robot, reads, max_steps=3).run_episode()
        ran = PolicyRuntime(robot, blind, max_steps=3).run_episode()
    assert held.holds == {"stale_wrench": 3} and reads.policy.calls == []
    assert robot.interventions["stale_wrench"] == 3
    assert ran.holds == {} and blind.policy.calls == ["GraspBottle"] * 3


class _CountingWrenchRobot(KinematicRobot):
    """Every F/T row of step k reads k; step `stale_step`'s joints and views are stale (a hold)."""

    stale_step = 1

    def _read(self):
        obs = super()._read()
        k = len(self.sent)
        obs.wrench = np.full((64, 12), float(k))
        if k == self.stale_step:
            obs.stamp_ns = obs.views_stamp_ns = self.clock_ns - int(0.5e9)
        return obs


def test_a_hold_still_adds_its_control_period_to_the_f_t_history() -> None:
    """Training has a history row for every control period (trainer.dataset.steps), holds or not."""
    from dataclasses import replace

    robot = _CountingWrenchRobot()
    policy = replace(scripted_policy(lambda *_: np.zeros(7)), wrench_history=2)
    seen = []
    act = policy.policy.act
    policy.policy.act = lambda s, v, st, wrench=None: seen.append(wrench) or act(s, v, st, wrench)
    with robot:
        result = PolicyRuntime(robot, policy, max_steps=3).run_episode()
    assert result.holds == {"stale_observation": 1} and len(seen) == 2
    assert seen[0][:2, 0].tolist() == [0.0, 0.0]  # padded with the first period
    assert seen[1][:2, 0].tolist() == [1.0, 2.0]  # the held step's period, then this one


def test_a_period_without_f_t_samples_takes_the_latest_sample_as_training_does() -> None:
    """trainer.dataset.steps.period_means: a period with no sample takes the latest one before its end."""
    from services.robot.runtime import WrenchInput
    from trainer.dataset.steps import period_means

    t_ns = np.arange(1, 501) * 2_000_000  # 500 Hz for 1 s, then the sensor goes silent
    samples = np.random.default_rng(0).normal(size=(len(t_ns), 12))
    rows = WrenchInput(window=4, history=3, period_rows=50)
    for t in range(700, 1400, 100):  # the runtime's steps every 100 ms, ms
        newest = int(np.searchsorted(t_ns, t * 1_000_000, side="right"))
        got = rows(samples[newest - 64 : newest], int(t_ns[newest - 1]))
    ends = 1_300_000_000 - 100_000_000 * np.arange(2, -1, -1)
    expected = period_means(t_ns, samples, ends[None], 100_000_000)[0]
    assert np.allclose(got[:3], expected) and np.allclose(got[:3], samples[-1])
