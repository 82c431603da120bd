"""The global/local classifier of the dual-action architecture: is the end effector inside the fovea?
A small CNN on the stereo fovea (conv → ReLU → max-pool per layer) → MLP → one logit; 1 = local action.
Binary cross-entropy against the step's phase label.

    classifier(fovea (B, E, 3, F, F)) → logit (B,);  probability of "local" = sigmoid(logit)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from trainer import batch as K
from trainer.networks.layers import ConvPoolEncoder, mlp, stack_eyes


@dataclass
class ClassifierConfig:
    fovea_size: int = 128
    eyes: int = 2
    conv_channels: tuple[int, ...] = (16, 32, 64, 64)
    kernel_size: int = 3
    mlp_hidden: int = 200
    mlp_layers: int = 1  # hidden FC layers


class Classifier(nn.Module):
    kind = "classifier"
    reads = (K.FOVEA, K.PHASE)  # the batch keys its loss uses

    def __init__(self, config: ClassifierConfig) -> None:
        super().__init__()
        self.config = config
        self.cnn = ConvPoolEncoder(
            3 * config.eyes, config.conv_channels, config.kernel_size, config.fovea_size
        )
        self.head = mlp(self.cnn.out_dim, config.mlp_hidden, config.mlp_layers, 1)

    def forward(self, fovea: torch.Tensor) -> torch.Tensor:
        return self.head(self.cnn(stack_eyes(fovea))).squeeze(-1)  # (B, 1) → (B,)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        logit = self(batch[K.FOVEA])
        target = batch[K.PHASE].to(logit.dtype)
        bce = F.binary_cross_entropy_with_logits(logit, target)
        accuracy = ((logit > 0).to(logit.dtype) == target).to(logit.dtype).mean()
        return bce, {"bce": bce.detach(), "accuracy": accuracy.detach()}
