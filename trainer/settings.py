"""Settings of `m2r trainer` (the `[trainer]` section): what to train, when to retrain, when to publish."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from services.common.config import limits
from services.common.errors import ConfigError
from services.common.keys import KeySpaceError, check_name
from services.common.task import SUBTASKS as ALL_SUBTASKS

# Where a candidate runs from when candidates are chosen in the twin (trainer.twin_select); the first
# is the default
SELECT_FROM = ("start", "handover")
# What a candidate's trials start from: episodes (the selection split's, else training's) or fresh seeded
# draws from the bottle region (no demonstration: only from the task's start); the first is the default
SELECT_STARTS = ("episodes", "region")


def region_draws_fit(candidates: int, select_starts: str, select_from: str, subtasks) -> bool:
    """Whether candidates can be chosen where `select_starts` says: a region draw has no demonstration to
    hand over from, so its trials run from the task's start behind the kept sets (`select_from` "start",
    the task's first subtask trained too)."""
    needs_start = candidates > 1 and select_starts == "region"
    return not needs_start or (select_from == "start" and tuple(subtasks)[:1] == ALL_SUBTASKS[:1])


@dataclass
class TrainerSettings:
    # Registry policy the versions belong to (M2R_HOME/models/<policy>/).
    policy: str = "bottle-cap"
    # Training profile (trainer/profiles.py): paper is for GPUs, cpu trains in under an hour on 2 cores.
    profile: Literal["paper", "cpu", "smoke"] = "cpu"
    # Subtasks of every version (a version holds each one's networks).
    subtasks: list[str] = field(default_factory=lambda: list(ALL_SUBTASKS))
    ablation: Literal["none", "no-force", "no-da", "no-gaze"] = "none"
    # Retrain once at least this many committed episodes are new since the last version and the last
    # attempt (so a rejected candidate is not retrained on the same data).
    min_new_episodes: int = field(default=10, metadata=limits(min=1, max=10_000_000))
    # Start from the last version's weights and normalisation ("finetune") or from fresh networks.
    init: Literal["finetune", "scratch"] = "finetune"
    # Never publish a candidate whose validation loss of any network is worse than the last version's,
    # both scored on today's validation split, by more than this fraction (0.05 = 5 %).
    max_regression: float = field(default=0.05, metadata=limits(min=0.0, max=1e6))
    # How often the catalog is checked for new episodes, s.
    poll_s: float = field(default=60.0, metadata=limits(min=0.05, max=7 * 86_400.0))
    # Epochs of a retraining (0: the profile's); fine-tuning may use fewer (0: the same as epochs).
    epochs: int = field(default=0, metadata=limits(min=0, max=100_000))
    finetune_epochs: int = field(default=0, metadata=limits(min=0, max=100_000))
    seed: int = field(default=0, metadata=limits(min=0))
    # Control rate of the training steps, Hz (the robot's policy rate).
    rate_hz: float = field(default=10.0, metadata=limits(min=0.1, max=1000.0))
    # Global/local labels: sim ground truth else label files (auto), or only one of them.
    labels: Literal["auto", "truth", "files"] = "auto"
    # torch threads for training (0: every core).
    threads: int = field(default=0, metadata=limits(min=0, max=1024))
    # Serve every version's files over Zenoh while running (robots fetch from here).
    serve: bool = True
    # A pass that trains from scratch (the first version, or every one with init = "scratch") trains the
    # networks of `candidates_for` (empty: every subtask) this many times from different seeds and keeps,
    # per subtask, the set with the most successes in the twin from `select_trials` starts (training
    # episodes, held-out ones or region draws: below; `m2r train --candidates`, trainer.twin_select).
    # Fine-tuning passes train one set.
    candidates: int = field(default=1, metadata=limits(min=1, max=64))
    candidates_for: list[str] = field(default_factory=list)
    select_trials: int = field(default=20, metadata=limits(min=1, max=100_000))
    # the share of the episodes held out of training and validation for that choice (0: choose on training
    # episodes; `m2r train --select-split`); passes that train one set train on all of them
    select_split: float = field(default=0.0, metadata=limits(min=0.0, max=0.99))
    # "episodes": those episodes' starts; "region": fresh draws from the bottle region instead (no episode
    # is held out then; `m2r train --select-starts`)
    select_starts: Literal["episodes", "region"] = SELECT_STARTS[0]
    # "start": each candidate runs from the episode's start behind the sets kept for the subtasks before
    # it; "handover": from the demonstration's hand-over to its subtask (`m2r train --select-from`)
    select_from: Literal["start", "handover"] = SELECT_FROM[0]
    # ... and also runs the best `keep_best` together (an ensemble: the robot acts on the mean of their
    # actions), keeping them when they beat the best one alone (`m2r train --keep-best`); the fine-tuning
    # passes after it train the ensemble's first member only.
    keep_best: int = field(default=1, metadata=limits(min=1, max=64))

    def __post_init__(self) -> None:
        try:
            check_name("trainer.policy", self.policy)
        except KeySpaceError as e:
            raise ConfigError(str(e)) from None
        if not self.subtasks:
            raise ConfigError("trainer.subtasks: name at least one subtask")
        for i, s in enumerate(self.subtasks):
            if s not in ALL_SUBTASKS:
                raise ConfigError(f"trainer.subtasks[{i}] = {s!r}: must be one of {', '.join(ALL_SUBTASKS)}")
        if len(set(self.subtasks)) != len(self.subtasks):
            raise ConfigError(f"trainer.subtasks: {self.subtasks} names a subtask twice")
        if self.keep_best > self.candidates:
            raise ConfigError(
                f"trainer.keep_best = {self.keep_best}: at most trainer.candidates ({self.candidates})"
            )
        if not region_draws_fit(self.candidates, self.select_starts, self.select_from, self.subtasks):
            raise ConfigError(
                'trainer.select_starts = "region": needs select_from = "start" and '
                f"{ALL_SUBTASKS[0]} first in trainer.subtasks (a draw has no demonstration to hand over)"
            )
        for i, s in enumerate(self.candidates_for):
            if s not in self.subtasks:
                trained = ", ".join(self.subtasks)
                raise ConfigError(
                    f"trainer.candidates_for[{i}] = {s!r}: must be one of trainer.subtasks ({trained})"
                )
