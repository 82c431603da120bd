"""Where evaluation trials start: a version's validation episodes, or seeded draws from the bottle region.

    starts = trial_starts(model_version, home, bottle="A", trials=50, seed=0)

Initial poses as in the paper ("reproduced from the initial positions recorded in the randomly sampled
validation set"): the version's config.json lists its validation episodes (the trainer's seeded 90/10
split, trainer.dataset.build.split_episodes; for a version without that list, the split is recomputed at
seed 0 from the episodes its provenance names); the catalog (M2R_HOME/catalog.sqlite) gives their bottle
and simulator seed, and a trial with that seed starts exactly as that demonstration did (bottle pose, cap
torque, home poses: services.sim.rig). Trials take those episodes in an order seeded by S, each once
before any is used again (`cycled`, which trainer.twin_select uses for its training episodes too).
With no such episodes (no catalog, or a version not trained from the catalog), trial i uses the seed
EVAL_SEED_BASE + S·100000 + i, whose pose is a uniform draw from the documented region (services/sim/
layout.py BottleRegion) and which no simulated station ever records.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

log = logging.getLogger("m2r.robot.eval")

EVAL_SEED_BASE = 1 << 40
EVAL_ORDER_KEY = 6  # the second word of the seed of the order `m2r eval` takes validation starts in


@dataclass(frozen=True)
class TrialStart:
    seed: int
    # "validation" (a validation episode's start), "region" (a seeded draw), or "selection" / "training"
    # (an episode of the selection split or of training: trainer.twin_select chooses candidates there)
    source: str
    episode_uid: str = ""
    repeat: int = 0  # how many trials used this start before (TwinRobot.repeat: another arm start, noise)


def validation_starts(model_version, home: Path, bottle: str) -> list[TrialStart]:
    """The starts of the version's validation episodes of `bottle` that carry a simulator seed: those its
    config.json lists (the split of its own --seed), else the split recomputed at seed 0."""
    from services.ingest.catalog import Catalog, CatalogError
    from trainer.dataset.build import split_episodes
    from trainer.profiles import PROFILES

    uids = [s.episode_uid for s in model_version.provenance.shards]
    if not uids:
        return []
    val = (model_version.config.get("dataset") or {}).get("val_episodes")
    if val is None:  # a version written without its dataset description
        profile = PROFILES.get(model_version.provenance.profile)
        val_fraction = profile.val_fraction if profile is not None else 0.1
        _, val = split_episodes(uids, val_fraction, 0)
    try:
        with Catalog.open_readonly(Path(home)) as catalog:
            records = [catalog.get(uid) for uid in val]
    except CatalogError as e:
        log.info("no catalog to take validation starts from (%s)", e)
        return []
    return [
        TrialStart(int(r.seed), "validation", r.episode_uid)
        for r in records
        if r is not None and r.seed is not None and r.bottle.upper() == bottle.upper()
    ]


def region_starts(trials: int, seed: int, base: int = EVAL_SEED_BASE) -> list[TrialStart]:
    """`trials` seeded draws from the bottle region: base + seed·100000 + i (other bases, other draws)."""
    return [TrialStart(base + seed * 100_000 + i, "region") for i in range(trials)]


def trial_starts(
    model_version, home: Path, bottle: str, trials: int, seed: int, *, source: str = "validation"
) -> list[TrialStart]:
    """`trials` starts: the version's validation starts (`source` "validation"; region draws when it has
    none), or seeded draws from the bottle region ("region": the same for any version at this seed)."""
    if source not in ("validation", "region"):
        raise ValueError(f"trial starts come from 'validation' or 'region', not {source!r}")
    use_validation = source == "validation" and model_version is not None
    starts = validation_starts(model_version, home, bottle) if use_validation else []
    if not starts:
        return region_starts(trials, seed)
    return cycled(starts, trials, seed, EVAL_ORDER_KEY)


def cycled(starts: Sequence[TrialStart], trials: int, seed: int, key: int) -> list[TrialStart]:
    """`trials` of `starts` in an order seeded by (seed, key), each once before any is used again; a
    start's `repeat` counts its uses before (another arm start and F/T noise in the twin)."""
    rng = np.random.default_rng([seed, key])
    picks: list[int] = []
    while len(picks) < trials:
        picks.extend(int(i) for i in rng.permutation(len(starts)))
    return [replace(starts[i], repeat=picks[:k].count(i)) for k, i in enumerate(picks[:trials])]
