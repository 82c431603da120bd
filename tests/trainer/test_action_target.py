"""What the action nets learn (trainer.action_target): the gripper's opening or Δ, the pose's goal or Δ,
what the robot gets back, and a fine-tune across a change of target."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.trainer.conftest import make_version
from tests.trainer.test_dataset import synthetic_streams
from trainer import batch as K
from trainer.action_target import ActionTarget, goal_offsets
from trainer.dataset.augment import StateNoise
from trainer.dataset.steps import episode_steps
from trainer.dataset.torch_data import NoisyStates, StepDataset, fit_normalization
from trainer.jobs import load_parent
from trainer.normalization import Normalization
from trainer.policy import Policy
from trainer.policy_spec import policy_specs
from trainer.profiles import get_profile
from trainer.registry import signing, store

SMOKE = get_profile("smoke")
TARGETED = dataclasses.replace(SMOKE, gripper_targets=("GraspCap",))
DELTA = dataclasses.replace(SMOKE, gripper_targets=())  # the paper's


def gripping_table():
    """GraspCap steps of the synthetic episode with the gripper closing 0.3 mm per 10 ms from 80 mm."""
    ep = synthetic_streams()
    ep.state7[:, :, 6] = 0.08 - 0.0003 * np.arange(len(ep.state7))[:, None]
    return episode_steps(ep, "GraspCap", rate_hz=10.0, window=4)


def test_a_target_is_the_next_commanded_opening_and_goes_back_to_the_same_delta() -> None:
    rng = np.random.default_rng(0)
    state, delta = rng.normal(size=(5, 7)), rng.normal(size=(5, 7))
    opening = ActionTarget(gripper="target")
    target = opening.network_target(state, delta, None)
    assert np.allclose(target[:, 6], state[:, 6] + delta[:, 6]) and np.array_equal(
        target[:, :6], delta[:, :6]
    )
    assert np.allclose(opening.step(state, target), delta)
    assert np.array_equal(ActionTarget().network_target(state, delta, None), delta)  # the paper's
    with pytest.raises(ValueError, match="unknown gripper mode 'absolute'"):
        ActionTarget(gripper="absolute")
    with pytest.raises(ValueError, match="unknown pose mode 'somewhere'"):
        ActionTarget(pose="somewhere")


def test_the_nets_learn_the_opening_with_or_without_state_noise_and_holding_it_is_zero_motion() -> None:
    table = gripping_table()
    assert (table.action7[:, 6] < 0).all() and len(table) >= 5
    opening = ActionTarget(gripper="target")
    modes = {"GraspCap": opening}
    ds = StepDataset(table, fit_normalization({"GraspCap": table}, modes), 4, global_size=4, target=opening)
    raw = ds.normalization.denormalize("GraspCap/action", ds.action.double()).numpy()
    next_opening = table.state7[:, 6] + table.action7[:, 6]
    assert np.allclose(raw[:, 6], next_opening, atol=1e-6) and np.allclose(raw[:, :6], table.action7[:, :6])
    # state noise moves the state read, never the opening to command (the same next state)
    noisy = NoisyStates(ds, StateNoise(fraction=1.0, scale=3.0, gripper_scale=3.0), seed=0)
    batch = noisy.__getitems__(list(range(len(ds))))
    state = ds.normalization.denormalize("GraspCap/state", batch[K.STATE].double()).numpy()
    assert not np.allclose(state[:, 9], table.state7[:, 6], atol=1e-4)  # encode10: the gripper is last
    out = ds.normalization.denormalize("GraspCap/action", batch[K.ACTION].double()).numpy()
    assert np.allclose(out[:, 6], next_opening, atol=1e-5)
    # "no motion" holds the opening commanded now, in the same normalised units as the loss
    held = np.concatenate([np.zeros((len(ds), 6)), table.state7[:, 6:7]], axis=1)
    still = ds.normalization.normalize("GraspCap/action", torch.from_numpy(held)).float()
    assert ds.zero_motion_loss() == pytest.approx(float(((ds.action - still) ** 2).mean()), rel=1e-6)
    delta_ds = StepDataset(table, fit_normalization({"GraspCap": table}), 4, global_size=4)
    assert delta_ds.zero_motion_loss() != pytest.approx(ds.zero_motion_loss())


def test_the_robot_gets_a_delta_from_a_version_that_predicts_the_opening(tmp_path: Path) -> None:
    home = tmp_path / "home"
    mv = store.load_version(
        make_version(home, subtasks=("GraspCap", "Rotate"), profile=TARGETED),
        signing.trusted_keys(home / "keys"),
    )
    routes = {s: mv.config["subtasks"][s]["gripper"] for s in ("GraspCap", "Rotate")}
    assert routes == {"GraspCap": "target", "Rotate": "delta"}
    policy = Policy(mv)
    view, wrench = torch.rand(2, 3, 32, 32), np.zeros((SMOKE.wrench_rows, 12))
    state7 = np.array([0.4, 0.2, 0.2, 3.1, 0.0, 0.0, 0.05])
    for subtask, mode in routes.items():
        acted = policy.act(subtask, view, state7, wrench).action7
        policy.subtasks[subtask]["gripper"] = "delta"  # the same nets, their output taken as a Δ
        raw = policy.act(subtask, view, state7, wrench).action7
        policy.subtasks[subtask]["gripper"] = mode
        assert acted[6] == pytest.approx(raw[6] - state7[6] if mode == "target" else raw[6])
        assert np.array_equal(acted[:6], raw[:6])


def test_a_fine_tune_across_a_change_of_target_starts_that_subtasks_action_nets_afresh(
    tmp_path: Path,
) -> None:
    home = tmp_path / "home"
    stats = Normalization.fit(
        {f"GraspCap/{k}": torch.randn(64, d) for k, d in (("state", 10), ("action", 7), ("wrench", 12))}
    )
    make_version(home, subtasks=("GraspCap",), profile=TARGETED, stats=stats)
    specs = policy_specs("none", ("GraspCap",))
    same = load_parent(home, "bottle-cap", "latest", TARGETED, specs)
    assert not same.skipped and same.normalization.stats.keys() == stats.stats.keys()
    changed = load_parent(home, "bottle-cap", "latest", DELTA, specs)
    assert sorted(changed.skipped) == ["GraspCap.global", "GraspCap.local"]
    assert {"GraspCap.gaze", "GraspCap.classifier"} <= changed.weights.keys()
    assert set(changed.normalization.stats) == {"GraspCap/state", "GraspCap/wrench"}


GOAL = dataclasses.replace(SMOKE, pose_targets=("GraspCap",), goal_step_m=0.02)


def test_each_steps_goal_is_the_offset_to_the_subtasks_last_pose_and_the_nets_learn_it() -> None:
    """The synthetic episode's x is the time in s: GraspCap runs from 1 s to the episode's end at 2 s, so a
    step at t has its goal (1.99 - t) m ahead in x, the last joint sample at or before the end."""
    table = gripping_table()
    t = table.t_ns / 1e9
    assert np.allclose(table.goal7[:, 0], 1.99 - t) and np.allclose(table.goal7[:, 1:6], 0.0)
    assert np.allclose(table.action7[:-1, 0], 0.1)  # the Δ to the next step, 100 ms on
    goal = GOAL.action_target("GraspCap")
    ds = StepDataset(
        table, fit_normalization({"GraspCap": table}, {"GraspCap": goal}), 4, global_size=4, target=goal
    )
    raw = ds.normalization.denormalize("GraspCap/action", ds.action.double()).numpy()
    assert np.allclose(raw[:, :6], table.goal7[:, :6], atol=1e-6)
    assert np.allclose(raw[:, 6], table.action7[:, 6], atol=1e-6)  # the gripper keeps its Δ
    # state noise: the perturbed state's target points at the same goal
    noisy = NoisyStates(ds, StateNoise(fraction=1.0, scale=3.0, gripper_scale=3.0), seed=0)
    batch = noisy.__getitems__(list(range(len(ds))))
    out = ds.normalization.denormalize("GraspCap/action", batch[K.ACTION].double()).numpy()
    state = ds.normalization.denormalize("GraspCap/state", batch[K.STATE].double()).numpy()  # encode10
    assert not np.allclose(state[:, 0], table.state7[:, 0], atol=1e-4)
    assert np.allclose(state[:, 0] + out[:, 0], table.state7[:, 0] + table.goal7[:, 0], atol=1e-5)
    # "no motion" is an offset of zero: the loss of predicting it is the goals' own size
    zero = ds.normalization.normalize("GraspCap/action", torch.zeros(len(ds), 7, dtype=torch.float64)).float()
    assert ds.zero_motion_loss() == pytest.approx(float(((ds.action - zero) ** 2).mean()), rel=1e-6)


def test_the_robot_follows_a_goal_at_most_one_goal_step_at_a_time() -> None:
    target = ActionTarget(pose="goal", goal_step_m=0.01)
    state = np.zeros(7)
    far = np.array([0.03, 0.04, 0.0, 0.2, 0.0, -0.1, -0.002])  # 50 mm away
    step = target.step(state, far)
    assert np.linalg.norm(step[:3]) == pytest.approx(0.01)
    assert np.allclose(step[:6], far[:6] / 5) and step[6] == far[6]  # along it, orientation alike
    near = np.array([0.003, 0.0, -0.004, 0.01, 0.0, 0.0, 0.0])  # 5 mm: onto it
    assert np.allclose(target.step(state, near), near)
    assert np.allclose(target.step(state, np.zeros(7)), 0.0)  # at the goal: nothing, and no NaN
    assert np.allclose(goal_offsets(np.zeros((2, 7)), far), np.stack([far, far]))
    with pytest.raises(ValueError, match="goal step must be positive"):
        ActionTarget(pose="goal", goal_step_m=0.0)
    with pytest.raises(ValueError, match="goal horizon must be positive"):
        ActionTarget(pose="goal", goal_horizon_s=0.0)


def test_a_version_with_goal_targets_records_them_and_steps_at_most_its_goal_step(tmp_path: Path) -> None:
    home = tmp_path / "home"
    mv = store.load_version(
        make_version(home, subtasks=("GraspCap", "Rotate"), profile=GOAL), signing.trusted_keys(home / "keys")
    )
    assert mv.config["subtasks"]["GraspCap"]["pose"] == "goal"
    assert mv.config["subtasks"]["GraspCap"]["goal_step_m"] == 0.02
    assert mv.config["subtasks"]["Rotate"]["pose"] == "delta"
    policy = Policy(mv)
    view, state7 = torch.rand(2, 3, 32, 32), np.array([0.4, 0.2, 0.2, 3.1, 0.0, 0.0, 0.05])
    acted = policy.act("GraspCap", view, state7).action7
    policy.subtasks["GraspCap"]["pose"] = "delta"  # the same nets, their output taken as a Δ
    raw = policy.act("GraspCap", view, state7).action7
    scale = min(1.0, 0.02 / np.linalg.norm(raw[:3]))
    assert np.allclose(acted[:6], raw[:6] * scale) and acted[6] == pytest.approx(raw[6])
    assert np.linalg.norm(acted[:3]) <= 0.02 + 1e-9
    # a fine-tune from this version to the paper's Δ starts GraspCap's action nets afresh
    specs = policy_specs("none", ("GraspCap",))
    changed = load_parent(home, "bottle-cap", "latest", DELTA, specs)
    assert sorted(changed.skipped) == ["GraspCap.global", "GraspCap.local"]
    faster = load_parent(home, "bottle-cap", "latest", dataclasses.replace(GOAL, goal_step_m=0.03), specs)
    assert not faster.skipped  # the goal step is the robot's speed: nothing to learn again
    assert mv.config["subtasks"]["GraspCap"]["goal_horizon_s"] is None  # the subtask's end
    ahead = load_parent(home, "bottle-cap", "latest", dataclasses.replace(GOAL, goal_horizon_s=1.0), specs)
    assert sorted(ahead.skipped) == ["GraspCap.global", "GraspCap.local"]  # another goal: learnt afresh


def test_a_goal_horizon_takes_the_pose_that_far_ahead_and_the_subtasks_end_at_most() -> None:
    ep = synthetic_streams()
    table = episode_steps(ep, "GraspCap", rate_hz=10.0, window=4, goal_horizon_s=0.35)
    t = table.t_ns / 1e9
    ahead = np.minimum(np.floor(np.round((t + 0.35) * 100, 6)) / 100, 1.99)  # joint samples every 10 ms
    assert np.allclose(table.goal7[:, 0], ahead - t)
    assert np.allclose(table.goal7[-3:, 0], 1.99 - t[-3:])  # the span's end comes first
