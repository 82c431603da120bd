"""The global-action network (paper, Sec. "Dual-action"; Fig. 5a): the fast reaching action that brings the
hand near the target. Stereo fovea → [conv → ReLU → max-pool stride 2] × n → flatten, concatenated with the
10-D robot state and the stereo gaze → MLP of 200-node FCs → Δ of the 7-D state. ℓ2 loss (with
`action_components` > 0, ours: a mixture over the action, trainer.networks.action_mixture).

    global_action(fovea (B, E, 3, F, F), state (B, 10), gaze (B, E, 2)) → action (B, 7)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from trainer import batch as K
from trainer.networks import action_mixture
from trainer.networks.layers import ConvPoolEncoder, mlp, stack_eyes


@dataclass
class GlobalActionConfig:
    fovea_size: int = 128
    eyes: int = 2
    conv_channels: tuple[int, ...] = (32, 64, 128, 128, 256)  # one conv → ReLU → max-pool per entry
    kernel_size: int = 3
    state_dim: int = K.STATE_DIM
    mlp_hidden: int = 200
    mlp_layers: int = 3  # hidden FC layers
    action_dim: int = K.ACTION_DIM
    action_components: int = 0  # ours: > 0 → a mixture over the action

    def __post_init__(self) -> None:
        action_mixture.check(self.action_components, "global-action net")


class GlobalAction(nn.Module):
    kind = "global_action"
    reads = (K.FOVEA, K.STATE, K.GAZE, K.ACTION)  # the batch keys its loss uses

    def __init__(self, config: GlobalActionConfig) -> None:
        super().__init__()
        self.config = config
        self.cnn = ConvPoolEncoder(
            3 * config.eyes, config.conv_channels, config.kernel_size, config.fovea_size
        )
        in_dim = self.cnn.out_dim + config.state_dim + 2 * config.eyes
        out_dim = action_mixture.output_dim(config)
        self.head = mlp(in_dim, config.mlp_hidden, config.mlp_layers, out_dim)

    def _head_output(self, fovea: torch.Tensor, state: torch.Tensor, gaze: torch.Tensor) -> torch.Tensor:
        features = self.cnn(stack_eyes(fovea))  # (B, cnn.out_dim)
        return self.head(torch.cat([features, state, gaze.flatten(1)], dim=-1))

    def forward(self, fovea: torch.Tensor, state: torch.Tensor, gaze: torch.Tensor) -> torch.Tensor:
        raw = self._head_output(fovea, state, gaze)
        return action_mixture.act(raw, self.config)  # (B, 7)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raw = self._head_output(batch[K.FOVEA], batch[K.STATE], batch[K.GAZE])
        return action_mixture.loss(raw, batch[K.ACTION], self.config)
