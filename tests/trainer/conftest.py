"""Fixtures for the trainer's tests: one torch thread (the machine is shared), small signed versions."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from services.ingest.catalog import Catalog, EpisodeRecord
from tests.conftest import REPO, free_port, m2r_command
from trainer.normalization import Normalization
from trainer.policy import policy_config
from trainer.policy_spec import fresh_networks, policy_specs
from trainer.profiles import get_profile
from trainer.registry import signing, store

torch.set_num_threads(1)

POLICY = "bottle-cap"


def normalization() -> Normalization:
    return Normalization.fit(
        {"state": torch.randn(64, 10), "action": torch.randn(64, 7) * 0.01, "wrench": torch.randn(64, 12) * 5}
    )


def make_version(
    home: Path,
    *,
    subtasks=("GraspBottle",),
    ablation: str = "none",
    parent: str = "",
    profile=None,
    stats: Normalization | None = None,
) -> Path:
    """A signed version (smoke profile unless given) of freshly initialised networks under home/models;
    policy-wide normalisation stats of random data unless `stats` are given."""
    torch.manual_seed(0)
    profile = profile or get_profile("smoke")
    specs = policy_specs(ablation, tuple(subtasks))
    networks = fresh_networks(specs, profile)
    return store.write_version(
        store.models_root(home),
        POLICY,
        networks,
        signer=signing.load_or_create_signer(home / "keys"),
        normalization=(stats or normalization()).to_dict(),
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


# -- demonstrations recorded through the real ingest ------------------------------------------------------

RECORD_MASTERS = 2
RECORD_EPISODES_PER_MASTER = 2  # 4 episodes: enough for a 3/1 episode split, about half a minute


@pytest.fixture(scope="session")
def recorded_home(tmp_path_factory) -> Path:
    """M2R_HOME with sim demonstrations recorded by `m2r up` (router, ingest, two sim masters, pace 0).

    Session-wide and read-only for tests: copy it (`copy_home`) before writing into it."""
    home = tmp_path_factory.mktemp("recorded")
    args = ["up", "--masters", str(RECORD_MASTERS), "--episodes", str(RECORD_EPISODES_PER_MASTER)]
    args += ["--pace", "0", "--no-dashboard", "--port", str(free_port())]
    result = subprocess.run(
        m2r_command(*args),
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, "M2R_HOME": str(home)},
        timeout=400,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    with Catalog.open_readonly(home) as catalog:
        assert len(catalog.episodes(statuses=("committed",))) == RECORD_MASTERS * RECORD_EPISODES_PER_MASTER
    return home


def episodes_of(home: Path) -> list[EpisodeRecord]:
    with Catalog.open_readonly(home) as catalog:
        return catalog.episodes()


def copy_home(src: Path, dest: Path, uids: list[str] | None = None) -> Path:
    """A new M2R_HOME holding `uids` (default: all) of src's episodes: shards, decode caches, catalog."""
    dest.mkdir(parents=True, exist_ok=True)
    add_episodes(src, dest, uids)
    return dest


def add_episodes(src: Path, dest: Path, uids: list[str] | None = None) -> list[str]:
    """Commit src's episodes `uids` into dest's catalog (as the ingest would), with their shard files."""
    records = [r for r in episodes_of(src) if uids is None or r.episode_uid in uids]
    with Catalog.open(dest) as catalog:
        for r in records:
            shard = dest / r.path
            shard.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / r.path, shard)
            for cached in (src / "cache").glob(f"{r.sha256}-*.safetensors"):
                (dest / "cache").mkdir(exist_ok=True)
                shutil.copyfile(cached, dest / "cache" / cached.name)
            catalog.insert(r)
    return [r.episode_uid for r in records]
