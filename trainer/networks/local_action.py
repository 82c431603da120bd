"""The local-action network (paper, Sec. "Dual-action"; Fig. 5b): the slow, precise action once the hand is
inside the fovea. Fovea only, no robot state, so the master's kinematic gap cannot reach it.
One conv (3×3, 32 ch) + ReLU → 9 residual blocks (He et al. 2016) with a max-pool (stride 2) after every
second block → flatten → MLP of 200-node FCs → Δ of the 7-D state. ℓ2 loss (with `action_components` > 0,
ours: a mixture over the action, trainer.networks.action_mixture).

    local_action(fovea (B, E, 3, F, F)) → action (B, 7);  body = [R R P R R P R R P R R P R]
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from services.common.errors import ConfigError
from trainer import batch as K
from trainer.networks import action_mixture
from trainer.networks.layers import mlp, stack_eyes


@dataclass
class LocalActionConfig:
    fovea_size: int = 128
    eyes: int = 2
    channels: int = 32  # of the stem conv and every residual block
    kernel_size: int = 3
    residual_blocks: int = 9
    pool_every: int = 2  # a max-pool (2×2, stride 2) after every this many residual blocks
    mlp_hidden: int = 200
    mlp_layers: int = 2  # hidden FC layers
    action_dim: int = K.ACTION_DIM
    action_components: int = 0  # ours: > 0 → a mixture over the action

    @property
    def pools(self) -> int:
        return self.residual_blocks // self.pool_every

    def __post_init__(self) -> None:
        if self.residual_blocks < 1 or self.pool_every < 1:
            raise ConfigError(f"bad local-action config: {self}")
        if self.fovea_size % (2**self.pools):
            raise ConfigError(f"fovea size {self.fovea_size} is not divisible by 2^{self.pools} (the pools)")
        action_mixture.check(self.action_components, "local-action net")


class ResidualBlock(nn.Module):
    """conv → ReLU → conv, plus the input, → ReLU. (B, C, H, W) → (B, C, H, W)."""

    def __init__(self, channels: int, kernel_size: int) -> None:
        super().__init__()
        pad = kernel_size // 2
        self.conv1 = nn.Conv2d(channels, channels, kernel_size, padding=pad)
        self.conv2 = nn.Conv2d(channels, channels, kernel_size, padding=pad)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


class LocalAction(nn.Module):
    kind = "local_action"
    reads = (K.FOVEA, K.ACTION)  # the batch keys its loss uses

    def __init__(self, config: LocalActionConfig) -> None:
        super().__init__()
        self.config = config
        c, k = config.channels, config.kernel_size
        self.stem = nn.Sequential(nn.Conv2d(3 * config.eyes, c, k, padding=k // 2), nn.ReLU())
        body: list[nn.Module] = []
        for i in range(config.residual_blocks):
            body.append(ResidualBlock(c, k))
            if (i + 1) % config.pool_every == 0:
                body.append(nn.MaxPool2d(2, 2))
        self.body = nn.Sequential(*body)
        side = config.fovea_size // 2**config.pools
        out_dim = action_mixture.output_dim(config)
        self.head = mlp(c * side * side, config.mlp_hidden, config.mlp_layers, out_dim)

    def _head_output(self, fovea: torch.Tensor) -> torch.Tensor:
        x = self.body(self.stem(stack_eyes(fovea)))  # (B, C, F/2^pools, F/2^pools)
        return self.head(x.flatten(1))

    def forward(self, fovea: torch.Tensor) -> torch.Tensor:
        raw = self._head_output(fovea)
        return action_mixture.act(raw, self.config)  # (B, 7)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raw = self._head_output(batch[K.FOVEA])
        return action_mixture.loss(raw, batch[K.ACTION], self.config)
