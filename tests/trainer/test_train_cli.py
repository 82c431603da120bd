"""`m2r train` on demonstrations recorded through the real ingest: a verifiable version with the
zero-motion baseline beside every action net's loss; the same under torchrun with DDP."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from services.cli.main import main as m2r_main
from tests.conftest import REPO, free_port, m2r_command
from tests.trainer.conftest import POLICY, copy_home, episodes_of
from trainer import profiles
from trainer.dataset.build import split_episodes
from trainer.policy import Policy
from trainer.registry import signing, store


def test_m2r_train_smoke_publishes_a_verifiable_version(recorded_home: Path, tmp_path: Path) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    proc = subprocess.run(
        m2r_command("train", "--data", str(home), "--profile", "smoke", "--threads", "1", "--json"),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert (result["policy"], result["version"], result["profile"]) == (POLICY, "v0001", "smoke")
    version_dir = home / "models" / POLICY / "v0001"
    verify = subprocess.run(
        m2r_command("models", "--home", str(home), "verify", "v0001", "--json"),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert verify.returncode == 0 and json.loads(verify.stdout)["verified"], verify.stdout + verify.stderr
    loaded = store.load_version(version_dir, signing.trusted_keys(home / "keys"))
    records = episodes_of(home)
    assert {(s.episode_uid, s.sha256) for s in loaded.provenance.shards} == {
        (r.episode_uid, r.sha256) for r in records
    }
    assert loaded.provenance.profile == "smoke" and loaded.provenance.code_version
    cut = loaded.config["dataset"]  # the split travels with the version (robot-side evaluation uses it)
    assert cut["rate_hz"] == 10.0 and cut["labels"] == "auto" and cut["split_seed"] == 0
    # the uids are random per recording, so the split's size is too (hash-stable, at least one val episode)
    train_uids, val_uids = split_episodes(
        [r.episode_uid for r in records], profiles.get_profile("smoke").val_fraction, 0
    )
    assert (sorted(cut["train_episodes"]), sorted(cut["val_episodes"])) == (
        sorted(train_uids),
        sorted(val_uids),
    )
    assert val_uids and train_uids
    rows = {r["network"]: r for r in result["networks"]}
    for name in ("GraspBottle.global", "GraspCap.global", "GraspCap.local", "Rotate.force"):
        assert rows[name]["split"] == "val"
        assert rows[name]["zero_motion_loss"] > 0 and np.isfinite(rows[name]["loss"])
        assert loaded.metrics[f"{name}/val_zero_motion_loss"] == rows[name]["zero_motion_loss"]
    assert "accuracy" in rows["GraspCap.classifier"] and "nll" in rows["GraspBottle.gaze"]
    assert 0 <= rows["GraspBottle.gaze"]["err_px"] < 256 * 1.5  # px of a 256² view
    assert result["data"]["steps"]["GraspCap"]["val"] > 0
    assert not (home / "runs").exists() or not any((home / "runs").iterdir())  # checkpoints cleaned up
    # the published policy acts on the robot side with real-sized inputs
    policy = Policy(loaded)
    wrench = np.zeros((loaded.config["wrench_history"] + loaded.config["wrench_window"], 12))
    for subtask in ("GraspBottle", "GraspCap", "Rotate"):
        out = policy.act(
            subtask, torch.rand(2, 3, 32, 32), np.array([0.4, 0.2, 0.2, 3.1, 0.0, 0.0, 0.08]), wrench
        )
        assert out.action7.shape == (7,) and np.isfinite(out.action7).all()


def test_m2r_train_one_subtask_with_an_ablation_in_process(
    recorded_home: Path, tmp_path: Path, capsys
) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    args = [
        "train",
        "--data",
        str(home),
        "--profile",
        "smoke",
        "--subtask",
        "Rotate",
        "--ablation",
        "no-gaze",
    ]
    assert m2r_main([*args, "--epochs", "1", "--threads", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "published bottle-cap/v0001" in out and "Rotate.no_gaze" in out and "zero-motion" in out
    loaded = store.load_version(home / "models" / POLICY / "v0001", signing.trusted_keys(home / "keys"))
    assert loaded.network_names == ["Rotate.no_gaze"]
    assert loaded.config["subtasks"]["Rotate"]["route"] == "no_gaze"
    # fine-tuning from it: the parent is recorded, its normalisation kept
    assert m2r_main([*args, "--epochs", "1", "--threads", "1", "--no-progress", "--init-from", "latest"]) == 0
    child = store.load_version(home / "models" / POLICY / "v0002", signing.trusted_keys(home / "keys"))
    assert child.provenance.parent_version == "v0001"
    assert child.normalization == loaded.normalization


def test_torchrun_ddp_trains_the_smoke_profile_on_recorded_shards(
    recorded_home: Path, tmp_path: Path
) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2"]
    cmd += ["--master_addr", "127.0.0.1", "--master_port", str(free_port()), "-m", "trainer.train_cli"]
    cmd += ["--data", str(home), "--profile", "smoke", "--subtask", "GraspBottle", "--threads", "1", "--json"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)  # only rank 0 prints
    assert result["world_size"] == 2 and result["version"] == "v0001"
    assert store.list_versions(home / "models", POLICY) == ["v0001"]  # one version, by rank 0
    loaded = store.load_version(home / "models" / POLICY / "v0001", signing.trusted_keys(home / "keys"))
    assert set(loaded.network_names) == {"GraspBottle.gaze", "GraspBottle.global"}
    assert loaded.metrics["GraspBottle.global/val_zero_motion_loss"] > 0


def test_a_run_with_the_same_arguments_and_data_resumes_from_its_checkpoints(
    recorded_home: Path, tmp_path: Path, capsys, monkeypatch
) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    args = ["train", "--data", str(home), "--profile", "smoke", "--subtask", "GraspBottle", "--epochs", "1"]
    args += ["--threads", "1", "--no-progress", "--keep-checkpoints"]
    assert m2r_main(args) == 0
    (run,) = (home / "runs").iterdir()
    assert json.loads((run / "GraspBottle.global" / "state.json").read_text())["epoch"] == 1
    assert m2r_main(args) == 0  # finds the finished run: no epoch is trained again
    capsys.readouterr()
    trusted = signing.trusted_keys(home / "keys")
    first, second = (store.load_version(home / "models" / POLICY / v, trusted) for v in ("v0001", "v0002"))
    for name in first.network_names:
        for key, tensor in first.weights[name].items():
            assert torch.equal(tensor, second.weights[name][key])
    assert [p.name for p in (home / "runs").iterdir()] == [run.name]
    # the same arguments with a profile whose image sizes changed are another run, not a resume of this one
    # (its checkpoints would not fit the networks)
    sharper = dataclasses.replace(profiles.PROFILES["smoke"], view_size=64)
    monkeypatch.setitem(profiles.PROFILES, "smoke", sharper)
    assert m2r_main(args) == 0
    assert len(list((home / "runs").iterdir())) == 2
