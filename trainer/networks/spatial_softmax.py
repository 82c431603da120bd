"""SpatialSoftmax (Finn et al. 2016, "Deep spatial autoencoders"): each feature channel → the expected 2-D
position of its activation, a soft arg-max keypoint. Used by the gaze MDN and the no-gaze baseline.

Keypoints are in normalised image coordinates (trainer.batch): x, y in [-1, 1], pixel centres at
(2i + 1) / W - 1, so they do not depend on the feature map's resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from services.common.errors import ConfigError


@dataclass
class SpatialSoftmaxConfig:
    height: int = 64  # of the feature map
    width: int = 64
    initial_temperature: float = 1.0
    learnable_temperature: bool = True


@dataclass
class KeypointEncoderConfig:
    in_channels: int = 6  # 3 per eye, stereo stacked
    image_size: int = 256
    conv_channels: tuple[int, ...] = (32, 32, 64, 64, 64)  # five conv + ReLU layers (paper)
    conv_strides: tuple[int, ...] = (2, 1, 2, 1, 1)
    kernel_size: int = 3


class SpatialSoftmax(nn.Module):
    """(B, C, H, W) features → (B, C, 2) expected (x, y) per channel."""

    def __init__(self, config: SpatialSoftmaxConfig) -> None:
        super().__init__()
        if config.height < 1 or config.width < 1 or config.initial_temperature <= 0:
            raise ConfigError(f"bad SpatialSoftmax config {config}")
        self.config = config
        xs = (2 * torch.arange(config.width, dtype=torch.float32) + 1) / config.width - 1
        ys = (2 * torch.arange(config.height, dtype=torch.float32) + 1) / config.height - 1
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")  # (H, W) each
        self.register_buffer("pos_x", grid_x.reshape(-1), persistent=False)  # (H·W,)
        self.register_buffer("pos_y", grid_y.reshape(-1), persistent=False)
        log_t = torch.tensor(float(config.initial_temperature)).log()
        if config.learnable_temperature:
            self.log_temperature = nn.Parameter(log_t)
        else:
            self.register_buffer("log_temperature", log_t)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        b, c, h, w = features.shape
        if (h, w) != (self.config.height, self.config.width):
            raise ValueError(
                f"SpatialSoftmax built for {self.config.height}×{self.config.width}, got {h}×{w}"
            )
        logits = features.reshape(b, c, h * w) / self.log_temperature.exp()  # (B, C, H·W)
        attention = torch.softmax(logits, dim=-1)
        x = (attention * self.pos_x).sum(-1)  # (B, C)
        y = (attention * self.pos_y).sum(-1)
        return torch.stack([x, y], dim=-1)  # (B, C, 2)


class KeypointEncoder(nn.Module):
    """5 × (conv + ReLU) → SpatialSoftmax: (B, in_channels, S, S) → (B, 2·conv_channels[-1]) keypoints."""

    def __init__(self, config: KeypointEncoderConfig) -> None:
        super().__init__()
        if len(config.conv_channels) != len(config.conv_strides):
            raise ConfigError("conv_channels and conv_strides must have the same length")
        layers: list[nn.Module] = []
        width, side = config.in_channels, config.image_size
        k = config.kernel_size
        for c, s in zip(config.conv_channels, config.conv_strides, strict=True):
            layers += [nn.Conv2d(width, c, k, stride=s, padding=k // 2), nn.ReLU()]
            width = c
            side = (side + 2 * (k // 2) - k) // s + 1
        self.convs = nn.Sequential(*layers)
        self.softmax = SpatialSoftmax(SpatialSoftmaxConfig(height=side, width=side))
        self.out_dim = 2 * width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.softmax(self.convs(x)).flatten(1)  # (B, C, 2) → (B, 2C)
