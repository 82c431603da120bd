"""The no-gaze baseline (paper, Sec. "Test setup", after Zhang et al. 2018): the whole stereo global view
through 5 × (conv + ReLU) → SpatialSoftmax keypoints, with the 10-D state (and, for Rotate, the F/T
Transformer) → MLP of 200-node FCs → Δ of the 7-D state. No gaze, no fovea. ℓ2 loss, or a mixture over the
action where the profile gives the subtask one (trainer.networks.action_mixture), as the full model.

    no_gaze(global_view (B, E, 3, S, S), state (B, 10), wrench (B, T, 12) | None) → action (B, 7)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from trainer import batch as K
from trainer.networks import action_mixture
from trainer.networks.force_net import WrenchTransformer, WrenchTransformerConfig
from trainer.networks.layers import mlp, stack_eyes
from trainer.networks.spatial_softmax import KeypointEncoder, KeypointEncoderConfig


@dataclass
class NoGazeConfig:
    image_size: int = 256
    eyes: int = 2
    conv_channels: tuple[int, ...] = (32, 32, 64, 64, 64)
    conv_strides: tuple[int, ...] = (2, 1, 2, 1, 1)
    kernel_size: int = 3
    state_dim: int = K.STATE_DIM
    force: WrenchTransformerConfig | None = None  # set for Rotate: the F/T Transformer joins the input
    mlp_hidden: int = 200
    mlp_layers: int = 3
    action_dim: int = K.ACTION_DIM
    action_components: int = 0  # ours: > 0 → a mixture over the action (trainer.networks.action_mixture)

    def __post_init__(self) -> None:
        action_mixture.check(self.action_components, "no-gaze net")


class NoGaze(nn.Module):
    kind = "no_gaze"
    reads = (K.GLOBAL_VIEW, K.STATE, K.WRENCH, K.ACTION)  # the batch keys its loss uses

    def __init__(self, config: NoGazeConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = KeypointEncoder(
            KeypointEncoderConfig(
                in_channels=3 * config.eyes,
                image_size=config.image_size,
                conv_channels=config.conv_channels,
                conv_strides=config.conv_strides,
                kernel_size=config.kernel_size,
            )
        )
        self.transformer = WrenchTransformer(config.force) if config.force is not None else None
        in_dim = self.encoder.out_dim + config.state_dim + (config.force.out_dim if config.force else 0)
        self.head = mlp(in_dim, config.mlp_hidden, config.mlp_layers, action_mixture.output_dim(config))

    def forward(
        self, global_view: torch.Tensor, state: torch.Tensor, wrench: torch.Tensor | None = None
    ) -> torch.Tensor:
        return action_mixture.act(self._head_output(global_view, state, wrench), self.config)

    def _head_output(
        self, global_view: torch.Tensor, state: torch.Tensor, wrench: torch.Tensor | None
    ) -> torch.Tensor:
        parts = [self.encoder(stack_eyes(global_view)), state]  # (B, 2C) keypoints, (B, 10)
        if self.transformer is not None:
            if wrench is None:
                raise ValueError(
                    "this no-gaze net was built with the F/T Transformer: pass the wrench window"
                )
            parts.append(self.transformer(wrench))
        return self.head(torch.cat(parts, dim=-1))

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        wrench = batch[K.WRENCH] if self.transformer is not None else None
        raw = self._head_output(batch[K.GLOBAL_VIEW], batch[K.STATE], wrench)
        return action_mixture.loss(raw, batch[K.ACTION], self.config)
