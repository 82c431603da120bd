"""Per-feature normalisation stats (mean, std) for state, action and wrench; a version's normalization.json.

Networks see (x - mean) / std and predict normalised actions; the inference Policy maps back. Stats are
fitted on the training split only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from services.common.errors import ConfigError

FORMAT = "m2r.normalization/1"
MIN_STD = 1e-6  # a constant feature (e.g. an unused gripper) keeps std = 1 instead of blowing up


@dataclass
class Stat:
    mean: list[float]
    std: list[float]

    def __post_init__(self) -> None:
        if len(self.mean) != len(self.std) or any(s <= 0 for s in self.std):
            raise ConfigError(f"bad normalisation stat: mean {self.mean}, std {self.std}")


@dataclass
class Normalization:
    stats: dict[str, Stat] = field(default_factory=dict)

    @classmethod
    def fit(
        cls, arrays: dict[str, np.ndarray | torch.Tensor], floors: dict[str, np.ndarray] | None = None
    ) -> Normalization:
        """Stats over the leading axes of each (..., D) array; `floors[name]` (D,) are the smallest
        standard deviations that array's features may get."""
        stats = {}
        for name, value in arrays.items():
            a = np.asarray(value, dtype=np.float64)
            a = a.reshape(-1, a.shape[-1])
            std = a.std(axis=0)
            std = np.where(std < MIN_STD, 1.0, std)
            if floors is not None and name in floors:
                std = np.maximum(std, floors[name])
            stats[name] = Stat(a.mean(axis=0).tolist(), std.tolist())
        return cls(stats)

    def _stat(self, name: str, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if name not in self.stats:
            raise ConfigError(f"no normalisation stats for {name!r}; have {', '.join(self.stats) or 'none'}")
        s = self.stats[name]
        mean = torch.as_tensor(s.mean, dtype=x.dtype, device=x.device)
        std = torch.as_tensor(s.std, dtype=x.dtype, device=x.device)
        if x.shape[-1] != mean.shape[0]:
            raise ValueError(f"{name}: last dim {x.shape[-1]} does not match the stats' {mean.shape[0]}")
        return mean, std

    def normalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        mean, std = self._stat(name, x)
        return (x - mean) / std

    def denormalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        mean, std = self._stat(name, x)
        return x * std + mean

    def to_dict(self) -> dict:
        return {"format": FORMAT, "stats": {k: {"mean": v.mean, "std": v.std} for k, v in self.stats.items()}}

    @classmethod
    def from_dict(cls, data: dict) -> Normalization:
        if data.get("format") != FORMAT:
            raise ConfigError(f"normalisation format {data.get('format')!r} is not {FORMAT!r}")
        return cls(
            {
                k: Stat([float(m) for m in v["mean"]], [float(s) for s in v["std"]])
                for k, v in data["stats"].items()
            }
        )
