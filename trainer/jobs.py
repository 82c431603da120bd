"""One training job from recorded shards to a signed version: what `m2r train` and the retraining service
(trainer.service) run.

    outcome = run_training(TrainRequest(home, profile="cpu"))      # every rank under torchrun
    path = publish_outcome(outcome)                                # rank 0 only

The job builds the datasets (trainer.dataset.build), optionally starts from a parent version (fine-tuning:
the parent's weights for every network whose architecture is unchanged, and its normalisation stats),
trains every network (trainer.pipeline) with resumable checkpoints under M2R_HOME/runs/<run key>/ (the key
digests the request and the data, so re-running an interrupted job resumes it; the directory is removed
once the version is published), and adds the zero-motion baselines to the metrics.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from services.common.errors import ConfigError
from trainer import batch as K
from trainer import dist
from trainer.action_target import ActionTarget
from trainer.dataset.build import DEFAULT_RATE_HZ, Corpus, build_corpus
from trainer.dataset.torch_data import stat_name
from trainer.evaluate import ACTION_KINDS, baseline_metrics
from trainer.networks import network_record
from trainer.normalization import Normalization
from trainer.pipeline import TrainedPolicy, publish_policy, train_policy
from trainer.policy import image_sizes
from trainer.policy_spec import SUBTASKS, SubtaskSpec, subtask_spec
from trainer.profiles import Profile, get_profile
from trainer.registry import aliases, signing, store
from trainer.settings import SELECT_FROM, SELECT_STARTS, region_draws_fit
from trainer.twin_select import SCRATCH_POLICY, TwinScorer, candidate_profile, select_candidates

log = logging.getLogger("m2r.trainer.jobs")
WHOLE_VIEW_KINDS = ("gaze_mdn", "no_gaze")  # the nets that see the global view, not a fovea

RUNS_DIR = "runs"
DEFAULT_POLICY = "bottle-cap"


@dataclass
class TrainRequest:
    home: Path
    policy: str = DEFAULT_POLICY
    profile: str = "cpu"
    subtasks: tuple[str, ...] = SUBTASKS
    ablation: str = "none"
    epochs: int | None = None  # None: the profile's
    seed: int = 0
    rate_hz: float = DEFAULT_RATE_HZ
    labels: str = "auto"  # trainer.dataset.build.LABEL_MODES
    init_from: str = ""  # a version (v0003, latest, promoted) to fine-tune from; "" = from scratch
    episodes: list[str] | None = None  # only these uids (None: every committed episode)
    keep_checkpoints: bool = False
    progress: bool = True
    # trainer.twin_select: train the networks of `candidates_for` this many times (seeds seed + 1000·m) and
    # keep the set that succeeds most often in the twin from `select_trials` starts of the selection split
    # (`select_split` of the episodes, held out of training and validation; 0: training episodes)
    candidates: int = 1
    select_trials: int = 20
    select_split: float = 0.0  # only with candidates > 1: one set trains on every non-validation episode
    candidates_for: tuple[str, ...] = ()  # the subtasks trained as candidates (empty: all of `subtasks`)
    keep_best: int = 1  # the best this many candidates together, kept when they beat the best one alone
    # "start": a candidate runs from the episode's start behind the sets kept for the subtasks before it;
    # "handover": from the demonstration's hand-over to its subtask (trainer.settings.SELECT_FROM)
    select_from: str = SELECT_FROM[0]
    # "episodes": the trials start from the selection split's episodes (training's without one); "region":
    # from fresh draws from the bottle region, so nothing is held out (trainer.settings.SELECT_STARTS)
    select_starts: str = SELECT_STARTS[0]

    def held_out_share(self) -> float:
        """The share of episodes kept out of training for the choice (none without a choice or on region
        draws)."""
        return self.select_split if self.candidates > 1 and self.select_starts == "episodes" else 0.0


@dataclass
class Parent:
    version: str
    weights: dict[str, dict[str, torch.Tensor]]  # compatible networks only
    normalization: Normalization
    skipped: list[str] = field(default_factory=list)  # networks trained from scratch (changed or new)


@dataclass
class TrainOutcome:
    request: TrainRequest
    profile: Profile
    corpus: Corpus
    trained: TrainedPolicy
    metrics: dict[str, float]
    parent: Parent | None
    run_dir: Path
    elapsed_s: float


def load_parent(home: Path, policy: str, name: str, profile: Profile, specs: list[SubtaskSpec]) -> Parent:
    """The version to fine-tune from: its weights for each network whose kind and config equal what this
    profile builds (others start fresh), and its normalisation stats. A subtask whose gripper target
    changed (trainer.action_target) starts its action nets and its action stats fresh; one whose view
    changed size (Profile.subtask_views) starts the nets that read its foveae fresh."""
    root = store.models_root(home)
    version = aliases.resolve(root, policy, name)
    loaded = store.load_version(store.policy_dir(root, policy) / version, signing.trusted_keys(home / "keys"))
    routes = loaded.config.get("subtasks", {})
    retargeted = {
        s.subtask
        for s in specs
        if ActionTarget.from_config(routes.get(s.subtask, {})).learnt
        != profile.action_target(s.subtask).learnt
    }
    # the nets that read a subtask's foveae start fresh when its view changed size: they saw the scene at
    # another scale (the gaze MDN sees the global view, whose size is the profile's)
    rescaled = {
        s.subtask
        for s in specs
        if image_sizes(loaded.config, s.subtask)[0] != profile.for_subtask(s.subtask).view_size
    }
    weights, skipped = {}, []
    for spec in specs:
        held = len(routes.get(spec.subtask, {}).get("members") or [None])
        if held > profile.members(spec.subtask):
            log.warning(
                "%s holds an ensemble of %d for %s; fine-tuning trains its first %d (the best in the twin)",
                version,
                held,
                spec.subtask,
                profile.members(spec.subtask),
            )
        built = spec.build(profile).items()
        for member, (role, net) in itertools.product(range(profile.members(spec.subtask)), built):
            net_name = spec.network_name(role, member)
            record = loaded.config["networks"].get(net_name)
            fresh = network_record(net)
            same = record is not None and {k: record[k] for k in ("kind", "config")} == json.loads(
                json.dumps(fresh)
            )
            if (
                same
                and not (spec.subtask in retargeted and net.kind in ACTION_KINDS)
                and not (spec.subtask in rescaled and net.kind not in WHOLE_VIEW_KINDS)
            ):
                weights[net_name] = loaded.weights[net_name]
            else:
                skipped.append(net_name)
    stats = Normalization.from_dict(loaded.normalization).stats
    kept = {k: v for k, v in stats.items() if k not in {stat_name(s, K.ACTION) for s in retargeted}}
    return Parent(version, weights, Normalization(kept), skipped)


def run_key(request: TrainRequest, corpus: Corpus, parent: Parent | None) -> str:
    """A digest of everything that decides the trained weights: request, data, labels, parent."""
    h = hashlib.sha256()
    # the choice among trained candidates (select_trials, keep_best, select_from, select_starts) does not
    # change them: a run kept with --keep-checkpoints can be chosen from again without training;
    # select_split counts through the episodes it holds out (none: the key it had before there was one)
    unused = ("home", "progress", "keep_checkpoints", "select_trials", "keep_best", "select_from")
    unused += ("select_starts", "select_split")
    fields = {k: v for k, v in asdict(request).items() if k not in unused}
    fields["episodes"] = sorted(corpus.episodes)
    if corpus.select_uids:
        fields["held_out"] = sorted(corpus.select_uids)
    fields["shards"] = sorted(r.sha256 for r in corpus.episodes.values())
    fields["parent"] = parent.version if parent else ""
    fields["profile_settings"] = asdict(corpus.profile)  # a profile whose sizes changed is another run
    h.update(json.dumps(fields, sort_keys=True, default=str).encode())
    for s in corpus.subtasks:
        for ds in (corpus.train[s], corpus.val[s]):
            if ds is not None:
                h.update(ds.phase.numpy().tobytes())
    return h.hexdigest()[:16]


def run_training(request: TrainRequest) -> TrainOutcome:
    """Build the datasets and train (every rank of a torchrun job calls this; rank 0 decodes first)."""
    t0 = time.perf_counter()
    home = Path(request.home)
    overrides = {"epochs": request.epochs} if request.epochs is not None else {}
    profile = get_profile(request.profile, **overrides)
    chosen = tuple(s for s in request.subtasks if s in (request.candidates_for or request.subtasks))
    if request.candidates > 1 and not chosen:
        raise ConfigError(f"none of {', '.join(request.candidates_for)} is trained here")
    training_profile = candidate_profile(profile, chosen, request.candidates)
    specs = [subtask_spec(s, request.ablation) for s in request.subtasks]
    env = dist.init()
    if request.candidates > 1 and env.world_size > 1:
        raise ConfigError("candidates are chosen in one process; run without torchrun")
    if not 1 <= request.keep_best <= request.candidates:
        raise ConfigError(
            f"--keep-best must be between 1 and --candidates ({request.candidates}), got {request.keep_best}"
        )
    if request.select_from not in SELECT_FROM:
        raise ConfigError(f"select_from {request.select_from!r}: one of {', '.join(SELECT_FROM)}")
    if request.select_starts not in SELECT_STARTS:
        raise ConfigError(f"select_starts {request.select_starts!r}: one of {', '.join(SELECT_STARTS)}")
    if not region_draws_fit(request.candidates, request.select_starts, request.select_from, request.subtasks):
        raise ConfigError(
            "candidates chosen on region draws run from the task's start, behind the kept sets "
            f"(--select-from start, with {SUBTASKS[0]} trained too): a draw has no demonstration to hand over"
        )
    if request.candidates > 1 and request.init_from:
        raise ConfigError("candidates train from scratch; fine-tuning (init_from) trains one set")
    parent = None
    if request.init_from:
        parent = load_parent(home, request.policy, request.init_from, profile, specs)
        if parent.skipped:
            log.info("fine-tuning from %s; from scratch: %s", parent.version, ", ".join(parent.skipped))

    def build() -> Corpus:
        return build_corpus(
            home,
            profile,
            request.subtasks,
            ablation=request.ablation,
            rate_hz=request.rate_hz,
            labels=request.labels,
            seed=request.seed,
            uids=request.episodes,
            normalization=parent.normalization if parent else None,
            progress=request.progress and env.is_main,
            select_split=request.held_out_share(),
        )

    if env.is_main:  # rank 0 fills the decode cache; the others then read it
        corpus = build()
        dist.barrier()
    else:
        dist.barrier()
        corpus = build()
    run_dir = home / RUNS_DIR / f"{request.policy}-{run_key(request, corpus, parent)}"
    trained = train_policy(
        corpus.subtask_data(),
        training_profile,
        ablation=request.ablation,
        seed=request.seed,
        checkpoint_root=run_dir,
        init_from=parent.weights if parent else None,
        progress=request.progress,
    )
    if request.candidates > 1:
        scorer = TwinScorer(
            corpus,
            run_dir / SCRATCH_POLICY,
            trials=request.select_trials,
            seed=request.seed,
            starts=request.select_starts,
            progress=request.progress,
        )
        trained = select_candidates(
            trained,
            profile,
            request.candidates,
            scorer,
            chosen,
            request.keep_best,
            chain=request.select_from == "start",
        )
    baselines = baseline_metrics(trained.specs, corpus.subtask_data(), trained.networks)
    metrics = {**trained.metrics, **baselines}
    trained.metrics = metrics
    return TrainOutcome(request, profile, corpus, trained, metrics, parent, run_dir, time.perf_counter() - t0)


def publish_outcome(outcome: TrainOutcome) -> Path:
    """Write the trained policy as a new signed version (rank 0 only); removes the run's checkpoints."""
    req = outcome.request
    path = publish_policy(
        outcome.trained,
        Path(req.home),
        req.policy,
        normalization=outcome.corpus.normalization.to_dict(),
        provenance=outcome.corpus.provenance(parent_version=outcome.parent.version if outcome.parent else ""),
        dataset=outcome.corpus.description(req.seed),
    )
    if not req.keep_checkpoints:
        shutil.rmtree(outcome.run_dir, ignore_errors=True)
    return path


def metric_rows(metrics: dict[str, float]) -> list[dict]:
    """One row per network: its validation (or training) loss next to the baselines, for printing."""
    rows: dict[str, dict] = {}
    for key, value in metrics.items():
        name, _, metric = key.partition("/")
        if name.endswith(".select"):  # the candidates' counts (trainer.twin_select), not a network
            continue
        rows.setdefault(name, {"network": name})[metric] = value
    out = []
    for name, row in rows.items():
        split = "val" if "val_loss" in row else "train"
        entry = {"network": name, "split": split, "loss": row.get(f"{split}_loss")}
        for metric in ("zero_motion_loss", "mean_action_loss", "nll", "mse", "err_px", "accuracy", "bce"):
            if f"{split}_{metric}" in row:
                entry[metric] = row[f"{split}_{metric}"]
        if "best_epoch" in row:
            entry["best_epoch"] = int(row["best_epoch"])
        out.append(entry)
    return out
