"""Aligning an episode's streams at the control rate: one step per 1/rate_hz inside a subtask's span.

Step k of a subtask is the instant t_k = span_start + k / rate_hz (span_start: the pedal event that began
the subtask). At each instant every stream contributes its latest sample at or before t_k (capture
clock): the stereo frame (its arms painted out when the profile masks them), the latest valid gaze, the
joint state (the acting arm's calibrated 7-D state), and the F/T window (both arms, 12 channels):
`history` rows, the mean wrench of each of the last `history` control periods (oldest first; a period
without a sample takes the latest sample before its end), then the last `window` raw samples; both padded
with the first sample at the episode start. The raw samples show contact (32 ms at 500 Hz); the history
shows where in a stroke or regrasp the hand is (1.6 s at 16 rows). The target is action7(state(t_k),
state(t_k + 1/rate_hz)), so a step exists only when its successor instant is still inside the span; its
goal is the Δ to the subtask's last state (the joint sample at or before the span's end: for GraspCap,
the grasp) or to the state a horizon ahead, which a profile's pose_targets train instead
(trainer.action_target).
Instants before every stream has a sample, or where a stream's latest sample is older than `max_age_s` (a
hole in a recovered shard), are left out and counted.

Steps keep their order; a step's index in its episode's table is what label files and `m2r label mark
--switch-step` refer to (see trainer.labels.store).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from services.kinematics.state import action7
from trainer.action_target import goal_offsets
from trainer.dataset.arm_mask import ArmMask
from trainer.dataset.episode import NO_TRUTH, EpisodeStreams
from trainer.policy_spec import ARMS

ARM_INDEX = {"left": 0, "right": 1}


@dataclass
class StepTable:
    """Steps of one subtask from one or more episodes, raw (not normalised). N steps, S frames."""

    subtask: str
    episode_uids: list[str]  # the episodes in the table, in order
    episode: np.ndarray  # (N,) int32, index into episode_uids
    step: np.ndarray  # (N,) int32, the step's index within its episode's table
    t_ns: np.ndarray  # (N,) int64 capture-clock instant
    frames: np.ndarray  # (S, E, 3, G, G) uint8
    frame_index: np.ndarray  # (N,) int64 into frames
    gaze: np.ndarray  # (N, E, 2) float32, normalised
    state7: np.ndarray  # (N, 7) float64, the acting arm
    action7: np.ndarray  # (N, 7) float64, Δ state to the next step
    goal7: np.ndarray  # (N, 7) float64, Δ state to the subtask's last state (trainer.action_target)
    wrench: np.ndarray  # (N, T, 12) float32
    truth: np.ndarray  # (N,) int8: sim ground-truth phase (1 local, 0 global), NO_TRUTH when absent
    dropped: int = 0  # instants left out (a stream not ready or stale)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def take(self, rows: np.ndarray) -> StepTable:
        """The steps at `rows` (indices or a boolean mask), in order; frames are kept whole, so
        frame_index stays valid."""
        pick = lambda a: a[rows]  # noqa: E731
        return replace(
            self,
            episode=pick(self.episode),
            step=pick(self.step),
            t_ns=pick(self.t_ns),
            frame_index=pick(self.frame_index),
            gaze=pick(self.gaze),
            state7=pick(self.state7),
            action7=pick(self.action7),
            goal7=pick(self.goal7),
            wrench=pick(self.wrench),
            truth=pick(self.truth),
        )

    def episode_slice(self, uid: str) -> slice:
        """The rows of one episode (they are contiguous)."""
        rows = np.flatnonzero(self.episode == self.episode_uids.index(uid))
        return slice(int(rows[0]), int(rows[-1]) + 1) if len(rows) else slice(0, 0)


def _latest(times: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each instant (-1: none yet)."""
    return np.searchsorted(times, t, side="right") - 1


def period_means(
    times_ns: np.ndarray, samples: np.ndarray, ends_ns: np.ndarray, period_ns: int
) -> np.ndarray:
    """Mean of the samples in each period (end - period_ns, end]; an empty period takes the latest sample
    at or before its end, a period before the first sample the first sample. ends (...) → (..., C)."""
    if not len(times_ns):
        raise ValueError("period means need at least one sample")
    csum = np.concatenate([np.zeros((1, samples.shape[1])), np.cumsum(samples, axis=0, dtype=np.float64)])
    hi = np.searchsorted(times_ns, ends_ns, side="right")
    lo = np.searchsorted(times_ns, ends_ns - period_ns, side="right")
    count = (hi - lo)[..., None]
    latest = samples[np.maximum(hi - 1, 0)]
    return np.where(count > 0, (csum[hi] - csum[lo]) / np.maximum(count, 1), latest)


def episode_steps(
    ep: EpisodeStreams,
    subtask: str,
    *,
    rate_hz: float,
    window: int,
    history: int = 0,
    max_age_s: float = 0.5,
    arm_mask: ArmMask | None = None,
    goal_horizon_s: float | None = None,
) -> StepTable | None:
    """The subtask's steps of one episode, or None when the episode has no such span. With an `arm_mask`
    that applies to the subtask, its frames have the arms painted out at the joint sample at or before each
    frame's capture (trainer.dataset.arm_mask). A step's goal is the state `goal_horizon_s` later, or at
    the span's end if that comes first (None: the span's end)."""
    span = ep.spans().get(subtask)
    if span is None:
        return None
    start, end = span
    dt = round(1e9 / rate_hz)
    n_grid = max(0, (end - start) // dt)  # t_k + dt <= end  ⇔  k < (end - start) / dt
    t = start + dt * np.arange(n_grid, dtype=np.int64)
    j, j_next = _latest(ep.joints_t_ns, t), _latest(ep.joints_t_ns, t + dt)
    f, g, w = _latest(ep.frames_t_ns, t), _latest(ep.gaze_t_ns, t), _latest(ep.wrench_t_ns, t)
    max_age = int(max_age_s * 1e9)
    ok = np.ones(n_grid, dtype=bool)
    for idx, times in ((j, ep.joints_t_ns), (f, ep.frames_t_ns), (g, ep.gaze_t_ns), (w, ep.wrench_t_ns)):
        ok &= idx >= 0
        ok &= (t - times[np.maximum(idx, 0)]) <= max_age if len(times) else False
    t, j, j_next, f, g, w = (a[ok] for a in (t, j, j_next, f, g, w))
    arm = ARM_INDEX[ARMS[subtask]]
    state = ep.state7[j, arm]
    goal_t = (
        np.full_like(t, end) if goal_horizon_s is None else np.minimum(t + round(goal_horizon_s * 1e9), end)
    )
    used, frame_index = np.unique(f, return_inverse=True)
    frames = ep.frames[used]
    if arm_mask is not None and arm_mask.applies_to(subtask) and len(used):
        at = np.maximum(_latest(ep.joints_t_ns, ep.frames_t_ns[used]), 0)
        frames = arm_mask.apply(frames, ep.q_rad[at], ep.state7[at])
    win = np.maximum(w[:, None] + np.arange(-window + 1, 1)[None, :], 0)  # (N, T)
    wrench = ep.wrench[win].astype(np.float32)
    if history:
        ends = t[:, None] - dt * np.arange(history - 1, -1, -1)[None, :]  # (N, H), oldest first
        past = period_means(ep.wrench_t_ns, ep.wrench, ends, dt).astype(np.float32)
        wrench = np.concatenate([past, wrench], axis=1)
    n = len(t)
    return StepTable(
        subtask=subtask,
        episode_uids=[ep.episode_uid],
        episode=np.zeros(n, dtype=np.int32),
        step=np.arange(n, dtype=np.int32),
        t_ns=t,
        frames=frames,
        frame_index=frame_index.astype(np.int64).reshape(n),
        gaze=ep.gaze[g].astype(np.float32),
        state7=state,
        action7=action7(state, ep.state7[j_next, arm]) if n else np.zeros((0, 7)),
        goal7=goal_offsets(state, ep.state7[_latest(ep.joints_t_ns, goal_t), arm]) if n else np.zeros((0, 7)),
        wrench=wrench,
        truth=ep.local_truth[j] if n else np.zeros(0, dtype=np.int8),
        dropped=int(n_grid - n),
    )


def concat(tables: list[StepTable], subtask: str, view_size: int, window: int) -> StepTable:
    """One table from several episodes' tables (empty ones allowed)."""
    tables = [tb for tb in tables if len(tb)]
    if not tables:
        return StepTable(
            subtask=subtask,
            episode_uids=[],
            episode=np.zeros(0, np.int32),
            step=np.zeros(0, np.int32),
            t_ns=np.zeros(0, np.int64),
            frames=np.zeros((0, 2, 3, view_size, view_size), np.uint8),
            frame_index=np.zeros(0, np.int64),
            gaze=np.zeros((0, 2, 2), np.float32),
            state7=np.zeros((0, 7)),
            action7=np.zeros((0, 7)),
            goal7=np.zeros((0, 7)),
            wrench=np.zeros((0, window, 12), np.float32),
            truth=np.zeros(0, np.int8),
        )
    uids: list[str] = []
    episode, frame_index = [], []
    frame_offset = 0
    for tb in tables:
        episode.append(tb.episode + len(uids))
        uids.extend(tb.episode_uids)
        frame_index.append(tb.frame_index + frame_offset)
        frame_offset += len(tb.frames)
    cat = np.concatenate
    return StepTable(
        subtask=subtask,
        episode_uids=uids,
        episode=cat(episode),
        step=cat([tb.step for tb in tables]),
        t_ns=cat([tb.t_ns for tb in tables]),
        frames=cat([tb.frames for tb in tables]),
        frame_index=cat(frame_index),
        gaze=cat([tb.gaze for tb in tables]),
        state7=cat([tb.state7 for tb in tables]),
        action7=cat([tb.action7 for tb in tables]),
        goal7=cat([tb.goal7 for tb in tables]),
        wrench=cat([tb.wrench for tb in tables]),
        truth=cat([tb.truth for tb in tables]),
        dropped=sum(tb.dropped for tb in tables),
    )


def has_truth(table: StepTable) -> np.ndarray:
    return table.truth != NO_TRUTH
