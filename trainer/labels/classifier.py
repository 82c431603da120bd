"""The labelling classifier: trained on hand-marked GraspCap episodes, it labels the others (paper, Sec.
"Demonstration data generation"). It is the policy's global/local classifier network
(trainer.networks.classifier) on the stereo fovea around the recorded gaze.

    M2R_HOME/labels/classifier/classifier.safetensors   weights
    M2R_HOME/labels/classifier/classifier.json          {"format", "network": {kind, config}, "profile",
                                                         "rate_hz", "trained_on": [uids], "metrics", ...}

    train_classifier(home, profile)  → ClassifierInfo      (manual label files only)
    auto_label(home)                 → [AutoLabelResult]   (every GraspCap episode without a manual mark)
    review(home)                     → [ReviewRow]         (auto labels that switch local → global)
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import safetensors.torch
import torch

from services.ingest.catalog import EpisodeRecord
from trainer.dataset.build import catalog_episodes, split_episodes
from trainer.dataset.episode import DatasetError, load_episode
from trainer.dataset.steps import StepTable, concat, episode_steps
from trainer.dataset.torch_data import StepDataset, fit_normalization
from trainer.fsutil import atomic_write_bytes
from trainer.labels.store import (
    LABELLED_SUBTASK,
    EpisodeLabels,
    labels_dir,
    list_labels,
    read_labels,
    transitions,
    write_labels,
)
from trainer.loop import LoopConfig, seed_everything, train
from trainer.networks import build_network, network_record
from trainer.profiles import Profile, get_profile

log = logging.getLogger("m2r.trainer.labels")

FORMAT = "m2r.label-classifier/1"
WEIGHTS = "classifier.safetensors"
META = "classifier.json"
THRESHOLD = 0.5  # p(local) above which a step is labelled local


def classifier_dir(home: Path) -> Path:
    return labels_dir(home) / "classifier"


def episode_table(home: Path, record: EpisodeRecord, profile: Profile, rate_hz: float) -> StepTable | None:
    """The episode's GraspCap steps (None when it has no GraspCap span), at the profile's GraspCap views."""
    profile = profile.for_subtask(LABELLED_SUBTASK)
    ep = load_episode(home, record, profile.view_size)
    table = episode_steps(ep, LABELLED_SUBTASK, rate_hz=rate_hz, window=profile.wrench_window)
    return table if table is not None and len(table) else None


def _dataset(tables: list[StepTable], phases: list[np.ndarray], profile: Profile) -> StepDataset:
    profile = profile.for_subtask(LABELLED_SUBTASK)
    table = concat(tables, LABELLED_SUBTASK, profile.view_size, profile.wrench_window)
    norm = fit_normalization({LABELLED_SUBTASK: table})  # unused by the classifier (fovea only)
    phases_all, known = np.concatenate(phases), np.ones(len(table), bool)
    return StepDataset(table, norm, profile.fovea_size, phases_all, known, global_size=profile.global_size)


@dataclass
class ClassifierInfo:
    path: Path
    profile: str
    rate_hz: float
    trained_on: list[str]
    validated_on: list[str]
    metrics: dict[str, float]
    steps: int

    def to_dict(self) -> dict:
        return {**self.__dict__, "path": str(self.path)}


def train_classifier(
    home: Path,
    profile: Profile,
    *,
    rate_hz: float = 10.0,
    seed: int = 0,
    progress: bool = False,
) -> ClassifierInfo:
    """Train on every episode with a manual label file; validate on a 10 % episode split when ≥ 2."""
    home = Path(home)
    manual = {u: lb for u, lb in list_labels(home).items() if lb.source == "manual"}
    if not manual:
        raise DatasetError(f"no manual labels under {labels_dir(home)}: mark some with `m2r label mark`")
    records = catalog_episodes(home, manual)
    tables, phases, uids = {}, {}, []
    for record in records:
        uid = record.episode_uid
        table = episode_table(home, record, profile, rate_hz)
        lb = manual[uid]
        if table is None or lb.steps != len(table) or abs(lb.rate_hz - rate_hz) > 1e-9:
            n = 0 if table is None else len(table)
            log.warning("%s: manual labels (%d steps at %g Hz) do not fit its %d steps at %g Hz; skipped",
                        uid, lb.steps, lb.rate_hz, n, rate_hz)  # fmt: skip
            continue
        tables[uid], phases[uid] = table, np.asarray(lb.phase, np.float32)
        uids.append(uid)
    if not uids:
        raise DatasetError("no manually labelled episode fits its GraspCap steps; re-mark them")
    train_uids, val_uids = split_episodes(uids, profile.val_fraction, seed) if len(uids) >= 3 else (uids, [])
    train_set = _dataset([tables[u] for u in train_uids], [phases[u] for u in train_uids], profile)
    val_set = (
        _dataset([tables[u] for u in val_uids], [phases[u] for u in val_uids], profile) if val_uids else None
    )
    seed_everything(seed)
    net = build_network("classifier", profile.network_config("classifier", subtask=LABELLED_SUBTASK))
    cfg = LoopConfig(
        epochs=profile.epochs,
        lr=profile.lr,
        weight_decay=profile.weight_decay,
        batch_size=profile.batch_size,
        seed=seed,
        progress=progress,
        name="label-classifier",
    )
    result = train(net, train_set, val_set, cfg)
    net.load_state_dict(result.best_state)
    best = result.history[result.best_epoch - 1] if result.history else {}
    metrics = {k.replace("/", "_"): float(v) for k, v in best.items() if k.startswith(("train/", "val/"))}
    out = classifier_dir(home)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    atomic_write_bytes(out / WEIGHTS, safetensors.torch.save(state))
    meta = {
        "format": FORMAT,
        "network": network_record(net),
        "profile": profile.name,
        "view_size": profile.for_subtask(LABELLED_SUBTASK).view_size,  # the foveae's scale, with their size
        "rate_hz": rate_hz,
        "trained_on": train_uids,
        "validated_on": val_uids,
        "metrics": metrics,
        "steps": len(train_set),
        "created_wall_ns": time.time_ns(),
    }
    atomic_write_bytes(out / META, (json.dumps(meta, indent=1) + "\n").encode())
    return ClassifierInfo(out, profile.name, rate_hz, train_uids, val_uids, metrics, len(train_set))


def load_classifier(home: Path) -> tuple[torch.nn.Module, dict]:
    d = classifier_dir(home)
    try:
        meta = json.loads((d / META).read_bytes())
    except FileNotFoundError:
        raise DatasetError(f"no label classifier under {d}: run `m2r label train` first") from None
    except ValueError as e:
        raise DatasetError(f"{d / META}: not JSON: {e}") from None
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{d / META}: format {meta.get('format')!r} is not {FORMAT!r}")
    net = build_network(meta["network"]["kind"], meta["network"]["config"])
    net.load_state_dict(safetensors.torch.load_file(d / WEIGHTS), strict=True)
    return net.eval(), meta


def _check_sizes(home: Path, net: torch.nn.Module, meta: dict, profile: Profile) -> None:
    """Refuse a classifier whose foveae are not the ones its profile cuts now: another size, or the same
    size cut from a view of another size (another scale, which the network would take without an error).
    A classifier from before the view size was recorded is checked by its fovea size alone."""
    trained = (meta.get("view_size"), net.config.fovea_size)
    if trained[0] is None:
        log.warning("the label classifier under %s does not say its view size; its foveae are checked by "
                    "size alone", classifier_dir(home))  # fmt: skip
        trained = (profile.view_size, trained[1])
    now = (profile.view_size, profile.fovea_size)
    if trained != now:
        raise DatasetError(
            f"the label classifier under {classifier_dir(home)} takes {trained[1]} px foveae of a "
            f"{trained[0]} px view; profile {profile.name!r} cuts {now[1]} px foveae of a {now[0]} px view "
            "now: run `m2r label train` again"
        )


@dataclass
class AutoLabelResult:
    episode_uid: str
    steps: int
    local_steps: int
    global_to_local: int
    local_to_global: int
    truth_agreement: float | None = None  # fraction of steps equal to the sim ground truth, when known
    skipped: str = ""  # why the episode was not labelled


@torch.no_grad()
def auto_label(home: Path, *, replace_auto: bool = True, batch_size: int = 256) -> list[AutoLabelResult]:
    """Label every GraspCap episode that has no manual labels with the trained classifier (auto label
    files are replaced unless replace_auto is False)."""
    home = Path(home)
    net, meta = load_classifier(home)
    profile = get_profile(meta["profile"])
    _check_sizes(home, net, meta, profile.for_subtask(LABELLED_SUBTASK))
    rate_hz = float(meta["rate_hz"])
    classifier = {k: meta[k] for k in ("profile", "rate_hz", "created_wall_ns", "trained_on")}
    results = []
    for record in catalog_episodes(home):
        uid = record.episode_uid
        existing = read_labels(home, uid)
        if existing is not None and (existing.source == "manual" or not replace_auto):
            results.append(AutoLabelResult(uid, existing.steps, sum(existing.phase), 0, 0,
                                           skipped=f"has {existing.source} labels"))  # fmt: skip
            continue
        table = episode_table(home, record, profile, rate_hz)
        if table is None:
            results.append(AutoLabelResult(uid, 0, 0, 0, 0, skipped="no GraspCap steps"))
            continue
        ds = _dataset([table], [np.zeros(len(table), np.float32)], profile)
        p = torch.cat(
            [
                torch.sigmoid(net(ds.fovea[i : i + batch_size].float() / 255.0))
                for i in range(0, len(ds), batch_size)
            ]
        ).numpy()
        phase = (p > THRESHOLD).astype(int)
        write_labels(
            home,
            EpisodeLabels(
                episode_uid=uid,
                source="auto",
                rate_hz=rate_hz,
                phase=phase.tolist(),
                first_step_mono_ns=int(table.t_ns[0]),
                p_local=[round(float(x), 4) for x in p],
                classifier=classifier,
            ),
        )
        g2l, l2g = transitions(phase)
        known = table.truth >= 0
        agreement = float((phase[known] == table.truth[known]).mean()) if known.all() else None
        results.append(AutoLabelResult(uid, len(phase), int(phase.sum()), g2l, l2g, agreement))
    return results


@dataclass
class ReviewRow:
    episode_uid: str
    steps: int
    global_to_local: int
    local_to_global: int
    switch_steps: list[int] = field(default_factory=list)  # steps where local turns global


def review(home: Path, *, min_local_to_global: int = 1) -> list[ReviewRow]:
    """Auto-labelled episodes whose labels switch local → global at least `min_local_to_global` times:
    the paper re-annotates every episode with more than one transition, i.e. any local → global switch
    (the one expected transition is global → local)."""
    rows = []
    for uid, lb in list_labels(home).items():
        if lb.source != "auto":
            continue
        g2l, l2g = transitions(lb.phase)
        if l2g >= min_local_to_global:
            p = np.asarray(lb.phase)
            switches = (np.flatnonzero(np.diff(p) == -1) + 1).tolist()
            rows.append(ReviewRow(uid, lb.steps, g2l, l2g, switches))
    return sorted(rows, key=lambda r: (-r.local_to_global, r.episode_uid))
