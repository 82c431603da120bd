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
