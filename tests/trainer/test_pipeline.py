"""Per-subtask datasets → every network trained → one signed version → a Policy that acts."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from tests.trainer.conftest import POLICY, normalization
from trainer.pipeline import SubtaskData, publish_policy, select_steps, train_policy
from trainer.policy import Policy
from trainer.profiles import get_profile
from trainer.registry import signing, store
from trainer.synthetic import SyntheticSteps

SMOKE = get_profile("smoke")
SIZES = dict(global_size=SMOKE.global_size, fovea_size=SMOKE.fovea_size, window=SMOKE.wrench_rows)


def data(seed: int) -> dict[str, SubtaskData]:
    return {
        s: SubtaskData(
            SyntheticSteps(48, seed=seed + i, **SIZES), SyntheticSteps(16, seed=seed + 10 + i, **SIZES)
        )
        for i, s in enumerate(("GraspBottle", "GraspCap", "Rotate"))
    }


def test_select_steps_by_phase() -> None:
    ds = SyntheticSteps(40, seed=3, **SIZES)
    local, glob = select_steps(ds, "local"), select_steps(ds, "global")
    assert len(local) + len(glob) == 40 and len(local) > 0 and len(glob) > 0
    assert all(local[i]["phase"] == 1.0 for i in range(len(local)))
    assert select_steps(ds, "all") is ds


def test_train_publish_load_act(home: Path, tmp_path: Path) -> None:
    trained = train_policy(data(0), SMOKE, epochs=1, progress=False, checkpoint_root=tmp_path / "ckpt")
    assert set(trained.networks) == {
        "GraspBottle.gaze",
        "GraspBottle.global",
        "GraspCap.gaze",
        "GraspCap.classifier",
        "GraspCap.global",
        "GraspCap.local",
        "Rotate.gaze",
        "Rotate.force",
    }
    assert (
        "GraspCap.local/val_loss" in trained.metrics and "GraspCap.classifier/val_accuracy" in trained.metrics
    )
    assert (tmp_path / "ckpt" / "Rotate.force" / "state.json").exists()
    prov = store.Provenance(profile="smoke", calibration_version="calib-1")
    path = publish_policy(trained, home, POLICY, normalization=normalization().to_dict(), provenance=prov)
    loaded = store.load_version(path, signing.trusted_keys(home / "keys"))
    assert loaded.metrics == trained.metrics
    policy = Policy(loaded)
    out = policy.act("GraspCap", torch.rand(2, 3, 32, 32), np.zeros(7))
    assert out.route in ("global", "local") and out.action7.shape == (7,)

    # fine-tune from the published version: same names, the parent's weights as the start
    child = train_policy(
        {"GraspBottle": data(1)["GraspBottle"]}, SMOKE, epochs=1, progress=False, init_from=loaded.weights
    )
    assert set(child.networks) == {"GraspBottle.gaze", "GraspBottle.global"}
    prov = store.Provenance(profile="smoke", parent_version=loaded.version)
    child_path = publish_policy(child, home, POLICY, normalization=normalization().to_dict(), provenance=prov)
    assert child_path.name == "v0002"
    assert (
        store.load_version(child_path, signing.trusted_keys(home / "keys")).provenance.parent_version
        == "v0001"
    )


def test_an_ensemble_trains_each_member_from_its_own_seed_and_acts_on_their_mean(
    home: Path, tmp_path: Path
) -> None:
    profile = dataclasses.replace(SMOKE, ensemble=(("GraspCap", 3),))
    subtasks = {s: d for s, d in data(0).items() if s == "GraspCap"}
    trained = train_policy(subtasks, profile, epochs=1, progress=False)
    roles = ("gaze", "classifier", "global", "local")
    names = {f"GraspCap.{r}{m}" for r in roles for m in ("", ".1", ".2")}
    assert set(trained.networks) == names
    # member 0 is what a plain run trains; the others start from other seeds
    plain = train_policy(subtasks, SMOKE, epochs=1, progress=False)
    member0, member1 = trained.networks["GraspCap.local"], trained.networks["GraspCap.local.1"]
    for a, b in zip(member0.parameters(), plain.networks["GraspCap.local"].parameters(), strict=True):
        assert torch.equal(a, b)
    assert any(not torch.equal(a, c) for a, c in zip(member0.parameters(), member1.parameters(), strict=True))
    prov = store.Provenance(profile="smoke", calibration_version="calib-1")
    path = publish_policy(trained, home, POLICY, normalization=normalization().to_dict(), provenance=prov)
    policy = Policy(store.load_version(path, signing.trusted_keys(home / "keys")))
    members = policy.members("GraspCap")
    assert [m["local"] for m in members] == ["GraspCap.local", "GraspCap.local.1", "GraspCap.local.2"]
    view, state7 = torch.rand(2, 3, 32, 32), np.array([0.4, 0.2, 0.2, 3.1, 0.0, 0.0, 0.05])
    together = policy.act("GraspCap", view, state7)
    alone = []
    for m in members:  # each member on its own: a version whose GraspCap is that member only
        policy.subtasks["GraspCap"] = {**policy.subtasks["GraspCap"], "members": [m]}
        alone.append(policy.act("GraspCap", view, state7))
    assert np.allclose(together.action7, np.mean([a.action7 for a in alone], axis=0), atol=1e-6)
    assert len({a.action7.tobytes() for a in alone}) == 3  # three different members
    assert np.allclose(together.gaze, np.mean([a.gaze for a in alone], axis=0), atol=1e-6)
    assert np.isclose(together.p_local, np.mean([a.p_local for a in alone]))
