"""A runnable policy version without training: the paper's networks at a profile's sizes, fresh weights.

`fresh_version(profile)` stands in for trainer.registry.store.ModelVersion (the attributes Policy and the
robot's LoadedPolicy read), so the inference chain measured is exactly trainer.policy.Policy.act's.
Timing does not depend on the weights' values (no data-dependent control flow in the networks, except the
classifier's global/local choice, which is reported).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class FreshVersion:
    version: str
    config: dict[str, Any]
    normalization: dict[str, Any]
    networks: dict[str, Any] = field(repr=False)
    path: Path = Path("<bench: fresh weights>")
    provenance: Any = None
    metrics: dict = field(default_factory=dict)

    def build_all(self):
        return {name: net.eval() for name, net in self.networks.items()}


def fresh_version(profile_name: str, seed: int = 0) -> FreshVersion:
    import torch

    from trainer import batch as K
    from trainer.normalization import Normalization
    from trainer.policy import policy_config
    from trainer.policy_spec import fresh_networks, policy_specs
    from trainer.profiles import get_profile
    from trainer.registry.store import Provenance

    torch.manual_seed(seed)
    profile = get_profile(profile_name)
    specs = policy_specs()
    networks = fresh_networks(specs, profile)
    dims = {K.STATE: K.STATE_DIM, K.ACTION: K.ACTION_DIM, K.WRENCH: len(K.WRENCH_CHANNELS)}
    norm = Normalization.fit({k: np.random.default_rng(seed).normal(size=(64, d)) for k, d in dims.items()})
    config = policy_config(specs, profile)
    config["networks"] = {name: {} for name in networks}
    return FreshVersion(
        f"bench-{profile_name}", config, norm.to_dict(), networks, provenance=Provenance(profile=profile_name)
    )


def inputs(profile_name: str, subtask: str | None = None, seed: int = 0):
    """(view (E,3,V,V) in [0,1], state7 (7,), wrench (T,12)) of the profile's sizes (`subtask`'s own view
    size where the profile gives it one)."""
    import torch

    from trainer.profiles import get_profile

    p = get_profile(profile_name).for_subtask(subtask)
    g = torch.Generator().manual_seed(seed)
    view = torch.rand(2, 3, p.view_size, p.view_size, generator=g)
    state7 = np.array([0.45, -0.1, 0.3, 3.1, 0.05, 0.2, 0.06])
    wrench = np.random.default_rng(seed).normal(size=(p.wrench_rows, 12))
    return view, state7, wrench
