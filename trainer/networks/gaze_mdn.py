"""The gaze predictor: a mixture density network over where the human looks in the stereo global view.

5 × (conv + ReLU) → SpatialSoftmax → MLP → an 8-component Gaussian mixture (paper, Sec. "Gaze-based visual
attention"; Bishop 1994), fitted by the negative log-likelihood of the recorded gaze (the paper's Eq. 4).

Stereo choice: ONE mixture over the joint 4-D gaze (x_left, y_left, x_right, y_right), each component a
full-covariance Gaussian (MultivariateNormal with a Cholesky factor). Both eyes fixate the same 3-D point,
so the two 2-D gazes are strongly coupled (y nearly equal, x apart by the disparity); a joint component is
"one fixation target" and can never pair the left eye's bottle with the right eye's cap, which two
independent per-eye mixtures could. Gaze is in normalised image coordinates (trainer.batch).

    gaze_mdn(global_view (B, E, 3, S, S)) → MixtureSameFamily with event shape (2E,)
    nll(batch) → (B,);  predict(global_view) → (B, E, 2), the mean of the most-weighted component
    loss(batch) → the NLL (+ the mean term, GazeMDNConfig.mean_weight); its parts: nll, err_px (px at 256²)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import distributions as D
from torch import nn

from services.common.errors import ConfigError
from trainer import batch as K
from trainer.networks.layers import mlp, most_weighted_mean, stack_eyes
from trainer.networks.spatial_softmax import KeypointEncoder, KeypointEncoderConfig


@dataclass
class GazeMDNConfig:
    image_size: int = 256  # global view side, px
    eyes: int = 2
    conv_channels: tuple[int, ...] = (32, 32, 64, 64, 64)  # five conv + ReLU layers
    conv_strides: tuple[int, ...] = (2, 1, 2, 1, 1)
    kernel_size: int = 3
    mlp_hidden: int = 200
    mlp_layers: int = 2  # hidden FC layers
    components: int = 8
    min_std: float = 1e-2  # floor of each component's per-axis scale, normalised units (~1.3 px at 256)
    # ours, 0 = the paper's loss: + mean_weight · ‖mixture mean − gaze‖² (normalised units). With the NLL
    # alone the MDN explained the stereo-coupled y by the covariance and left its mean near the data's
    # (cpu profile, GraspCap: predicted y spread 0.9 px against the labels' 17); see the loss.
    mean_weight: float = 0.0

    def __post_init__(self) -> None:
        if self.components < 1 or self.eyes < 1 or self.min_std <= 0 or self.mean_weight < 0:
            raise ConfigError(f"bad gaze MDN config: {self}")

    @property
    def event_dim(self) -> int:
        return 2 * self.eyes


class GazeMDN(nn.Module):
    kind = "gaze_mdn"
    reads = (K.GLOBAL_VIEW, K.GAZE)  # the batch keys its loss uses

    def __init__(self, config: GazeMDNConfig) -> None:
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
        d, k = config.event_dim, config.components
        self._n_offdiag = d * (d - 1) // 2
        out = k * (1 + d + d + self._n_offdiag)  # logits, means, diagonal, strictly-lower entries
        self.head = mlp(self.encoder.out_dim, config.mlp_hidden, config.mlp_layers, out)
        tril = torch.tril_indices(d, d, offset=-1)
        self.register_buffer("_tril_rows", tril[0], persistent=False)
        self.register_buffer("_tril_cols", tril[1], persistent=False)

    def params(self, global_view: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, E, 3, S, S) → logits (B, K), means (B, K, D), scale_tril (B, K, D, D)."""
        cfg = self.config
        b, d, k = global_view.shape[0], cfg.event_dim, cfg.components
        raw = self.head(self.encoder(stack_eyes(global_view)))  # (B, K·(1 + 2D + D(D-1)/2))
        logits, means, diag, offdiag = raw.split([k, k * d, k * d, k * self._n_offdiag], dim=-1)
        means = means.reshape(b, k, d)
        scale = torch.diag_embed(F.softplus(diag.reshape(b, k, d)) + cfg.min_std)  # (B, K, D, D)
        lower = torch.zeros_like(scale)
        lower[..., self._tril_rows, self._tril_cols] = offdiag.reshape(b, k, self._n_offdiag)
        return logits, means, scale + lower

    @staticmethod
    def mixture(logits: torch.Tensor, means: torch.Tensor, scale_tril: torch.Tensor) -> D.MixtureSameFamily:
        """The GMM p(g) = Σ_i softmax(logits)_i · N(g; means_i, L_i L_iᵀ)."""
        return D.MixtureSameFamily(
            D.Categorical(logits=logits), D.MultivariateNormal(means, scale_tril=scale_tril)
        )

    def forward(self, global_view: torch.Tensor) -> D.MixtureSameFamily:
        return self.mixture(*self.params(global_view))

    def nll(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """-log p(gaze | global view) per sample, (B,)."""
        gaze = batch[K.GAZE].flatten(1)  # (B, E, 2) → (B, 2E): x_l, y_l, x_r, y_r
        return -self(batch[K.GLOBAL_VIEW]).log_prob(gaze)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The NLL (the paper's Eq. 4), plus `mean_weight` times the squared error of the mixture's mean.

        Why the second term: a full-covariance component can fit the strongly coupled 4-D gaze (both
        eyes' y nearly equal, x a disparity apart) with a broad marginal along the shared direction, where
        the NLL's pull on the mean is weak (∝ the small precision there); the mean then stays near the
        data's mean in y. A linear read-out of the same encoder's keypoints had R² 0.83 for y where the
        MDN's mean had ~0. The squared error pulls the mean to the gaze whatever the covariance does."""
        gaze = batch[K.GAZE].flatten(1)  # (B, E, 2) → (B, 2E): x_l, y_l, x_r, y_r
        logits, means, scale_tril = self.params(batch[K.GLOBAL_VIEW])
        nll = -self.mixture(logits, means, scale_tril).log_prob(gaze).mean()
        parts = {"nll": nll.detach(), "err_px": self._error_px(logits, means, gaze)}
        if not self.config.mean_weight:
            return nll, parts
        mean = (torch.softmax(logits, -1)[..., None] * means).sum(1)  # (B, 2E)
        mse = (mean - gaze).square().sum(-1).mean()
        parts["mean_sq_err"] = mse.detach()
        return nll + self.config.mean_weight * mse, parts

    @torch.no_grad()
    def _error_px(self, logits: torch.Tensor, means: torch.Tensor, gaze: torch.Tensor) -> torch.Tensor:
        """Mean distance of predict()'s gaze to `gaze` (B, 2E), per eye, in px of a 256² view (the paper's
        size, whatever the profile's): how far the fovea lands from where the human looked."""
        best = self._most_weighted(logits, means)
        return ((best - gaze).reshape(-1, self.config.eyes, 2).norm(dim=-1) * 128.0).mean()

    @staticmethod
    def _most_weighted(logits: torch.Tensor, means: torch.Tensor) -> torch.Tensor:
        """(B, D): each sample's most-weighted component mean, clamped to the image."""
        return most_weighted_mean(logits, means).clamp(-1.0, 1.0)

    @torch.no_grad()
    def predict(self, global_view: torch.Tensor) -> torch.Tensor:
        """(B, E, 3, S, S) → (B, E, 2): the mean of each sample's most-weighted component (a fast stand-in
        for the mixture's mode), in normalised image coordinates, clamped to the image."""
        logits, means, _ = self.params(global_view)
        return self._most_weighted(logits, means).reshape(means.shape[0], self.config.eyes, 2)
