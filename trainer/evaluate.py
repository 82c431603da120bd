"""Validation metrics beyond the loop's: the "predict zero motion" baseline, a version's networks scored
on today's validation split, and the regression gate of the retraining service.

    baseline_metrics(specs, data)                 "<net>/val_zero_motion_loss", "<net>/val_mean_action_loss"
    evaluate_version(version, specs, data)        "<net>" → val loss of a published version's networks on
                                                  these datasets, in these datasets' normalised units
    regression_gate(candidate, previous, bound)   GateResult: publish or not, and why

Action losses are ℓ2 in normalised units; a gaze MDN is scored by the squared distance of its predicted
gaze (GazeMDN.predict) to the recorded one, in normalised image units, so versions trained with and without
GazeMDNConfig.mean_weight compare on what the policy uses. To compare a version with a candidate trained
on other normalisation stats, the version sees inputs normalised with its own stats and its predictions are
mapped to raw Δ state and renormalised with the candidate's stats: both are scored on the same targets.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from trainer import batch as K
from trainer.dataset.torch_data import StepDataset, resolve_stat
from trainer.normalization import Normalization
from trainer.pipeline import SubtaskData
from trainer.policy import image_sizes
from trainer.policy_spec import SubtaskSpec

log = logging.getLogger("m2r.trainer.evaluate")

ACTION_KINDS = ("global_action", "local_action", "force_net", "no_gaze")


def role_indices(ds: StepDataset, spec: SubtaskSpec, role: str) -> torch.Tensor | None:
    """The steps of `ds` that train (and validate) `role` (dual action splits them by phase)."""
    subset = spec.training_steps(role)
    if subset == "all":
        return None
    want = 1.0 if subset == "local" else 0.0
    return torch.nonzero(ds.phase == want).flatten()


def baseline_metrics(
    specs: list[SubtaskSpec], data: Mapping[str, SubtaskData], names: Collection[str] = ()
) -> dict[str, float]:
    """Zero-motion and mean-action losses of every action network's validation steps (training steps
    when a subtask has no validation split; the key then says train_), under each ensemble member's name
    among `names` too (member 0's alone without them)."""
    out: dict[str, float] = {}
    for spec in specs:
        d = data[spec.subtask]
        ds, prefix = (d.val, "val") if d.val is not None and len(d.val) else (d.train, "train")
        for role in spec.roles:
            if spec.kind(role) not in ACTION_KINDS:
                continue
            idx = role_indices(ds, spec, role)
            if idx is not None and not len(idx):
                continue
            zero, mean = ds.zero_motion_loss(idx), ds.mean_action_loss(idx)
            for name in spec.member_names(role, names) or [spec.network_name(role)]:
                out[f"{name}/{prefix}_zero_motion_loss"] = zero
                out[f"{name}/{prefix}_mean_action_loss"] = mean
    return {k: v for k, v in out.items() if math.isfinite(v)}


def predict_action(net: nn.Module, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
    kind = net.kind
    if kind == "global_action":
        return net(batch[K.FOVEA], batch[K.STATE], batch[K.GAZE])
    if kind == "local_action":
        return net(batch[K.FOVEA])
    if kind == "force_net":
        return net(batch[K.FOVEA], batch[K.WRENCH], batch.get(K.STATE))
    if kind == "no_gaze":
        wrench = batch[K.WRENCH] if getattr(net, "transformer", None) is not None else None
        return net(batch[K.GLOBAL_VIEW], batch[K.STATE], wrench)
    raise ValueError(f"{kind} is not an action network")


@torch.no_grad()
def score(
    net: nn.Module,
    ds: StepDataset,
    indices: torch.Tensor | None,
    *,
    inputs: StepDataset | None = None,
    batch_size: int = 64,
) -> float:
    """Mean loss of `net` over the steps. For action nets with `inputs` (the same steps normalised with
    the net's own stats) the prediction is mapped into `ds`'s normalised units first."""
    net.eval()
    device = next(net.parameters()).device  # a trained net may still sit on the GPU
    src = inputs if inputs is not None else ds
    order = indices.tolist() if indices is not None else list(range(len(ds)))
    if not order:
        return float("nan")
    total, n = 0.0, 0
    for lo in range(0, len(order), batch_size):
        rows = order[lo : lo + batch_size]
        batch = K.to_model(_collate([src[i] for i in rows]), device)
        if net.kind in ACTION_KINDS:
            pred = predict_action(net, batch).cpu()
            if inputs is not None:
                pred = _renormalize(pred, inputs.normalization, ds.normalization, ds.subtask)
            target = torch.stack([ds.action[i] for i in rows])
            loss = F.mse_loss(pred, target)
        elif net.kind == "gaze_mdn":
            # the gaze the policy acts on, whatever objective the net was trained with (mean_weight)
            loss = (net.predict(batch[K.GLOBAL_VIEW]) - batch[K.GAZE]).square().sum(-1).mean()
        else:
            loss, _ = net.loss(batch)
        total += float(loss) * len(rows)
        n += len(rows)
    return total / n


def _collate(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return next(iter(DataLoader(items, batch_size=len(items))))


def _renormalize(pred: torch.Tensor, src: Normalization, dst: Normalization, subtask: str) -> torch.Tensor:
    raw = src.denormalize(resolve_stat(src, subtask, K.ACTION), pred.double())
    return dst.normalize(resolve_stat(dst, subtask, K.ACTION), raw).to(pred.dtype)


def evaluate_networks(
    networks: Mapping[str, nn.Module],
    specs: list[SubtaskSpec],
    data: Mapping[str, SubtaskData],
    *,
    normalization: Normalization | None = None,
    batch_size: int = 64,
) -> dict[str, float]:
    """name → validation loss of each network present in `networks` (a spec's "<subtask>.<role>").
    `normalization`: the networks' own stats when they differ from the datasets'."""
    out: dict[str, float] = {}
    for spec in specs:
        val = data[spec.subtask].val
        if val is None or not len(val):
            continue
        inputs = None
        if normalization is not None and normalization.to_dict() != val.normalization.to_dict():
            inputs = val.renormalized(normalization)
        for role in spec.roles:
            names = spec.member_names(role, networks)  # an ensemble's members each on their own
            if not names:
                continue
            idx = role_indices(val, spec, role)
            if idx is not None and not len(idx):
                continue
            for name in names:
                value = score(networks[name], val, idx, inputs=inputs, batch_size=batch_size)
                if math.isfinite(value):
                    out[name] = value
    return out


def evaluate_version(version, specs: list[SubtaskSpec], data: Mapping[str, SubtaskData]) -> dict[str, float]:
    """A loaded registry version (trainer.registry.store.ModelVersion) scored on `data`'s validation
    steps; networks of kinds the version lacks are skipped, and so are a subtask's networks when the
    version took that subtask's views at other sizes (its profile's sizes changed, subtask_views)."""
    other_sizes = {
        s.subtask for s in specs if not _same_image(version.config, s.subtask, data[s.subtask].val)
    }
    for subtask in sorted(other_sizes):
        log.info("%s: version %s took its views at other sizes; its networks are not compared", subtask,
                 version.version)  # fmt: skip
    names = [n for n in version.network_names if n.split(".", 1)[0] not in other_sizes]
    networks = {name: version.build(name) for name in names}
    return evaluate_networks(
        networks, specs, data, normalization=Normalization.from_dict(version.normalization)
    )


def _same_image(config: Mapping, subtask: str, val: StepDataset | None) -> bool:
    """Whether a version's `subtask` networks took views and foveae of the sizes `val` holds."""
    if val is None:
        return True
    return image_sizes(config, subtask) == (int(val.views.shape[-1]), int(val.fovea_size))


@dataclass
class GateResult:
    publish: bool
    reason: str
    regressions: dict[str, float] = field(default_factory=dict)  # name → relative change (+ = worse)


def relative_change(candidate: float, previous: float) -> float:
    """(candidate - previous) / |previous|: +0.1 is 10 % worse (also for a negative NLL)."""
    return (candidate - previous) / max(abs(previous), 1e-9)


def regression_gate(
    candidate: Mapping[str, float], previous: Mapping[str, float], max_regression: float
) -> GateResult:
    """Publish unless some network's validation loss is worse than the previous version's (scored on
    the same steps) by more than `max_regression` (relative)."""
    shared = sorted(candidate.keys() & previous.keys())
    if not shared:
        return GateResult(True, "no previous version's networks to compare with")
    changes = {name: relative_change(candidate[name], previous[name]) for name in shared}
    worse = {name: c for name, c in changes.items() if c > max_regression}
    if worse:
        detail = ", ".join(
            f"{n} {previous[n]:.4g} → {candidate[n]:.4g} ({c:+.1%})" for n, c in sorted(worse.items())
        )
        return GateResult(False, f"validation loss regressed past {max_regression:.1%}: {detail}", changes)
    return GateResult(
        True, f"no network regressed past {max_regression:.1%} ({len(shared)} compared)", changes
    )
