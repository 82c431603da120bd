"""An action net's output as one action (the paper's ℓ2 regression) or as a Gaussian mixture over it (ours).

With `action_components` = 0 the head's output is the action and the loss its squared error. With K > 0 the
head's output (B, K·(1 + 2D)) holds each component's logit, mean and scale: p(a) = Σ_i softmax(logit)_i ·
N(a; mean_i, diag(scale_i²)) (Bishop 1994, as the gaze MDN), fitted by its negative log-likelihood, and the
net acts on the most-weighted component's mean. Why: where demonstrations make two different moves from
the same observation (at a stroke's end, turn on or let go to regrasp) a squared-error fit learns their
average, which is neither; a mixture keeps them apart and the robot takes one. Where most steps hold
still and the move that matters is rare (GraspCap's descent), the most-weighted component is "hold" and
the robot stalls (docs/evaluation.md, Training): which subtasks use it is the profile's choice.

    output_dim(cfg) → the head's width;  act(raw, cfg) → (B, D);  loss(raw, target, cfg) → (loss, parts)

`cfg` is the net's config: its `action_dim` (D) and `action_components` (K).
"""

from __future__ import annotations

from typing import Protocol

import torch
import torch.nn.functional as F
from torch import distributions as D

from services.common.errors import ConfigError
from trainer.networks.layers import most_weighted_mean

MIN_STD = 0.02  # each component's per-axis scale floor, normalised action units


class HeadConfig(Protocol):
    action_dim: int
    action_components: int


def check(components: int, where: str) -> None:
    if components < 0:
        raise ConfigError(f"{where}: action_components must be ≥ 0 (0: one action), got {components}")


def output_dim(cfg: HeadConfig) -> int:
    k, d = cfg.action_components, cfg.action_dim
    return k * (1 + 2 * d) if k else d


def mixture(raw: torch.Tensor, cfg: HeadConfig) -> D.MixtureSameFamily:
    """(B, K·(1 + 2D)) → the mixture over the action, batch shape (B,), event shape (D,)."""
    b, k, d = raw.shape[0], cfg.action_components, cfg.action_dim
    logits, means, scales = raw.split([k, k * d, k * d], dim=-1)
    scales = F.softplus(scales.reshape(b, k, d)) + MIN_STD
    normals = D.Independent(D.Normal(means.reshape(b, k, d), scales), 1)
    return D.MixtureSameFamily(D.Categorical(logits=logits), normals)


def most_weighted(p: D.MixtureSameFamily) -> torch.Tensor:
    """(B, D): each sample's most-weighted component's mean (a fast stand-in for the mode)."""
    return most_weighted_mean(p.mixture_distribution.logits, p.component_distribution.mean)


def act(raw: torch.Tensor, cfg: HeadConfig) -> torch.Tensor:
    """The action the robot takes, (B, D)."""
    return most_weighted(mixture(raw, cfg)) if cfg.action_components else raw


def loss(
    raw: torch.Tensor, target: torch.Tensor, cfg: HeadConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The ℓ2 loss, or the mixture's NLL; parts["mse"] is the acted-on action's squared error either way."""
    if not cfg.action_components:
        mse = F.mse_loss(raw, target)
        return mse, {"mse": mse.detach()}
    p = mixture(raw, cfg)
    nll = -p.log_prob(target).mean()
    return nll, {"nll": nll.detach(), "mse": F.mse_loss(most_weighted(p), target).detach()}
