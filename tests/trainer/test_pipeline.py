"""Per-subtask datasets → every network trained → one signed version → a Policy that acts."""

from __future__ import annotations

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
