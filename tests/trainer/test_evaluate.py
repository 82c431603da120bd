"""The validation scores the retraining gate compares (trainer.evaluate)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from trainer import batch as K
from trainer.evaluate import score
from trainer.networks.gaze_mdn import GazeMDN
from trainer.profiles import get_profile
from trainer.synthetic import SyntheticSteps


def test_a_gaze_mdn_is_scored_by_its_predicted_gaze_whatever_objective_it_was_trained_with() -> None:
    smoke = get_profile("smoke")
    ds = SyntheticSteps(20, global_size=smoke.global_size, fovea_size=smoke.fovea_size, seed=4)
    cfg = smoke.network_config("gaze_mdn")
    torch.manual_seed(0)
    plain = GazeMDN(dataclasses.replace(cfg, mean_weight=0.0))
    weighted = GazeMDN(dataclasses.replace(cfg, mean_weight=1000.0))
    weighted.load_state_dict(plain.state_dict())  # the same net, two training objectives

    views = torch.stack([ds[i][K.GLOBAL_VIEW] for i in range(len(ds))])
    gaze = torch.stack([ds[i][K.GAZE] for i in range(len(ds))])
    expected = (plain.predict(views) - gaze).square().sum(-1).mean().item()  # per eye, normalised units
    assert score(plain, ds, None, batch_size=7) == pytest.approx(expected, rel=1e-5)
    assert score(weighted, ds, None, batch_size=7) == pytest.approx(expected, rel=1e-5)
    batch = {K.GLOBAL_VIEW: views, K.GAZE: gaze}
    assert weighted.loss(batch)[0].item() != pytest.approx(plain.loss(batch)[0].item())  # the losses differ


def test_the_gate_leaves_out_a_subtask_whose_views_the_previous_version_took_at_other_sizes(
    recorded_home, tmp_path
) -> None:
    """A version trained before its profile gave GraspCap sharper views cannot be scored on the new
    GraspCap steps (its nets would get 32² foveae where they took 16²): its GraspCap networks are left
    out of the comparison, the other subtasks' are scored as before."""
    from tests.trainer.conftest import copy_home, make_version
    from trainer.dataset.build import build_corpus
    from trainer.evaluate import evaluate_version
    from trainer.policy_spec import policy_specs
    from trainer.registry import signing, store

    home = copy_home(recorded_home, tmp_path / "home")
    subtasks = ("GraspBottle", "GraspCap")
    path = make_version(home, subtasks=subtasks)  # the smoke profile's sizes everywhere
    version = store.load_version(path, signing.trusted_keys(home / "keys"))
    specs = policy_specs("none", subtasks)
    same = build_corpus(home, get_profile("smoke"), subtasks).subtask_data()
    assert {n.split(".")[0] for n in evaluate_version(version, specs, same)} == set(subtasks)
    sharper = get_profile("smoke", subtask_views=(("GraspCap", 64, 32),))
    scores = evaluate_version(version, specs, build_corpus(home, sharper, subtasks).subtask_data())
    assert scores and {n.split(".")[0] for n in scores} == {"GraspBottle"}
