"""The model-agnostic training loop: it learns, it resumes exactly, it runs under torchrun with DDP."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import safetensors.torch
import torch
from torch import nn

from services.common.errors import ConfigError
from tests.conftest import REPO, free_port
from trainer import batch as K
from trainer.loop import LoopConfig, TrainingError, seed_everything, train
from trainer.networks import build_network
from trainer.profiles import get_profile
from trainer.synthetic import SyntheticSteps

SMOKE = get_profile("smoke")
SIZES = dict(global_size=SMOKE.global_size, fovea_size=SMOKE.fovea_size, window=SMOKE.wrench_rows)


def smoke_net(kind: str = "global_action") -> nn.Module:
    seed_everything(0)
    return build_network(kind, SMOKE.network_config(kind, with_wrench=True))


def test_val_loss_falls_on_a_learnable_dataset(tmp_path: Path) -> None:
    data = SyntheticSteps(384, target="global_action", seed=1, **SIZES)
    val = SyntheticSteps(96, target="global_action", seed=2, **SIZES)
    zero_motion = val.items[K.ACTION].pow(2).mean().item()  # the loss of predicting no motion
    cfg = LoopConfig(epochs=12, lr=3e-3, batch_size=16, progress=False)
    result = train(smoke_net(), data, val, cfg, checkpoint_dir=tmp_path / "ckpt")
    val_loss = [row["val/loss"] for row in result.history]
    assert len(val_loss) == 12 and result.epochs_run == 12
    assert val_loss[-1] < 0.5 * val_loss[0], val_loss
    assert min(val_loss) < 0.5 * zero_motion, (val_loss, zero_motion)
    assert result.best_loss == min(val_loss) and result.history[result.best_epoch - 1]["val/loss"] == min(
        val_loss
    )
    row = result.history[-1]
    assert row["samples_per_s"] > 0 and row["train_samples"] == 384 and "val/mse" in row


def test_resumed_training_equals_uninterrupted_training(tmp_path: Path) -> None:
    data = SyntheticSteps(64, target="local_action", seed=1, **SIZES)
    val = SyntheticSteps(16, target="local_action", seed=2, **SIZES)
    cfg = LoopConfig(epochs=3, lr=1e-3, batch_size=16, progress=False, seed=5)
    straight = smoke_net("local_action")
    train(straight, data, val, cfg, checkpoint_dir=tmp_path / "a")

    resumed = smoke_net("local_action")
    first = train(
        resumed, data, val, LoopConfig(**{**cfg.__dict__, "epochs": 2}), checkpoint_dir=tmp_path / "b"
    )
    assert first.epochs_run == 2
    state = json.loads((tmp_path / "b" / "state.json").read_text())
    assert state["epoch"] == 2 and state["weights"] == "weights-e0002.safetensors"
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == [
        "best.safetensors",
        "optimizer-e0002.pt",
        "state.json",
        "weights-e0002.safetensors",
    ]
    fresh = smoke_net("local_action")  # a new process would start from freshly initialised weights
    second = train(fresh, data, val, cfg, checkpoint_dir=tmp_path / "b", model_args={"note": "resumed"})
    assert second.epochs_run == 1 and len(second.history) == 3
    for (name, a), b in zip(straight.state_dict().items(), fresh.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    saved = safetensors.torch.load_file(tmp_path / "b" / "weights-e0003.safetensors")
    assert all(torch.equal(saved[k], v) for k, v in fresh.state_dict().items())
    assert json.loads((tmp_path / "b" / "state.json").read_text())["model_args"] == {"note": "resumed"}
    again = train(fresh, data, val, cfg, checkpoint_dir=tmp_path / "b")  # complete: nothing to do
    assert again.epochs_run == 0 and len(again.history) == 3


def test_a_list_of_batches_is_data_too() -> None:
    ds = SyntheticSteps(48, target="classifier", seed=1, **SIZES)
    batches = [{k: v[i : i + 16] for k, v in ds.items.items()} for i in range(0, 48, 16)]
    result = train(
        smoke_net("classifier"), batches, batches[:1], LoopConfig(epochs=2, progress=False, lr=1e-3)
    )
    assert result.history[-1]["train_samples"] == 48 and "val/accuracy" in result.history[-1]


class NotAModel(nn.Module):
    pass


class Exploding(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.ones(1))

    def loss(self, batch):
        return self.w.sum() * float("nan"), {}


def test_bad_models_and_losses_are_named() -> None:
    batches = [{"x": torch.zeros(4, 1)}]
    with pytest.raises(ConfigError, match="no loss"):
        train(NotAModel(), batches, config=LoopConfig(epochs=1, progress=False))
    with pytest.raises(TrainingError, match="non-finite train loss nan at epoch 1, step 0"):
        train(Exploding(), batches, config=LoopConfig(epochs=1, progress=False))


def test_torchrun_ddp_trains_the_smoke_profile_on_two_cpu_processes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(free_port()),
        "-m",
        "trainer.synthetic",
        "--network",
        "global_action",
        "--profile",
        "smoke",
        "--samples",
        "99",
        "--out",
        str(out),
    ]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((out / "result.json").read_text())
    assert result["world_size"] == 2 and result["device"] == "cpu"
    assert result["ranks_in_sync"], "the two ranks' weights differ after DDP training"
    assert len(result["history"]) == SMOKE.epochs
    # DistributedSampler pads 99 samples to 2 × 50: both ranks trained, on disjoint halves plus one repeat
    assert all(row["train_samples"] == 100 for row in result["history"])
    state = json.loads((out / "checkpoint" / "state.json").read_text())
    assert state["world_size"] == 2 and state["epoch"] == SMOKE.epochs
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint", "result.json"]


def test_a_network_gets_float_images_of_only_the_keys_it_reads() -> None:
    from trainer.networks.local_action import LocalAction

    views = torch.randint(0, 256, (4, 2, 3, 8, 8), dtype=torch.uint8)
    batch = {K.GLOBAL_VIEW: views, K.FOVEA: views[..., :4, :4], K.ACTION: torch.randn(4, 7)}
    out = K.to_model(batch, "cpu", LocalAction.reads)
    assert set(out) == {K.FOVEA, K.ACTION}  # the global view is neither converted nor handed over
    assert out[K.FOVEA].dtype == torch.float32 and torch.equal(out[K.FOVEA] * 255, batch[K.FOVEA].float())
    assert torch.equal(out[K.ACTION], batch[K.ACTION])
    assert set(K.to_model(batch, "cpu")) == set(batch)  # no `reads`: every key
