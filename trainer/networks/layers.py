"""Building blocks shared by the networks: the MLP of 200-node FCs, the conv/ReLU/max-pool encoder, and
the pick of a mixture's most-weighted component."""

from __future__ import annotations

import torch
from torch import nn

from services.common.errors import ConfigError


def mlp(in_dim: int, hidden: int, n_hidden: int, out_dim: int) -> nn.Sequential:
    """in_dim → [FC(hidden) → ReLU] × n_hidden → FC(out_dim). (B, in_dim) → (B, out_dim)."""
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(n_hidden):
        layers += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


def most_weighted_mean(logits: torch.Tensor, means: torch.Tensor) -> torch.Tensor:
    """(B, K) mixture logits, (B, K, D) component means → (B, D): each sample's most-weighted component's
    mean (a fast stand-in for a mixture's mode; the gaze MDN and the action mixtures act on it)."""
    return means[torch.arange(means.shape[0], device=means.device), logits.argmax(-1)]


def stack_eyes(images: torch.Tensor) -> torch.Tensor:
    """(B, E, C, H, W) → (B, E·C, H, W): the stereo pair as one image with the eyes' channels side by side,
    so the first convolution already compares the two views (disparity is depth)."""
    if images.dim() != 5:
        raise ValueError(f"expected images of shape (B, E, C, H, W), got {tuple(images.shape)}")
    return images.flatten(1, 2)


class ConvPoolEncoder(nn.Module):
    """[conv k×k (same padding) → ReLU → max-pool 2×2 stride 2] per entry of `channels`, then flatten.

    (B, in_channels, S, S) → (B, out_dim) with out_dim = channels[-1] · (S / 2^len(channels))².
    The global-action net's CNN; the force net and the classifier use the same architecture.
    """

    def __init__(
        self, in_channels: int, channels: tuple[int, ...], kernel_size: int, image_size: int
    ) -> None:
        super().__init__()
        if not channels:
            raise ConfigError("a conv encoder needs at least one layer")
        if image_size % (2 ** len(channels)):
            raise ConfigError(f"image size {image_size} is not divisible by 2^{len(channels)} (the pools)")
        layers: list[nn.Module] = []
        width = in_channels
        for c in channels:
            layers += [
                nn.Conv2d(width, c, kernel_size, padding=kernel_size // 2),
                nn.ReLU(),
                nn.MaxPool2d(2, 2),
            ]
            width = c
        self.net = nn.Sequential(*layers)
        side = image_size // 2 ** len(channels)
        self.out_dim = channels[-1] * side * side

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).flatten(1)  # (B, C, s, s) → (B, C·s·s)
