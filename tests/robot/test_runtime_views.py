"""The views the runtime hands a version's networks: each subtask's at its own size, with the arms
painted out where the version's arm mask says, a bad mask refused (services.robot.runtime)."""

from __future__ import annotations

import pytest
import torch

from services.robot.runtime import PolicyRuntime
from services.robot.transitions import TransitionRule


def test_the_runtime_renders_each_subtask_at_its_own_view_size(home, monkeypatch) -> None:
    """A version whose GraspCap cuts its foveae from a sharper view (Profile.subtask_views) gets the twin's
    views at 64² for GraspCap and at the version's 32² for the others, through the same decoder."""
    from services.robot import runtime as runtime_mod
    from services.robot.runtime import LoadedPolicy, view_tensor
    from services.robot.transitions import SubtaskTracker
    from services.robot.twin import TwinRobot
    from tests.robot.conftest import smoke_version
    from trainer.profiles import get_profile
    from trainer.registry import signing, store

    path = smoke_version(home, profile=get_profile("smoke", subtask_views=(("GraspCap", 64, 32),)))
    loaded = LoadedPolicy.from_model_version(store.load_version(path, signing.trusted_keys(home / "keys")))
    assert [loaded.view_size_for(s) for s in ("GraspBottle", "GraspCap", "Rotate")] == [32, 64, 32]
    seen = []
    act = loaded.policy.act
    loaded.policy.act = lambda subtask, views, *a: seen.append(views.clone()) or act(subtask, views, *a)

    class OneStepEach(SubtaskTracker):  # untrained nets grasp nothing: every subtask gets one step
        def update(self, state7, gap_m):
            self.steps += 1
            return self._advance("grasped" if self.subtask != "Rotate" else "rotated")

    monkeypatch.setattr(runtime_mod, "SubtaskTracker", OneStepEach)
    steps = []
    with TwinRobot("A") as robot:
        robot.begin_episode(5)
        PolicyRuntime(robot, loaded).run_episode(on_step=steps.append)
    assert [s.subtask for s in steps] == ["GraspBottle", "GraspCap", "Rotate"]
    for views, step in zip(seen, steps, strict=True):
        size = 64 if step.subtask == "GraspCap" else 32
        assert tuple(views.shape) == (2, 3, size, size)
        assert torch.equal(views, view_tensor(step.observation, size))


def test_a_masked_version_sees_the_twin_with_its_arms_painted_out(home) -> None:
    """The version's arm mask (trainer.dataset.arm_mask) travels in its config; the runtime paints the
    views of the subtasks it names at the observed joint angles, as the training data was painted."""
    from services.robot.runtime import LoadedPolicy, view_tensor
    from services.robot.twin import TwinRobot
    from tests.robot.conftest import smoke_version
    from trainer.dataset.arm_mask import ArmMask
    from trainer.profiles import get_profile
    from trainer.registry import signing, store

    mask = ArmMask(subtasks=("GraspBottle",))  # the first subtask, so that untrained networks get there
    path = smoke_version(home, profile=get_profile("smoke", arm_mask=mask))
    loaded = LoadedPolicy.from_model_version(store.load_version(path, signing.trusted_keys(home / "keys")))
    assert loaded.arm_mask == mask
    assert loaded.mask_for("GraspBottle") == mask and loaded.mask_for("GraspCap") is None
    seen = []
    act = loaded.policy.act
    loaded.policy.act = lambda subtask, views, *a: seen.append(views.clone()) or act(subtask, views, *a)
    steps = []
    rule = TransitionRule(budget_s={"GraspBottle": 0.3, "GraspCap": 0.3, "Rotate": 0.3})
    with TwinRobot("A") as robot:
        robot.begin_episode(5)
        PolicyRuntime(robot, loaded, rule=rule).run_episode(on_step=steps.append)
    assert len(seen) == len(steps) == 3
    for views, step in zip(seen, steps, strict=True):
        obs = step.observation
        assert torch.equal(views, view_tensor(obs, loaded.view_size, arm_mask=mask))
        plain = view_tensor(obs, loaded.view_size)
        painted = (views != plain).any(dim=1)  # (E, S, S)
        assert painted.any()  # the arms are in view at the start
        assert torch.allclose(views.permute(0, 2, 3, 1)[painted], torch.tensor(mask.grey / 255.0))


@pytest.mark.parametrize("bad", [{"margin_m": -0.1}, {"grey": 300}, {"subtasks": 5}, "all"])
def test_a_version_with_a_bad_arm_mask_is_refused_as_a_config_error(bad) -> None:
    from types import SimpleNamespace

    from services.common.errors import ConfigError
    from services.robot.runtime import _arm_mask

    with pytest.raises(ConfigError, match="bad arm_mask"):
        _arm_mask(SimpleNamespace(path="v0009"), {"arm_mask": bad})
    assert _arm_mask(SimpleNamespace(path="v0009"), {}).enabled is False  # versions before the mask
