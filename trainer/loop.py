"""The training loop. It knows nothing about any network: a model is any nn.Module with

    model.loss(batch) -> (loss: scalar Tensor, metrics: dict[str, Tensor | float])

and data are either a map-style torch Dataset of per-sample dicts (batched here, sharded over ranks with a
DistributedSampler) or a list of ready batches (shuffled per epoch, rank-strided). One call trains one
model: RAdam(lr, weight_decay), a tqdm bar with the running loss and samples/s, validation every epoch,
a checkpoint every epoch that a later call resumes from, seeded.

Under `torchrun --nproc_per_node N` (WORLD_SIZE > 1) the model is wrapped in DistributedDataParallel
(gloo on CPU, nccl on GPU); metrics are summed over ranks and only rank 0 writes or prints.

Checkpoint directory (written by rank 0 of this process tree only; each file replaced atomically):
    state.json                 epoch done, history, best epoch, the loop config and the model's args
    weights-eNNNN.safetensors  the model's weights after epoch NNNN
    optimizer-eNNNN.pt         the optimiser's state (torch.save: written and read only here, loaded with
                               weights_only=True; never an artifact, never received from elsewhere)
    best.safetensors           the weights of the best epoch (lowest val loss; train loss without val)
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import safetensors.torch
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler, IterableDataset, default_collate
from tqdm import tqdm

from services.common.errors import ConfigError, M2RError
from trainer import batch as K
from trainer import dist
from trainer.fsutil import atomic_write_bytes

log = logging.getLogger("m2r.trainer.loop")

CHECKPOINT_FORMAT = "m2r.train-checkpoint/1"
Batch = Mapping[str, Any]


class TrainingError(M2RError):
    """Training cannot go on: a non-finite loss, a checkpoint that does not fit the model, bad data."""


@dataclass
class LoopConfig:
    epochs: int = 300
    lr: float = 3e-5
    weight_decay: float = 0.01
    decoupled_weight_decay: bool = False  # torch's RAdam default: L2 added to the gradient
    betas: tuple[float, float] = (0.9, 0.999)
    batch_size: int = 64  # per process, for map-style datasets
    grad_clip_norm: float = 0.0  # 0: no clipping
    seed: int = 0
    num_workers: int = 0
    progress: bool = True  # the tqdm bar (rank 0 only)
    name: str = "model"  # shown on the bar and in logs


@dataclass
class TrainResult:
    history: list[dict[str, float]]  # one row per epoch: epoch, train/<metric>, val/<metric>, samples_per_s
    best_epoch: int  # 1-based
    best_loss: float
    best_state: dict[str, torch.Tensor] = field(repr=False)  # the best epoch's weights, on the CPU
    epochs_run: int  # by this call (0 when the checkpoint was already complete)
    checkpoint_dir: Path | None = None


class _LossModule(nn.Module):
    """Routes DDP's forward to model.loss, so gradient sync hooks fire on the loss computation."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: Batch):
        return self.model.loss(batch)


def seed_everything(seed: int) -> None:
    """Seed torch's CPU and CUDA generators (call before building the model, so every run starts alike)."""
    torch.manual_seed(seed)


def train(
    model: nn.Module,
    train_data: Dataset | Sequence[Batch],
    val_data: Dataset | Sequence[Batch] | None = None,
    config: LoopConfig | None = None,
    *,
    checkpoint_dir: Path | None = None,
    resume: bool = True,
    model_args: dict[str, Any] | None = None,
) -> TrainResult:
    """Train `model` for config.epochs epochs (resuming from checkpoint_dir's state when there is one).

    The model ends with the last epoch's weights; TrainResult.best_state holds the best epoch's."""
    cfg = config or LoopConfig()
    if cfg.epochs < 0 or cfg.batch_size < 1 or cfg.lr <= 0:
        raise ConfigError(f"bad loop config: {cfg}")
    if not callable(getattr(model, "loss", None)):
        raise ConfigError(f"{type(model).__name__} has no loss(batch) method")
    env = dist.init()
    model.to(env.device)
    optimizer = torch.optim.RAdam(
        model.parameters(),
        lr=cfg.lr,
        betas=cfg.betas,
        weight_decay=cfg.weight_decay,
        decoupled_weight_decay=cfg.decoupled_weight_decay,
    )
    ckpt = _Checkpoint(Path(checkpoint_dir)) if checkpoint_dir is not None else None
    history: list[dict[str, float]] = []
    start_epoch, best_epoch, best_loss = 0, 0, math.inf
    best_state = _cpu_state(model)
    if ckpt is not None and resume and ckpt.exists():
        state = ckpt.load(model, optimizer, env.device)
        start_epoch, history = state["epoch"], state["history"]
        best_epoch, best_loss = state["best_epoch"], state["best_loss"]
        best_state = ckpt.load_best() or best_state
        if env.is_main:
            log.info("%s: resuming after epoch %d from %s", cfg.name, start_epoch, ckpt.dir)
    reads = getattr(model, "reads", None)  # the batch keys its loss uses (trainer.batch.to_model)
    runner: nn.Module = _LossModule(model)
    if env.distributed:
        runner = DistributedDataParallel(
            runner, device_ids=[env.local_rank] if env.device.type == "cuda" else None
        )

    for epoch in range(start_epoch, cfg.epochs):
        # Reseed per epoch (not once per run): a resumed run draws exactly what an uninterrupted one would.
        torch.manual_seed(cfg.seed * 1_000_003 + epoch * 7919 + env.rank)
        row: dict[str, float] = {"epoch": float(epoch + 1)}
        t0 = time.perf_counter()
        train_metrics = _run_epoch(runner, optimizer, train_data, cfg, env, epoch, train=True, reads=reads)
        elapsed = time.perf_counter() - t0
        row.update({f"train/{k}": v for k, v in train_metrics.items() if k != "samples"})
        row["train_samples"] = train_metrics["samples"]  # over all ranks (DDP pads to equal shards)
        row["samples_per_s"] = train_metrics["samples"] / max(elapsed, 1e-9)
        row["epoch_time_s"] = elapsed
        if val_data is not None:
            val_metrics = _run_epoch(model, None, val_data, cfg, env, epoch, train=False, reads=reads)
            row.update({f"val/{k}": v for k, v in val_metrics.items() if k != "samples"})
        score = row.get("val/loss", row["train/loss"])
        improved = score < best_loss
        if improved:
            best_epoch, best_loss, best_state = epoch + 1, score, _cpu_state(model)
        history.append(row)
        if env.is_main:
            log.info("%s %s", cfg.name, " ".join(f"{k}={v:.5g}" for k, v in row.items()))
            if ckpt is not None:
                ckpt.save(
                    model,
                    optimizer,
                    {
                        "epoch": epoch + 1,
                        "history": history,
                        "best_epoch": best_epoch,
                        "best_loss": best_loss,
                        "world_size": env.world_size,
                        "loop_config": dataclasses.asdict(cfg),
                        "model_args": model_args or {},
                    },
                    best_state if improved else None,
                )
        dist.barrier()
    return TrainResult(
        history=history,
        best_epoch=best_epoch,
        best_loss=best_loss,
        best_state=best_state,
        epochs_run=max(0, cfg.epochs - start_epoch),
        checkpoint_dir=ckpt.dir if ckpt else None,
    )


# -- one epoch -------------------------------------------------------------------------------------------


def _run_epoch(
    runner: nn.Module,
    optimizer: torch.optim.Optimizer | None,
    data,
    cfg: LoopConfig,
    env: dist.DistEnv,
    epoch: int,
    *,
    train: bool,
    reads: Sequence[str] | None = None,
) -> dict[str, float]:
    """Mean loss and metrics over the epoch (weighted by batch size, summed over ranks), plus 'samples'.
    `reads`: the batch keys the model uses (trainer.batch.to_model; None: all)."""
    runner.train(train)
    batches, steps = _batches(data, cfg, env, epoch, train)
    sums: dict[str, float] = {}
    samples, running = 0, 0.0
    t0 = time.perf_counter()
    desc = f"{cfg.name} {'train' if train else 'val'} {epoch + 1}/{cfg.epochs}"
    bar = tqdm(batches, total=steps, desc=desc, disable=not (cfg.progress and env.is_main), leave=False)
    with torch.set_grad_enabled(train):
        for step, batch in enumerate(bar):
            batch = K.to_model(batch, env.device, reads)
            n = _batch_size(batch)
            loss, metrics = runner(batch) if train else runner.loss(batch)
            if not torch.isfinite(loss):
                raise TrainingError(
                    f"{cfg.name}: non-finite {'train' if train else 'val'} loss {loss.item()} "
                    f"at epoch {epoch + 1}, step {step}"
                )
            if train:
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip_norm > 0:
                    nn.utils.clip_grad_norm_(runner.parameters(), cfg.grad_clip_norm)
                optimizer.step()
            value = loss.item()
            for k, v in {"loss": value, **{k: float(v) for k, v in metrics.items()}}.items():
                sums[k] = sums.get(k, 0.0) + v * n
            samples += n
            running = value if step == 0 else 0.9 * running + 0.1 * value
            rate = samples * env.world_size / max(time.perf_counter() - t0, 1e-9)
            bar.set_postfix(loss=f"{running:.4g}", samples_s=f"{rate:.0f}", refresh=False)
    bar.close()
    keys = sorted(sums)
    totals = torch.tensor([float(samples), *(sums[k] for k in keys)], dtype=torch.float64)
    if env.distributed:
        totals = dist.all_reduce_sum(totals.to(env.device)).cpu()
    total_samples = totals[0].item()
    if total_samples == 0:
        raise TrainingError(f"{cfg.name}: the {'training' if train else 'validation'} data gave no samples")
    out = {k: totals[i + 1].item() / total_samples for i, k in enumerate(keys)}
    out["samples"] = total_samples
    return out


def _batches(
    data, cfg: LoopConfig, env: dist.DistEnv, epoch: int, train: bool
) -> tuple[Iterable[Batch], int]:
    """This rank's batches for the epoch and how many there are."""
    if isinstance(data, Dataset) and not isinstance(data, IterableDataset):
        if train:
            sampler = DistributedSampler(
                data, num_replicas=env.world_size, rank=env.rank, shuffle=True, seed=cfg.seed, drop_last=False
            )  # pads to equal shards: every rank takes the same number of steps, as DDP needs
            sampler.set_epoch(epoch)
        else:
            sampler = range(env.rank, len(data), env.world_size)  # no padding: each sample counted once
        loader = DataLoader(
            data,
            batch_size=cfg.batch_size,
            sampler=sampler,
            num_workers=cfg.num_workers,
            drop_last=False,
            collate_fn=collate,
        )
        return loader, len(loader)
    if isinstance(data, Sequence):
        if train:
            g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
            order = torch.randperm(len(data), generator=g).tolist()
            per_rank = len(order) // env.world_size  # equal step counts on every rank
            idx = order[env.rank :: env.world_size][:per_rank]
        else:
            idx = list(range(env.rank, len(data), env.world_size))
        return (data[i] for i in idx), len(idx)
    if env.distributed:
        raise ConfigError("under DDP pass a map-style Dataset or a list of batches, not a one-shot iterable")
    return data, (len(data) if hasattr(data, "__len__") else None)


def collate(batch):
    """A dataset that fetches whole batches (`__getitems__` returning a dict, e.g. trainer.dataset's
    StepDataset) has collated them already; per-item datasets are collated as torch does."""
    return batch if isinstance(batch, Mapping) else default_collate(batch)


def _batch_size(batch: Batch) -> int:
    for v in batch.values():
        if isinstance(v, torch.Tensor) and v.dim() > 0:
            return int(v.shape[0])
    raise TrainingError(f"a batch has no tensor with a batch dimension (keys: {', '.join(batch)})")


def _cpu_state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu", copy=True).contiguous() for k, v in model.state_dict().items()}


# -- checkpoints ------------------------------------------------------------------------------------------


class _Checkpoint:
    def __init__(self, directory: Path) -> None:
        self.dir = directory
        self.state_path = directory / "state.json"
        self.best_path = directory / "best.safetensors"

    def exists(self) -> bool:
        return self.state_path.exists()

    def save(
        self,
        model: nn.Module,
        optimizer: torch.optim.Optimizer,
        state: dict[str, Any],
        best: dict[str, torch.Tensor] | None,
    ) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        epoch = state["epoch"]
        weights, optim = f"weights-e{epoch:04d}.safetensors", f"optimizer-e{epoch:04d}.pt"
        atomic_write_bytes(self.dir / weights, safetensors.torch.save(_cpu_state(model)))
        buf = io.BytesIO()
        torch.save(optimizer.state_dict(), buf)
        atomic_write_bytes(self.dir / optim, buf.getvalue())
        if best is not None:
            atomic_write_bytes(self.best_path, safetensors.torch.save(best))
        state = {"format": CHECKPOINT_FORMAT, **state, "weights": weights, "optimizer": optim}
        atomic_write_bytes(self.state_path, json.dumps(state, indent=1).encode())  # the commit point
        for old in [*self.dir.glob("weights-e*.safetensors"), *self.dir.glob("optimizer-e*.pt")]:
            if old.name not in (weights, optim):
                old.unlink(missing_ok=True)

    def load(
        self, model: nn.Module, optimizer: torch.optim.Optimizer, device: torch.device
    ) -> dict[str, Any]:
        state = json.loads(self.state_path.read_text())
        if state.get("format") != CHECKPOINT_FORMAT:
            raise TrainingError(
                f"{self.state_path}: format {state.get('format')!r} is not {CHECKPOINT_FORMAT!r}"
            )
        weights = safetensors.torch.load_file(self.dir / state["weights"], device=str(device))
        try:
            model.load_state_dict(weights, strict=True)
        except RuntimeError as e:
            raise TrainingError(f"{self.dir / state['weights']} does not fit the model: {e}") from None
        # Our own file, written by _Checkpoint.save; weights_only keeps even that from running code.
        optimizer.load_state_dict(
            torch.load(self.dir / state["optimizer"], map_location=device, weights_only=True)
        )
        return state

    def load_best(self) -> dict[str, torch.Tensor] | None:
        return safetensors.torch.load_file(self.best_path) if self.best_path.exists() else None
