"""A subtask's steps as a torch Dataset in the batch contract (trainer.batch), normalised.

Images stay uint8 in memory (the global views once per stereo frame, the foveae once per step, cropped
around the recorded gaze from the table's views, which may be sharper than the global views: the
subtask's view_size, Profile.for_subtask) and leave as uint8: trainer.batch.to_model makes float32 in
[0, 1] of the ones a network reads, on its device; state, action and wrench are normalised once at
construction with the stats named "<subtask>/state", "<subtask>/action", "<subtask>/wrench".
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from services.kinematics.state import encode10
from trainer import batch as K
from trainer.action_target import ActionTarget, goal_offsets
from trainer.dataset.augment import GazeViews, StateNoise
from trainer.dataset.steps import StepTable
from trainer.networks.foveation import foveate, global_from_view
from trainer.normalization import Normalization

NORMALISED = (K.STATE, K.ACTION, K.WRENCH)
_FOVEATE_CHUNK = 512


def stat_name(subtask: str, key: str) -> str:
    """The normalisation stat of `key` for one subtask (trainer.policy reads the same names)."""
    return f"{subtask}/{key}"


def resolve_stat(normalization: Normalization, subtask: str, key: str) -> str:
    """The subtask's own stat when there is one, else the policy-wide `key` (older versions)."""
    scoped = stat_name(subtask, key)
    return scoped if scoped in normalization.stats or key not in normalization.stats else key


# The smallest spread a state feature is normalised by (encode10's order: xyz m, sin/cos of 3 angles,
# gripper m). A subtask holds some angles almost still, and dividing by their own spread turns a twitch into
# a huge input: GraspBottle's sin(roll) varied by 3e-5 over the demonstrations, so the robot's 0.01 rad of
# orientation error there read as ~2 standard deviations, 0.1 rad as 20, and the closed loop ran away.
# With the floor, 0.1 of sin/cos (~6°), 1 cm or 5 mm of opening is one standard deviation at most.
STATE_MIN_STD = np.array([0.01] * 3 + [0.1] * 6 + [0.005])


def fit_normalization(
    tables: dict[str, StepTable], targets: dict[str, ActionTarget] | None = None
) -> Normalization:
    """Per-subtask stats of state (encode10), action (what the nets learn: `targets` per subtask,
    trainer.action_target; the paper's Δ by default) and wrench, from (training) tables."""
    arrays, floors = {}, {}
    for subtask, table in tables.items():
        if not len(table):
            continue
        arrays[stat_name(subtask, K.STATE)] = encode10(table.state7)
        floors[stat_name(subtask, K.STATE)] = STATE_MIN_STD
        target = (targets or {}).get(subtask, ActionTarget())
        arrays[stat_name(subtask, K.ACTION)] = target.network_target(table.state7, table.action7, table.goal7)
        arrays[stat_name(subtask, K.WRENCH)] = table.wrench.reshape(-1, table.wrench.shape[-1])
    return Normalization.fit(arrays, floors)


class StepDataset(Dataset):
    """One subtask's steps; `phase` is (N,) float32 (1 local, 0 global), `phase_known` (N,) bool;
    `global_size` the global views' side (the table's view size when None; else a divisor of it);
    `target` what the action nets learn (trainer.action_target)."""

    def __init__(
        self,
        table: StepTable,
        normalization: Normalization,
        fovea_size: int,
        phase: np.ndarray | None = None,
        phase_known: np.ndarray | None = None,
        *,
        global_size: int | None = None,
        target: ActionTarget | None = None,
    ) -> None:
        n = len(table)
        self.table = table
        self.target = target or ActionTarget()
        self.subtask = table.subtask
        self.normalization = normalization
        self.fovea_size = fovea_size
        self.views = torch.from_numpy(np.ascontiguousarray(table.frames))  # (S, E, 3, V, V) uint8
        self.global_size = int(self.views.shape[-1] if global_size is None else global_size)
        self.frames = self._global_frames()  # (S, E, 3, G, G) uint8
        self.frame_index = torch.from_numpy(table.frame_index)
        self.gaze = torch.from_numpy(np.ascontiguousarray(table.gaze, dtype=np.float32))

        def norm(key: str, x: np.ndarray) -> torch.Tensor:
            t = torch.as_tensor(np.asarray(x), dtype=torch.float64)
            return (
                normalization.normalize(resolve_stat(normalization, self.subtask, key), t)
                .to(torch.float32)
                .contiguous()
            )

        self.state = norm(K.STATE, encode10(table.state7) if n else np.zeros((0, K.STATE_DIM)))
        target = (
            self.target.network_target(table.state7, table.action7, table.goal7)
            if n
            else np.zeros((0, K.ACTION_DIM))
        )
        self.action = norm(K.ACTION, target)
        self.wrench = norm(K.WRENCH, table.wrench)
        ph = np.zeros(n, np.float32) if phase is None else np.asarray(phase, np.float32)
        self.phase = torch.from_numpy(ph.copy())
        known = np.zeros(n, bool) if phase_known is None else np.asarray(phase_known, bool)
        self.phase_known = torch.from_numpy(known.copy())
        self.fovea = self._foveae()

    def _global_frames(self) -> torch.Tensor:
        """The views at global_size, uint8 (the views themselves when the sizes agree)."""
        if self.global_size == self.views.shape[-1]:
            return self.views
        out = torch.empty((*self.views.shape[:3], self.global_size, self.global_size), dtype=torch.uint8)
        for lo in range(0, len(self.views), _FOVEATE_CHUNK):
            hi = min(len(self.views), lo + _FOVEATE_CHUNK)
            small = global_from_view(self.views[lo:hi].to(torch.float32), self.global_size)
            out[lo:hi] = small.round_().clamp_(0, 255).to(torch.uint8)
        return out

    def _foveae(self) -> torch.Tensor:
        """(N, E, 3, F, F) uint8 crops around each step's recorded gaze, from the views."""
        n, v = len(self), self.views.shape[-1]
        out = torch.empty((n, self.views.shape[1], 3, self.fovea_size, self.fovea_size), dtype=torch.uint8)
        if v < self.fovea_size:
            raise ValueError(f"fovea {self.fovea_size} px is larger than the {v} px view")
        for lo in range(0, n, _FOVEATE_CHUNK):
            hi = min(n, lo + _FOVEATE_CHUNK)
            out[lo:hi] = foveate(self.views[self.frame_index[lo:hi]], self.gaze[lo:hi], self.fovea_size)
        return out

    def renormalized(self, normalization: Normalization) -> StepDataset:
        """The same steps normalised with other stats (e.g. a parent version's)."""
        return StepDataset(
            self.table,
            normalization,
            self.fovea_size,
            self.phase.numpy(),
            self.phase_known.numpy(),
            global_size=self.global_size,
            target=self.target,
        )

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return self._rows(i)

    def __getitems__(self, indices) -> dict[str, torch.Tensor]:
        """A whole batch in one go, equal to collating the items (torch's DataLoader calls this with a
        batch's indices; trainer.loop's collate passes the dict through): one gather per tensor instead of
        per-item indexing, float conversion and stacking."""
        return self._rows(torch.as_tensor(indices, dtype=torch.long))

    def _rows(self, i: int | torch.Tensor) -> dict[str, torch.Tensor]:
        return {
            K.GLOBAL_VIEW: self.frames[self.frame_index[i]],  # uint8 (trainer.batch.to_model)
            K.FOVEA: self.fovea[i],
            K.GAZE: self.gaze[i],
            K.STATE: self.state[i],
            K.WRENCH: self.wrench[i],
            K.ACTION: self.action[i],
            K.PHASE: self.phase[i],
        }

    def zero_motion_loss(self, indices: torch.Tensor | None = None) -> float:
        """The ℓ2 loss (mean over steps and the 7 action dims, normalised units, as the action nets'
        loss) of predicting "no motion" (a raw Δ state of 0; a gripper target: the opening held; a goal:
        here) for these steps."""
        a = self.action if indices is None else self.action[indices]
        if not len(a):
            return float("nan")
        rows = np.arange(len(self)) if indices is None else np.asarray(indices, dtype=np.int64)
        zeros = np.zeros((len(rows), K.ACTION_DIM))
        still = self.target.network_target(self.table.state7[rows], zeros, zeros)
        zero = self.normalization.normalize(
            resolve_stat(self.normalization, self.subtask, K.ACTION), torch.from_numpy(still)
        ).to(torch.float32)
        return float(((a - zero) ** 2).mean())

    def mean_action_loss(self, indices: torch.Tensor | None = None) -> float:
        """The same loss of predicting the training split's mean action (0 in normalised units)."""
        a = self.action if indices is None else self.action[indices]
        return float((a**2).mean()) if len(a) else float("nan")


class NoisyStates(Dataset):
    """A StepDataset whose state input is perturbed on a fraction of the steps, each with the corrective
    target to the demonstrated next state (trainer.dataset.augment.StateNoise). Only for networks that
    read the state; a fresh draw every time a step is read, seeded."""

    def __init__(self, base: StepDataset, noise: StateNoise, seed: int = 0) -> None:
        self.base = base
        self.noise = noise
        self.rng = np.random.default_rng([seed, 7])
        self.phase = base.phase  # trainer.pipeline.select_steps splits by it
        self.sigma7 = noise.sigma7(base.table.action7)
        norm, subtask = base.normalization, base.subtask
        self._state_stat = resolve_stat(norm, subtask, K.STATE)
        self._action_stat = resolve_stat(norm, subtask, K.ACTION)

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return self._perturbed(self.base[i], i)

    def __getitems__(self, indices) -> dict[str, torch.Tensor]:
        return self._perturbed(self.base.__getitems__(indices), np.asarray(indices, dtype=np.int64))

    def _perturbed(self, batch: dict[str, torch.Tensor], rows) -> dict[str, torch.Tensor]:
        table, norm = self.base.table, self.base.normalization
        state7, action7 = self.noise.perturb(table.state7[rows], table.action7[rows], self.sigma7, self.rng)
        goal7 = goal_offsets(state7, table.state7[rows] + table.goal7[rows])  # the same goal, from there
        batch[K.STATE] = norm.normalize(self._state_stat, torch.from_numpy(encode10(state7))).to(
            torch.float32
        )
        target = self.base.target.network_target(state7, action7, goal7)  # the gripper's: the same opening
        batch[K.ACTION] = norm.normalize(self._action_stat, torch.from_numpy(target)).to(torch.float32)
        return batch


class AugmentedGazeViews(Dataset):
    """A StepDataset whose global views and gaze targets go through trainer.dataset.augment.GazeViews:
    for the gaze MDN only; a fresh draw every time a step is read, seeded."""

    def __init__(self, base: StepDataset, augment: GazeViews, seed: int = 0) -> None:
        self.base = base
        self.augment = augment
        self.generator = torch.Generator().manual_seed(seed * 1_000_003 + 11)
        self.phase = base.phase  # trainer.pipeline.select_steps splits by it

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        batch = self.__getitems__([i])
        return {k: v[0] for k, v in batch.items()}

    def __getitems__(self, indices) -> dict[str, torch.Tensor]:
        batch = self.base.__getitems__(indices)
        views = K.to_model({K.GLOBAL_VIEW: batch[K.GLOBAL_VIEW]}, "cpu")[K.GLOBAL_VIEW]  # float in [0, 1]
        batch[K.GLOBAL_VIEW], batch[K.GAZE] = self.augment.apply(views, batch[K.GAZE], self.generator)
        return batch
