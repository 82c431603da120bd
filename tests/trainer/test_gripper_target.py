"""The gripper's target (trainer.gripper_target): what the nets learn, what the robot gets back, and a
fine-tune across a change of target."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.trainer.conftest import make_version
from tests.trainer.test_dataset import synthetic_streams
from trainer import batch as K
from trainer.dataset.augment import StateNoise
from trainer.dataset.steps import episode_steps
from trainer.dataset.torch_data import NoisyStates, StepDataset, fit_normalization
from trainer.gripper_target import action_from_target, network_target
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
    target = network_target(state, delta, "target")
    assert np.allclose(target[:, 6], state[:, 6] + delta[:, 6]) and np.array_equal(
        target[:, :6], delta[:, :6]
    )
    assert np.allclose(action_from_target(state, target, "target"), delta)
    assert np.array_equal(network_target(state, delta, "delta"), delta)  # the paper's
    with pytest.raises(ValueError, match="unknown gripper mode 'absolute'"):
        network_target(state, delta, "absolute")


def test_the_nets_learn_the_opening_with_or_without_state_noise_and_holding_it_is_zero_motion() -> None:
    table = gripping_table()
    assert (table.action7[:, 6] < 0).all() and len(table) >= 5
    modes = {"GraspCap": "target"}
    ds = StepDataset(table, fit_normalization({"GraspCap": table}, modes), 4, global_size=4, gripper="target")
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
