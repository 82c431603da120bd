"""From per-subtask step datasets to a published policy version: the glue `m2r train` and the retraining
service call. It picks the networks (trainer.policy_spec), trains each with the model-agnostic loop, and
writes one signed version holding all of them.

    trained = train_policy({"GraspBottle": SubtaskData(train, val), ...}, get_profile("cpu"))
    path = publish_policy(trained, home, "bottle-cap", normalization=norm, provenance=prov)

A subtask's datasets hold every step of that subtask in the batch contract (trainer.batch); in dual action
the global and local nets see only their phase's steps. A subtask the profile trains as an ensemble
(Profile.ensemble) has every network trained once per member, on the same data from its own seed. A
dataset may expose `phase` (an (N,) tensor) so that selection does not have to read every step.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import Dataset, Subset

from services.common.errors import ConfigError
from trainer import batch as K
from trainer.loop import LoopConfig, TrainResult, seed_everything, train
from trainer.policy import policy_config
from trainer.policy_spec import STATE_READERS, SubtaskSpec, subtask_spec
from trainer.profiles import Profile
from trainer.registry import signing, store

log = logging.getLogger("m2r.trainer.pipeline")

MEMBER_SEED_STRIDE = 1000  # an ensemble's member m trains at seed + m · stride (Profile.ensemble)


@dataclass
class SubtaskData:
    train: Dataset
    val: Dataset | None = None
    # the training steps as the networks that read the state see them (trainer.policy_spec.STATE_READERS):
    # state noise with corrective targets (trainer.dataset.augment); None: `train`
    state_train: Dataset | None = None
    # the training steps as the gaze MDN sees them: augmented global views (augment.GazeViews); None: `train`
    gaze_train: Dataset | None = None


@dataclass
class TrainedPolicy:
    profile: Profile
    specs: list[SubtaskSpec]
    networks: dict[str, nn.Module]  # "<subtask>.<role>[.<member>]" → the network, its best epoch's weights
    results: dict[str, TrainResult] = field(repr=False)
    metrics: dict[str, float]  # "<subtask>.<role>/val_loss", "<subtask>.<role>/val_<metric>", ...


def loop_config(
    profile: Profile, name: str, *, seed: int = 0, epochs: int | None = None, progress: bool = True
):
    return LoopConfig(
        epochs=profile.epochs if epochs is None else epochs,
        lr=profile.lr,
        weight_decay=profile.weight_decay,
        batch_size=profile.batch_size,
        seed=seed,
        progress=progress,
        name=name,
    )


def select_steps(data: Dataset | None, subset: str) -> Dataset | None:
    """The steps of one phase ("global" = phase 0, "local" = phase 1), or all of them."""
    if data is None or subset == "all":
        return data
    phase = getattr(data, "phase", None)
    if phase is None:
        phase = torch.stack([torch.as_tensor(data[i][K.PHASE]) for i in range(len(data))])
    want = 1.0 if subset == "local" else 0.0
    return Subset(data, torch.nonzero(torch.as_tensor(phase) == want).flatten().tolist())


def train_policy(
    data: Mapping[str, SubtaskData],
    profile: Profile,
    *,
    ablation: str = "none",
    seed: int = 0,
    epochs: int | None = None,
    checkpoint_root: Path | None = None,
    init_from: Mapping[str, Mapping[str, torch.Tensor]] | None = None,
    progress: bool = True,
) -> TrainedPolicy:
    """Train every network of every subtask in `data`. `init_from` maps network names to weights to start
    from (fine-tuning a parent version); `checkpoint_root`/<network> makes every network resumable."""
    specs = [subtask_spec(s, ablation) for s in data]
    networks: dict[str, nn.Module] = {}
    results: dict[str, TrainResult] = {}
    metrics: dict[str, float] = {}
    for spec in specs:
        for member, role in itertools.product(range(profile.members(spec.subtask)), spec.roles):
            name = spec.network_name(role, member)
            member_seed = seed + MEMBER_SEED_STRIDE * member  # member 0 trains as a plain run would
            steps = spec.training_steps(role)
            source = data[spec.subtask]
            base = source.train
            if role in STATE_READERS and source.state_train is not None:
                base = source.state_train
            elif role == "gaze" and source.gaze_train is not None:
                base = source.gaze_train
            train_set = select_steps(base, steps)
            val_set = select_steps(data[spec.subtask].val, steps)
            if train_set is None or len(train_set) == 0:
                raise ConfigError(f"{name}: no {steps} steps to train on")
            if val_set is not None and len(val_set) == 0:
                val_set = None
            seed_everything(member_seed)
            net = spec.build(profile)[role]
            if init_from and name in init_from:
                net.load_state_dict(init_from[name], strict=True)
            ckpt = checkpoint_root / name if checkpoint_root is not None else None
            cfg = loop_config(profile, name, seed=member_seed, epochs=epochs, progress=progress)
            result = train(net, train_set, val_set, cfg, checkpoint_dir=ckpt, model_args=_record(net))
            net.load_state_dict(result.best_state)
            networks[name], results[name] = net, result
            best = result.history[result.best_epoch - 1] if result.history else {}
            prefix = "val/" if "val/loss" in best else "train/"
            for key, value in best.items():
                if key.startswith(prefix):
                    metrics[f"{name}/{prefix[:-1]}_{key[len(prefix) :]}"] = float(value)
            metrics[f"{name}/best_epoch"] = float(result.best_epoch)
            log.info("%s: best epoch %d, loss %.5g", name, result.best_epoch, result.best_loss)
    return TrainedPolicy(profile, specs, networks, results, metrics)


def publish_policy(
    trained: TrainedPolicy,
    home: Path,
    policy: str,
    *,
    normalization: Mapping,
    provenance: store.Provenance,
    dataset: Mapping | None = None,
) -> Path:
    """Write the trained networks as a new signed version under home/models (key under home/keys).
    `dataset` (how the data were cut: rate, labels, the split's episodes) goes into config.json."""
    extra = policy_config(trained.specs, trained.profile)
    if dataset is not None:
        extra["dataset"] = dict(dataset)
    return store.write_version(
        store.models_root(home),
        policy,
        trained.networks,
        signer=signing.load_or_create_signer(Path(home) / "keys"),
        normalization=normalization,
        metrics=trained.metrics,
        provenance=provenance,
        extra_config=extra,
    )


def _record(net: nn.Module) -> dict:
    from trainer.networks import network_record

    return network_record(net)
