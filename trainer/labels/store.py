"""Global/local label files of the labelling workflow: M2R_HOME/labels/<episode uid>.json, one per episode.

    {"format": "m2r.labels/1", "episode_uid": "...", "subtask": "GraspCap", "source": "manual" | "auto",
     "rate_hz": 10.0, "steps": 57, "first_step_mono_ns": 3130000000,
     "phase": [0, 0, ..., 1, 1],          one per step of the episode's GraspCap table (1 = local action)
     "switch_step": 31,                   manual marks: the first local step (phase = step >= switch_step)
     "p_local": [0.02, ...],              auto labels: the classifier's probability per step
     "classifier": {...},                 auto labels: which classifier wrote them
     "written_wall_ns": ...}

Steps are those of trainer.dataset.steps at `rate_hz`: step i is the i-th instant of the episode's
GraspCap table. A file whose rate or step count does not match the table it is applied to is ignored with
a warning (the episode then counts as unlabelled). Files are replaced atomically; an auto label never
replaces a manual one (a manual mark always replaces whatever was there).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from services.common.keys import KeySpaceError, check_name
from trainer.dataset.episode import DatasetError
from trainer.fsutil import atomic_write_bytes

FORMAT = "m2r.labels/1"
LABELS_DIR = "labels"
LABELLED_SUBTASK = "GraspCap"  # the paper annotates global/local in GraspCap only
Source = Literal["manual", "auto"]


@dataclass
class EpisodeLabels:
    episode_uid: str
    source: Source
    rate_hz: float
    phase: list[int]
    first_step_mono_ns: int = 0
    subtask: str = LABELLED_SUBTASK
    switch_step: int | None = None
    p_local: list[float] | None = None
    classifier: dict[str, Any] | None = None
    written_wall_ns: int = field(default_factory=time.time_ns)

    @property
    def steps(self) -> int:
        return len(self.phase)

    def to_dict(self) -> dict[str, Any]:
        d = {"format": FORMAT, **asdict(self), "steps": self.steps}
        return {k: v for k, v in d.items() if v is not None}

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str) -> EpisodeLabels:
        if data.get("format") != FORMAT:
            raise DatasetError(f"{where}: format {data.get('format')!r} is not {FORMAT!r}")
        try:
            labels = cls(
                episode_uid=str(data["episode_uid"]),
                source=data["source"],
                rate_hz=float(data["rate_hz"]),
                phase=[int(p) for p in data["phase"]],
                first_step_mono_ns=int(data.get("first_step_mono_ns", 0)),
                subtask=str(data.get("subtask", LABELLED_SUBTASK)),
                switch_step=None if data.get("switch_step") is None else int(data["switch_step"]),
                p_local=None if data.get("p_local") is None else [float(p) for p in data["p_local"]],
                classifier=data.get("classifier"),
                written_wall_ns=int(data.get("written_wall_ns", 0)),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{where}: malformed label file: {e!r}") from None
        if labels.source not in ("manual", "auto") or any(p not in (0, 1) for p in labels.phase):
            raise DatasetError(f"{where}: source must be manual|auto and every phase 0 or 1")
        if data.get("steps", labels.steps) != labels.steps:
            raise DatasetError(f"{where}: 'steps' is {data['steps']} but 'phase' has {labels.steps} entries")
        return labels


def labels_dir(home: Path) -> Path:
    return Path(home) / LABELS_DIR


def label_path(home: Path, episode_uid: str) -> Path:
    try:
        check_name("episode uid", episode_uid)
    except KeySpaceError as e:
        raise DatasetError(str(e)) from None
    return labels_dir(home) / f"{episode_uid}.json"


def read_labels(home: Path, episode_uid: str) -> EpisodeLabels | None:
    path = label_path(home, episode_uid)
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        return None
    except ValueError as e:
        raise DatasetError(f"{path}: not JSON: {e}") from None
    labels = EpisodeLabels.from_dict(data, str(path))
    if labels.episode_uid != episode_uid:
        raise DatasetError(f"{path}: labels are for episode {labels.episode_uid}")
    return labels


def write_labels(home: Path, labels: EpisodeLabels, *, replace_manual: bool = False) -> Path:
    """Write (replace) an episode's labels; an auto label does not replace a manual one unless asked."""
    path = label_path(home, labels.episode_uid)
    if labels.source == "auto" and not replace_manual:
        existing = read_labels(home, labels.episode_uid)
        if existing is not None and existing.source == "manual":
            raise DatasetError(f"{path}: holds manual labels; an auto label does not replace them")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(labels.to_dict(), indent=1) + "\n").encode())
    return path


def list_labels(home: Path) -> dict[str, EpisodeLabels]:
    """uid → labels of every label file (malformed ones raise, naming the file)."""
    d = labels_dir(home)
    if not d.is_dir():
        return {}
    out = {}
    for path in sorted(d.glob("*.json")):
        labels = read_labels(home, path.stem)
        if labels is not None:
            out[path.stem] = labels
    return out


def transitions(phase) -> tuple[int, int]:
    """(global→local, local→global) switches in a step sequence."""
    p = np.asarray(phase, dtype=np.int8)
    if p.size < 2:
        return 0, 0
    d = np.diff(p)
    return int((d == 1).sum()), int((d == -1).sum())


def phase_from_switch(steps: int, switch_step: int) -> list[int]:
    """Manual mark: global before `switch_step`, local from it on (switch_step = steps: all global)."""
    if not 0 <= switch_step <= steps:
        raise DatasetError(f"switch step {switch_step} is outside the episode's 0..{steps} steps")
    return [1 if i >= switch_step else 0 for i in range(steps)]
