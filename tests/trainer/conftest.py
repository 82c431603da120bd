"""Fixtures for the trainer's tests: one torch thread (the machine is shared), small signed versions."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from trainer.normalization import Normalization
from trainer.policy import policy_config
from trainer.policy_spec import policy_specs
from trainer.profiles import get_profile
from trainer.registry import signing, store

torch.set_num_threads(1)

POLICY = "bottle-cap"


def normalization() -> Normalization:
    return Normalization.fit(
        {"state": torch.randn(64, 10), "action": torch.randn(64, 7) * 0.01, "wrench": torch.randn(64, 12) * 5}
    )


def make_version(home: Path, *, subtasks=("GraspBottle",), ablation: str = "none", parent: str = "") -> Path:
    """A signed smoke-profile version of freshly initialised networks under home/models."""
    torch.manual_seed(0)
    profile = get_profile("smoke")
    specs = policy_specs(ablation, tuple(subtasks))
    networks = {}
    for spec in specs:
        for role, net in spec.build(profile).items():
            networks[spec.network_name(role)] = net
    return store.write_version(
        store.models_root(home),
        POLICY,
        networks,
        signer=signing.load_or_create_signer(home / "keys"),
        normalization=normalization().to_dict(),
        metrics={f"{n}/val_loss": 0.5 for n in networks},
        provenance=store.Provenance(
            shards=[store.ShardRef("ep-0001", "station-a", "ab" * 32)],
            calibration_version="calib-1",
            parent_version=parent,
            profile=profile.name,
        ),
        extra_config=policy_config(specs, profile),
    )


@pytest.fixture
def version_factory(tmp_path: Path) -> Callable[..., Path]:
    home = tmp_path / "home"

    def make(**kwargs) -> Path:
        return make_version(home, **kwargs)

    return make


@pytest.fixture
def home(tmp_path: Path) -> Path:
    return tmp_path / "home"
