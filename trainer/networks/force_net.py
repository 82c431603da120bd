"""The force-feedback network (paper, Sec. "Transformer-based force-feedback network"; Fig. 5c), used for
Rotate. A Transformer encoder (self-attention, Vaswani et al. 2017) over the dual-arm F/T window, plus the
global-action net's CNN on the stereo fovea, concatenated → MLP of 200-node FCs → Δ of the 7-D state.

Tokens are the 12 F/T channels (left fx..tz, right fx..tz: trainer.batch.WRENCH_CHANNELS), each token the
linear embedding of that channel's T-sample window plus a learned channel embedding. Attention then runs
between channels, which is what the paper attends over ("useful F/T information from both arms"), and
the 12×12 maps and their rollout (Abnar & Zuidema 2020) say which arm and axis the action draws on.

    force_net(fovea (B, E, 3, F, F), wrench (B, T, 12), state (B, 10) | None) → action (B, 7)
    attention_maps(wrench) → [(B, heads, 12, 12)] per layer;  attention_rollout(wrench) → (B, 12, 12)

With `gripper_input` (ours, not the paper's) the normalised gripper command, the state's last feature,
joins the features before the MLP: whether the fingers are open or squeezing the cap, which the F/T alone
leaves ambiguous. Without it the state is not read.

With `action_components` > 0 (ours; 0 is the paper's regression) the MLP's output is a Gaussian mixture
over the action (trainer.networks.action_mixture). At a stroke's end the demonstrator either turns on or
lets go to regrasp; a squared-error fit averages the two into "turn while opening", which slides the
fingers over the cap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from services.common.errors import ConfigError
from trainer import batch as K
from trainer.networks import action_mixture
from trainer.networks.layers import ConvPoolEncoder, mlp, stack_eyes


@dataclass
class WrenchTransformerConfig:
    channels: int = len(K.WRENCH_CHANNELS)  # tokens
    window: int = 32  # F/T samples per channel (T)
    d_model: int = 64
    heads: int = 4
    layers: int = 2
    ff_dim: int = 128
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.d_model % self.heads:
            raise ConfigError(f"d_model {self.d_model} is not divisible by heads {self.heads}")

    @property
    def out_dim(self) -> int:
        return self.channels * self.d_model


@dataclass
class ForceNetConfig:
    fovea_size: int = 128
    eyes: int = 2
    conv_channels: tuple[int, ...] = (32, 64, 128, 128, 256)  # the global-action net's CNN
    kernel_size: int = 3
    transformer: WrenchTransformerConfig = field(default_factory=WrenchTransformerConfig)
    mlp_hidden: int = 200
    mlp_layers: int = 3
    action_dim: int = K.ACTION_DIM
    gripper_input: bool = False
    action_components: int = 0  # ours: > 0 → a mixture over the action (trainer.networks.action_mixture)

    def __post_init__(self) -> None:
        action_mixture.check(self.action_components, "force net")


GRIPPER_FEATURE = slice(9, 10)  # the gripper in services.kinematics.state.encode10's layout


class EncoderBlock(nn.Module):
    """Pre-norm Transformer encoder layer that can return its attention. (B, N, d) → (B, N, d)."""

    def __init__(self, cfg: WrenchTransformerConfig) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.attn = nn.MultiheadAttention(cfg.d_model, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.ff = nn.Sequential(
            nn.Linear(cfg.d_model, cfg.ff_dim),
            nn.GELU(),
            nn.Linear(cfg.ff_dim, cfg.d_model),
            nn.Dropout(cfg.dropout),
        )

    def forward(
        self, x: torch.Tensor, need_weights: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        h = self.ln1(x)
        a, weights = self.attn(h, h, h, need_weights=need_weights, average_attn_weights=False)
        x = x + a
        return x + self.ff(self.ln2(x)), weights  # weights: (B, heads, N, N) or None


class WrenchTransformer(nn.Module):
    """(B, T, 12) F/T window → (B, 12·d_model) features, tokens = channels."""

    def __init__(self, cfg: WrenchTransformerConfig) -> None:
        super().__init__()
        self.config = cfg
        self.embed = nn.Linear(cfg.window, cfg.d_model)
        self.channel_embedding = nn.Parameter(torch.zeros(cfg.channels, cfg.d_model))
        nn.init.normal_(self.channel_embedding, std=0.02)
        self.blocks = nn.ModuleList(EncoderBlock(cfg) for _ in range(cfg.layers))
        self.ln = nn.LayerNorm(cfg.d_model)

    def _tokens(self, wrench: torch.Tensor) -> torch.Tensor:
        b, t, c = wrench.shape
        if (t, c) != (self.config.window, self.config.channels):
            raise ValueError(
                f"expected wrench (B, {self.config.window}, {self.config.channels}), got {(b, t, c)}"
            )
        return self.embed(wrench.transpose(1, 2)) + self.channel_embedding  # (B, 12, T) → (B, 12, d)

    def forward(self, wrench: torch.Tensor) -> torch.Tensor:
        x = self._tokens(wrench)
        for block in self.blocks:
            x, _ = block(x)
        return self.ln(x).flatten(1)  # (B, 12, d) → (B, 12·d)

    def attention_maps(self, wrench: torch.Tensor) -> list[torch.Tensor]:
        """Per layer, (B, heads, 12, 12): row i = how token i attends over the channels."""
        x, maps = self._tokens(wrench), []
        for block in self.blocks:
            x, weights = block(x, need_weights=True)
            maps.append(weights)
        return maps


def attention_rollout(maps: list[torch.Tensor], residual_weight: float = 0.5) -> torch.Tensor:
    """Abnar & Zuidema's rollout: per layer average the heads, mix in the residual path as
    A' = (1 - w)·A + w·I, renormalise rows, and multiply through the layers.
    [(B, H, N, N)] → (B, N, N); row i = how much output token i draws on each input channel, rows sum to 1."""
    if not maps:
        raise ValueError("attention rollout needs at least one layer's attention")
    b, _, n, _ = maps[0].shape
    eye = torch.eye(n, device=maps[0].device, dtype=maps[0].dtype).expand(b, n, n)
    rollout = eye
    for a in maps:
        a = (1 - residual_weight) * a.mean(1) + residual_weight * eye  # (B, N, N)
        a = a / a.sum(-1, keepdim=True)
        rollout = a @ rollout
    return rollout


class ForceNet(nn.Module):
    kind = "force_net"
    reads = (K.FOVEA, K.WRENCH, K.ACTION)  # the batch keys its loss uses

    def __init__(self, config: ForceNetConfig) -> None:
        super().__init__()
        self.config = config
        self.cnn = ConvPoolEncoder(
            3 * config.eyes, config.conv_channels, config.kernel_size, config.fovea_size
        )
        self.transformer = WrenchTransformer(config.transformer)
        in_dim = self.cnn.out_dim + config.transformer.out_dim + int(config.gripper_input)
        out_dim = action_mixture.output_dim(config)
        self.head = mlp(in_dim, config.mlp_hidden, config.mlp_layers, out_dim)
        if config.gripper_input:
            self.reads = (*ForceNet.reads, K.STATE)

    def _head_output(
        self, fovea: torch.Tensor, wrench: torch.Tensor, state: torch.Tensor | None
    ) -> torch.Tensor:
        parts = [self.cnn(stack_eyes(fovea)), self.transformer(wrench)]
        if self.config.gripper_input:
            if state is None:
                raise ValueError("this force net reads the gripper: pass the state")
            parts.append(state[:, GRIPPER_FEATURE])
        return self.head(torch.cat(parts, dim=-1))

    def forward(
        self, fovea: torch.Tensor, wrench: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """`state`: the normalised 10-D state (B, 10), read only with gripper_input. → the action (B, 7)."""
        raw = self._head_output(fovea, wrench, state)
        return action_mixture.act(raw, self.config)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raw = self._head_output(batch[K.FOVEA], batch[K.WRENCH], batch.get(K.STATE))
        return action_mixture.loss(raw, batch[K.ACTION], self.config)

    @torch.no_grad()
    def attention_maps(self, wrench: torch.Tensor) -> list[torch.Tensor]:
        return self.transformer.attention_maps(wrench)

    @torch.no_grad()
    def attention_rollout(self, wrench: torch.Tensor, residual_weight: float = 0.5) -> torch.Tensor:
        return attention_rollout(self.attention_maps(wrench), residual_weight)
