"""The paper's networks, one file each, and the table that rebuilds any of them from its JSON config.

build_network(kind, config_dict) → nn.Module      (what a registry version's config.json holds)
network_record(model) → {"kind": ..., "config": {...}}
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from torch import nn

from services.common.config import from_mapping
from services.common.errors import ConfigError
from trainer.networks.classifier import Classifier, ClassifierConfig
from trainer.networks.force_net import ForceNet, ForceNetConfig
from trainer.networks.gaze_mdn import GazeMDN, GazeMDNConfig
from trainer.networks.global_action import GlobalAction, GlobalActionConfig
from trainer.networks.local_action import LocalAction, LocalActionConfig
from trainer.networks.no_gaze import NoGaze, NoGazeConfig

# kind → (config dataclass, module class)
NETWORKS: dict[str, tuple[type, type[nn.Module]]] = {
    GazeMDN.kind: (GazeMDNConfig, GazeMDN),
    GlobalAction.kind: (GlobalActionConfig, GlobalAction),
    LocalAction.kind: (LocalActionConfig, LocalAction),
    Classifier.kind: (ClassifierConfig, Classifier),
    ForceNet.kind: (ForceNetConfig, ForceNet),
    NoGaze.kind: (NoGazeConfig, NoGaze),
}


def config_from_dict(kind: str, data: dict[str, Any]):
    """The config dataclass of `kind` from its JSON form; unknown keys and wrong types raise ConfigError."""
    if kind not in NETWORKS:
        raise ConfigError(f"unknown network kind {kind!r}; known: {', '.join(NETWORKS)}")
    # Through JSON's own types, so a dict straight from dataclasses.asdict (tuples) reads like one from disk.
    return from_mapping(NETWORKS[kind][0], json.loads(json.dumps(data)), kind)


def build_network(kind: str, config: dict[str, Any] | object) -> nn.Module:
    """A freshly initialised network of `kind` from a config dataclass or its dict form."""
    cfg = config_from_dict(kind, config) if isinstance(config, dict) else config
    if kind not in NETWORKS:
        raise ConfigError(f"unknown network kind {kind!r}; known: {', '.join(NETWORKS)}")
    config_cls, module_cls = NETWORKS[kind]
    if not isinstance(cfg, config_cls):
        raise ConfigError(f"network kind {kind!r} needs a {config_cls.__name__}, got {cfg!r}")
    return module_cls(cfg)


def network_record(model: nn.Module) -> dict[str, Any]:
    """{"kind", "config"}: enough to rebuild `model` (its weights travel separately, as safetensors)."""
    kind = getattr(model, "kind", None)
    if kind not in NETWORKS:
        raise ConfigError(
            f"{type(model).__name__} is not one of the registered networks ({', '.join(NETWORKS)})"
        )
    return {"kind": kind, "config": dataclasses.asdict(model.config)}
