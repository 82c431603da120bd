"""From the catalog to per-subtask training and validation datasets, with their provenance.

    corpus = build_corpus(home, get_profile("cpu"), ("GraspBottle", "GraspCap", "Rotate"))
    trained = train_policy(corpus.subtask_data(), profile)
    publish_policy(trained, home, policy, normalization=corpus.normalization.to_dict(),
                   provenance=corpus.provenance())

Episodes: committed and recovered ones (never aborted), in commit order. Split 90/10 by episode, seeded
and stable: each episode draws u = sha256("<seed>:<uid>") in [0, 1); every episode with u < val_fraction
is validation for good (adding episodes never moves it, so a fine-tuned version is not trained on its
parent's validation data), and when those are fewer than round(val_fraction · n) the next-lowest u top
the validation split up to that count (these may move to training as the core grows); with ≥ 2 episodes
at least one is validation and one training.

Selection split (`select_split`, for `m2r train --candidates`): round(select_split · n) of the
training episodes (at least one, and one stays in training), those with the lowest
sha256("select:<seed>:<uid>"), are held out of training too, so the candidates are chosen on bottle
poses none of them was fitted to (trainer.twin_select); validation stays as it is (the same split as
without it).

Global/local labels (`labels`): "auto" uses the simulator's ground truth where every step has it, else the
episode's label file (trainer.labels.store); "truth" only ground truth; "files" only label files (the
real-data path, also on sim data). In dual action (GraspCap) an episode without labels is left out of that
subtask (and said so in `notes`); other routes do not use labels.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from services.ingest.catalog import Catalog, CatalogError, EpisodeRecord
from trainer.dataset.episode import (
    NO_TRUTH,
    DatasetError,
    EpisodeStreams,
    load_episode,
    remove_old_cache_files,
)
from trainer.dataset.steps import StepTable, concat, episode_steps
from trainer.dataset.torch_data import AugmentedGazeViews, NoisyStates, StepDataset, fit_normalization
from trainer.labels.store import LABELLED_SUBTASK, read_labels
from trainer.normalization import Normalization
from trainer.pipeline import SubtaskData
from trainer.policy_spec import subtask_spec
from trainer.profiles import Profile
from trainer.registry.store import Provenance, ShardRef

log = logging.getLogger("m2r.trainer.dataset")

TRAINABLE_STATUSES = ("committed", "recovered")
LABEL_MODES = ("auto", "truth", "files")
DEFAULT_RATE_HZ = 10.0


def catalog_episodes(home: Path, uids: Iterable[str] | None = None) -> list[EpisodeRecord]:
    """Committed and recovered episodes, in commit order (only `uids` when given)."""
    try:
        with Catalog.open_readonly(Path(home)) as catalog:
            records = catalog.episodes(statuses=TRAINABLE_STATUSES)
    except CatalogError as e:
        raise DatasetError(str(e)) from None
    if uids is not None:
        wanted = set(uids)
        records = [r for r in records if r.episode_uid in wanted]
    return records


def _unit_hash(seed: int, uid: str) -> float:
    return int.from_bytes(hashlib.sha256(f"{seed}:{uid}".encode()).digest()[:8], "big") / 2.0**64


def split_episodes(uids: Sequence[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """(train, val) uids, in the given order (see the module docstring)."""
    h = {u: _unit_hash(seed, u) for u in uids}
    target = round(val_fraction * len(uids))
    if val_fraction > 0 and len(uids) >= 2:
        target = min(max(target, 1), len(uids) - 1)
    core = {u for u in uids if h[u] < val_fraction}  # validation for good, whatever arrives later
    ranked = sorted((u for u in uids if u not in core), key=h.__getitem__)
    val = core | set(ranked[: max(0, target - len(core))])
    if len(val) == len(uids) and len(uids) >= 2:
        val.remove(max(val, key=h.__getitem__))
    return [u for u in uids if u not in val], [u for u in uids if u in val]


def hold_out(train: Sequence[str], fraction: float, total: int, seed: int) -> tuple[list[str], list[str]]:
    """(train, held out): round(fraction · total) of `train` (at least one when fraction > 0, at most all
    but one), the lowest sha256("select:<seed>:<uid>"), in the given order."""
    count = max(round(fraction * total), 1) if fraction > 0 else 0
    count = max(0, min(count, len(train) - 1))
    digest = {u: hashlib.sha256(f"select:{seed}:{u}".encode()).digest() for u in train}
    held = set(sorted(train, key=digest.__getitem__)[:count])
    return [u for u in train if u not in held], [u for u in train if u in held]


def episode_phase(
    home: Path, uid: str, table: StepTable, mode: str, rate_hz: float, notes: list[str]
) -> tuple[np.ndarray, bool, str]:
    """(phase (N,), known, source) of one episode's table of one subtask."""
    n = len(table)
    truth = table.truth
    if mode in ("auto", "truth") and n and (truth != NO_TRUTH).all():
        return truth.astype(np.float32), True, "truth"
    if mode in ("auto", "files") and table.subtask == LABELLED_SUBTASK:
        labels = read_labels(home, uid)
        if labels is not None:
            if abs(labels.rate_hz - rate_hz) > 1e-9 or labels.steps != n:
                notes.append(
                    f"{uid}: label file ignored ({labels.steps} steps at {labels.rate_hz} Hz; the episode "
                    f"has {n} at {rate_hz} Hz)"
                )
            else:
                return np.asarray(labels.phase, np.float32), True, labels.source
    return np.zeros(n, np.float32), False, "none"


@dataclass
class Corpus:
    home: Path
    profile: Profile
    rate_hz: float
    ablation: str
    labels: str
    episodes: dict[str, EpisodeRecord]  # every episode used, by uid
    train_uids: list[str]
    val_uids: list[str]
    train: dict[str, StepDataset]
    val: dict[str, StepDataset | None]
    normalization: Normalization
    select_uids: list[str] = field(default_factory=list)  # neither trained nor validated on: for the choice
    label_sources: dict[str, dict[str, str]] = field(default_factory=dict)  # subtask → uid → source
    notes: list[str] = field(default_factory=list)
    seed: int = 0  # the split's, also the state noise's (trainer.dataset.augment)
    unreadable: dict[str, str] = field(default_factory=dict)  # committed episodes left out: uid → why

    @property
    def subtasks(self) -> list[str]:
        return list(self.train)

    def subtask_data(self) -> dict[str, SubtaskData]:
        noise, views = self.profile.state_noise, self.profile.gaze_views
        return {
            s: SubtaskData(
                self.train[s],
                self.val[s],
                state_train=NoisyStates(self.train[s], noise, self.seed) if noise.enabled else None,
                gaze_train=(
                    AugmentedGazeViews(self.train[s], views, self.seed) if views.applies_to(s) else None
                ),
            )
            for s in self.train
        }

    def provenance(self, *, parent_version: str = "") -> Provenance:
        records = list(self.episodes.values())
        calibrations = sorted({r.calibration_version for r in records if r.calibration_version})
        return Provenance(
            shards=[ShardRef(r.episode_uid, r.station, r.sha256) for r in records],
            calibration_version=",".join(calibrations),
            parent_version=parent_version,
            profile=self.profile.name,
        )

    def description(self, seed: int) -> dict:
        """How the data were cut, for the version's config.json ("dataset")."""
        return {
            "rate_hz": self.rate_hz,
            "labels": self.labels,
            "split_seed": seed,
            "val_fraction": self.profile.val_fraction,
            "train_episodes": list(self.train_uids),
            "val_episodes": list(self.val_uids),
            "select_episodes": list(self.select_uids),
        }

    def summary(self) -> dict:
        return {
            "episodes": len(self.episodes),
            "train_episodes": len(self.train_uids),
            "val_episodes": len(self.val_uids),
            "select_episodes": len(self.select_uids),
            "rate_hz": self.rate_hz,
            "labels": self.labels,
            "steps": {
                s: {"train": len(self.train[s]), "val": len(self.val[s]) if self.val[s] is not None else 0}
                for s in self.train
            },
            "unreadable_episodes": len(self.unreadable),
            "notes": list(self.notes),
        }


def load_streams(
    home: Path, records: Sequence[EpisodeRecord], view_size: int, *, use_cache: bool, progress: bool
) -> tuple[dict[str, EpisodeStreams], dict[str, str]]:
    """The episodes that decode (at `view_size`), and for each one that does not, why: one damaged shard
    is left out (and named) instead of failing every training run that would include it."""
    out, unreadable = {}, {}
    bar = tqdm(records, desc=f"episodes (decode/cache, {view_size}px)", unit="ep", disable=not progress,
               leave=False)  # fmt: skip
    for record in bar:
        try:
            out[record.episode_uid] = load_episode(home, record, view_size, use_cache=use_cache)
        except DatasetError as e:
            log.warning("episode %s left out: %s", record.episode_uid, e)
            unreadable[record.episode_uid] = str(e)
    return out, unreadable


def build_corpus(
    home: Path,
    profile: Profile,
    subtasks: Sequence[str],
    *,
    ablation: str = "none",
    rate_hz: float = DEFAULT_RATE_HZ,
    labels: str = "auto",
    seed: int = 0,
    uids: Iterable[str] | None = None,
    normalization: Normalization | None = None,
    use_cache: bool = True,
    progress: bool = False,
    max_age_s: float = 0.5,
    select_split: float = 0.0,
) -> Corpus:
    """Datasets of `subtasks` from M2R_HOME's catalog. Normalisation stats are fitted on the training
    split; those that `normalization` also has are kept from it (fine-tuning keeps the parent's stats).
    `select_split` of the episodes are held out of both splits (see the module docstring)."""
    home = Path(home)
    if not 0 <= select_split < 1:
        raise DatasetError(f"the selection split's fraction must be in [0, 1), got {select_split}")
    if labels not in LABEL_MODES:
        raise DatasetError(f"unknown label mode {labels!r}; known: {', '.join(LABEL_MODES)}")
    if rate_hz <= 0:
        raise DatasetError(f"control rate must be positive, got {rate_hz}")
    specs = {s: subtask_spec(s, ablation) for s in subtasks}
    records = catalog_episodes(home, uids)
    if not records:
        raise DatasetError(f"no committed episodes in the catalog under {home}")
    scoped = {s: profile.for_subtask(s) for s in subtasks}  # each subtask at its own image sizes
    by_size: dict[int, dict[str, EpisodeStreams]] = {}
    unreadable: dict[str, str] = {}
    if use_cache:
        remove_old_cache_files(home)  # once per corpus, not once per view size
    for size in sorted({p.view_size for p in scoped.values()}):
        by_size[size], bad = load_streams(home, records, size, use_cache=use_cache, progress=progress)
        unreadable.update(bad)
    if len(unreadable) == len(records):
        first = next(iter(unreadable.items()))
        raise DatasetError(f"none of the {len(records)} committed episodes is readable (first: {first[1]})")
    notes: list[str] = [f"{uid}: left out, unreadable: {why}" for uid, why in unreadable.items()]
    uid_list = [r.episode_uid for r in records if r.episode_uid not in unreadable]
    train_uids, val_uids = split_episodes(uid_list, profile.val_fraction, seed)
    train_uids, select_uids = hold_out(train_uids, select_split, len(uid_list), seed)
    held_out = set(select_uids)
    per_split: dict[str, dict[str, list[StepTable]]] = {s: {"train": [], "val": []} for s in subtasks}
    phases: dict[str, dict[str, list[np.ndarray]]] = {s: {"train": [], "val": []} for s in subtasks}
    known_flags: dict[str, dict[str, list[np.ndarray]]] = {s: {"train": [], "val": []} for s in subtasks}
    sources: dict[str, dict[str, str]] = {s: {} for s in subtasks}
    val_set = set(val_uids)
    targets = {s: profile.action_target(s) for s in subtasks}  # what each subtask's action nets learn
    for uid in (u for u in uid_list if u not in held_out):
        split = "val" if uid in val_set else "train"
        for subtask, spec in specs.items():
            streams = by_size[scoped[subtask].view_size][uid]
            table = episode_steps(streams, subtask, rate_hz=rate_hz, window=profile.wrench_window,
                                  history=profile.wrench_history, max_age_s=max_age_s,
                                  arm_mask=profile.arm_mask,
                                  goal_horizon_s=targets[subtask].goal_horizon_s)  # fmt: skip
            if table is None or not len(table):
                notes.append(f"{uid}: no {subtask} steps")
                continue
            phase, known, source = episode_phase(home, uid, table, labels, rate_hz, notes)
            moving = profile.idle.moving(table.action7)  # after labelling: labels index the whole table
            table, phase = table.take(moving), phase[moving]
            if spec.route == "dual" and not known:
                notes.append(f"{uid}: {subtask} left out, no global/local labels (see `m2r label`)")
                continue
            sources[subtask][uid] = source
            per_split[subtask][split].append(table)
            phases[subtask][split].append(phase)
            known_flags[subtask][split].append(np.full(len(table), known))
    for note in notes:
        log.info("%s", note)
    tables = {
        s: {k: concat(v, s, scoped[s].view_size, profile.wrench_rows) for k, v in d.items()}
        for s, d in per_split.items()
    }
    del by_size, per_split  # the decoded episodes at every size: the tables now hold what is used
    for s in subtasks:
        if not len(tables[s]["train"]):
            raise DatasetError(f"{s}: no training steps (episodes: {len(uid_list)}; {'; '.join(notes[-3:])})")
    fitted = fit_normalization({s: tables[s]["train"] for s in subtasks}, targets)
    if normalization is not None:  # keep the given stats wherever they cover a fitted one
        kept = {k: v for k, v in normalization.stats.items() if k in fitted.stats}
        normalization = Normalization({**fitted.stats, **kept})
    else:
        normalization = fitted
    train, val = {}, {}
    for s in subtasks:
        for split, out in (("train", train), ("val", val)):
            table = tables[s][split]
            if split == "val" and not len(table):
                out[s] = None
                continue
            phase = np.concatenate(phases[s][split])
            known = np.concatenate(known_flags[s][split])
            out[s] = StepDataset(
                table,
                normalization,
                scoped[s].fovea_size,
                phase,
                known,
                global_size=profile.global_size,
                target=targets[s],
            )
    used = {uid for s in subtasks for uid in sources[s]} | held_out  # the choice uses the held out
    return Corpus(
        home=home,
        profile=profile,
        rate_hz=rate_hz,
        ablation=ablation,
        labels=labels,
        episodes={r.episode_uid: r for r in records if r.episode_uid in used},
        train_uids=[u for u in train_uids if u in used],
        val_uids=[u for u in val_uids if u in used],
        select_uids=select_uids,
        train=train,
        val=val,
        normalization=normalization,
        label_sources=sources,
        notes=notes,
        seed=seed,
        unreadable=unreadable,
    )
