"""One recorded episode as arrays: every stream decoded once, images at the profile's view_size, cached.

    streams = load_episode(home, record, view_size)   # the cache, else the shard (then cached)

`EpisodeStreams` holds each stream on its own capture clock (capture_mono_ns: the station's monotonic
clock, sim time for simulated rigs); trainer.dataset.steps aligns them at the control rate. Nothing here
depends on the control rate, the F/T window, the labels or the profile but for its view size, so one cache
file per view size serves every such setting (a profile whose subtasks see different view sizes reads two):

    M2R_HOME/cache/<shard sha256>-<view size>px.safetensors   (safetensors: arrays + a string map, no pickle)

A cache file is written to a temp name and renamed, so a reader sees a whole file or none; it is rebuilt
when its format, image size or shard digest does not match. Files of the naming before
(`<shard sha256>-<profile name>.safetensors`), which nothing reads any more, are removed when a corpus
loads (remove_old_cache_files).
"""

from __future__ import annotations

import json
import logging
import os
import re
import secrets
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from m2r.v1 import events_pb2
from services.common import wire
from services.common.errors import M2RError, WireError
from services.common.pose_msg import matrix_from_pose_msg
from services.common.task import SUBTASKS, WIRE_NAMES
from services.kinematics.errors import KinematicsInputError
from services.kinematics.state import state7_from_tip
from trainer import batch as K

log = logging.getLogger("m2r.trainer.dataset")

# /2: state7 angles of the turned state frame (kinematics.state); /3: frames at the profile's view_size;
# /4: the encoders' joint angles (for the arm mask, trainer.dataset.arm_mask)
CACHE_FORMAT = "m2r.episode-cache/4"
CACHE_DIR = "cache"
ARMS = ("left", "right")  # index 0 / 1 of EpisodeStreams.state7
SUBTASK_NAMES: dict[int, str] = {events_pb2.Subtask.Value(WIRE_NAMES[s]): s for s in SUBTASKS}
NO_TRUTH = -1  # EpisodeStreams.local_truth where a joint sample carries no sim_truth


class DatasetError(M2RError):
    """An episode cannot be turned into training steps (unreadable shard, missing stream, bad labels)."""


@dataclass
class EpisodeStreams:
    """Every stream of one episode as arrays, each on its own capture clock (ns)."""

    episode_uid: str
    sha256: str
    view_size: int  # px, square: frames are (S, E, 3, V, V) (a subtask's view size, Profile.for_subtask)
    frames_t_ns: np.ndarray  # (S,) int64
    frames: np.ndarray  # (S, E, 3, G, G) uint8, RGB, eyes in trainer.batch.EYES order
    joints_t_ns: np.ndarray  # (J,) int64
    state7: np.ndarray  # (J, 2, 7) float64: calibrated tip state of [left, right] (state7_from_tip)
    q_rad: np.ndarray  # (J, 2, 6) float64: the encoders' joint angles of [left, right]
    local_truth: np.ndarray  # (J,) int8: 1 local, 0 global (sim_truth.local_action), NO_TRUTH when absent
    gaze_t_ns: np.ndarray  # (Z,) int64, valid samples only
    gaze: np.ndarray  # (Z, E, 2) float32, normalised image coordinates of the global view (trainer.batch)
    wrench_t_ns: np.ndarray  # (W,) int64
    wrench: np.ndarray  # (W, 12) float32, channels trainer.batch.WRENCH_CHANNELS
    boundaries: list[tuple[str, int]] = field(default_factory=list)  # (subtask, start capture_mono_ns)
    end_t_ns: int = 0  # the end event's capture time, else the last sample's

    @property
    def has_truth(self) -> bool:
        return bool((self.local_truth != NO_TRUTH).any())

    def spans(self) -> dict[str, tuple[int, int]]:
        """subtask → [start, end) ns from the pedal events (a repeated subtask keeps its first span)."""
        out: dict[str, tuple[int, int]] = {}
        for i, (name, start) in enumerate(self.boundaries):
            end = self.boundaries[i + 1][1] if i + 1 < len(self.boundaries) else self.end_t_ns
            if name not in out and end > start:
                out[name] = (start, end)
        return out


# -- reading a shard ---------------------------------------------------------------------------------------


def decode_view(jpeg: bytes, size: int) -> np.ndarray:
    """A JPEG → (3, size, size) uint8 RGB: simplejpeg's DCT scaling to the smallest size ≥ `size`, then an
    area resize for what is left (a 256² view at 64² or 32² needs no resize at all).

    Without a resize the result is the decoder's own fresh (H, W, 3) buffer seen as (3, H, W): a strided
    view, not a copy (every consumer copies it into its own array — the episode's frames, view_tensor's
    stack — and that copy does the transpose); after a resize it is contiguous."""
    import simplejpeg

    try:
        rgb = simplejpeg.decode_jpeg(jpeg, colorspace="RGB", min_height=size, min_width=size)
    except ValueError as e:
        raise DatasetError(f"undecodable JPEG ({len(jpeg)} B): {e}") from None
    chw = rgb.transpose(2, 0, 1)
    if chw.shape[1:] == (size, size):
        return chw
    t = torch.from_numpy(np.ascontiguousarray(chw)).float()[None]
    if chw.shape[1] < size or chw.shape[2] < size:
        t = F.interpolate(t, size=(size, size), mode="bilinear", align_corners=False, antialias=False)
    else:
        t = F.interpolate(t, size=(size, size), mode="area")
    return t[0].round().clamp(0, 255).to(torch.uint8).numpy()


def _vec(v) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


def read_episode(path: Path, episode_uid: str, sha256: str, view_size: int) -> EpisodeStreams:
    """Decode a committed shard into EpisodeStreams (JPEGs decoded and resized to view_size)."""
    from services.ingest.shard_reader import READ_ERRORS, read_shard

    try:
        contents = read_shard(path)
    except (OSError, *READ_ERRORS) as e:
        raise DatasetError(f"{path}: cannot read the shard: {e}") from None
    msgs = contents.messages
    for stream in ("joints", "stereo", "gaze", "wrench", "events"):
        if not msgs.get(stream):
            raise DatasetError(f"{path}: no {stream} messages")

    def decoded(stream: str):
        kind = wire.STREAM_MESSAGES[stream]
        try:
            return [wire.decode(kind, payload) for _, payload in msgs[stream]]
        except WireError as e:  # a damaged record leaves its episode out (load_streams), not the run
            raise DatasetError(f"{path}: a {stream} record does not decode: {e}") from None

    joints = decoded("joints")
    j_t = np.array([m.header.capture_mono_ns for m in joints], dtype=np.int64)
    tips = np.empty((len(joints), 2, 4, 4))
    grips = np.empty((len(joints), 2))
    q_rad = np.empty((len(joints), 2, 6))
    truth = np.full(len(joints), NO_TRUTH, dtype=np.int8)
    for i, m in enumerate(joints):
        for a, arm_name in enumerate(ARMS):
            arm = getattr(m, arm_name)
            if not arm.HasField("calibrated_tip"):
                raise DatasetError(f"{path}: joints seq {m.header.seq} has no calibrated_tip for {arm_name}")
            if len(arm.encoder_rad) != 6:
                n = len(arm.encoder_rad)
                raise DatasetError(f"{path}: joints seq {m.header.seq}: {n} {arm_name} encoder angles, not 6")
            tips[i, a] = matrix_from_pose_msg(arm.calibrated_tip)
            grips[i, a] = arm.gripper_m
            q_rad[i, a] = arm.encoder_rad
        if m.HasField("sim_truth"):
            truth[i] = 1 if m.sim_truth.local_action else 0
    try:
        state7 = state7_from_tip(tips, grips)
    except KinematicsInputError as e:
        raise DatasetError(f"{path}: bad calibrated poses: {e}") from None

    stereo = decoded("stereo")
    s_t = np.array([m.header.capture_mono_ns for m in stereo], dtype=np.int64)
    frames = np.empty((len(stereo), len(K.EYES), 3, view_size, view_size), dtype=np.uint8)
    for i, m in enumerate(stereo):
        for e, eye in enumerate(K.EYES):
            frames[i, e] = decode_view(getattr(m, eye).jpeg, view_size)
    first = stereo[0]
    image_wh = {eye: (getattr(first, eye).width_px, getattr(first, eye).height_px) for eye in K.EYES}
    if any(w <= 0 or h <= 0 for w, h in image_wh.values()):
        raise DatasetError(f"{path}: stereo frames carry no image size")

    gaze_msgs = [
        g
        for g in decoded("gaze")
        if g.valid
        and all(np.isfinite(v) for v in (g.left_px.x_px, g.left_px.y_px, g.right_px.x_px, g.right_px.y_px))
    ]
    g_t = np.array([g.header.capture_mono_ns for g in gaze_msgs], dtype=np.int64)
    gaze = np.empty((len(gaze_msgs), len(K.EYES), 2), dtype=np.float32)
    for i, g in enumerate(gaze_msgs):
        for e, eye in enumerate(K.EYES):
            px = getattr(g, f"{eye}_px")
            w, h = image_wh[eye]
            gaze[i, e] = (2.0 * px.x_px / w - 1.0, 2.0 * px.y_px / h - 1.0)  # trainer.batch convention

    wrenches = decoded("wrench")
    w_t = np.array([m.header.capture_mono_ns for m in wrenches], dtype=np.int64)
    wrench = np.array(
        [
            [*_vec(m.left.force_n), *_vec(m.left.torque_nm), *_vec(m.right.force_n), *_vec(m.right.torque_nm)]
            for m in wrenches
        ],
        dtype=np.float32,
    )

    finite = np.isfinite(wrench).all(axis=1)  # a damaged F/T sample is dropped, not learnt from
    if not finite.all():
        log.warning("%s: %d F/T samples hold NaN or inf; dropped", path, int((~finite).sum()))
        w_t, wrench = w_t[finite], wrench[finite]
    if not len(w_t):
        raise DatasetError(f"{path}: no usable F/T samples")

    boundaries: list[tuple[str, int]] = []
    end_t = None
    for ev in decoded("events"):
        kind = ev.WhichOneof("kind")
        if kind == "subtask" and ev.subtask.subtask in SUBTASK_NAMES:
            boundaries.append((SUBTASK_NAMES[ev.subtask.subtask], ev.header.capture_mono_ns))
        elif kind in ("end", "abort"):
            end_t = ev.header.capture_mono_ns
    boundaries.sort(key=lambda b: b[1])
    last_sample = int(max(j_t[-1], s_t[-1], w_t[-1], g_t[-1] if len(g_t) else 0))
    order = [np.argsort(t, kind="stable") for t in (j_t, s_t, g_t, w_t)]  # capture order (seq order = it)
    return EpisodeStreams(
        episode_uid=episode_uid,
        sha256=sha256,
        view_size=view_size,
        frames_t_ns=s_t[order[1]],
        frames=frames[order[1]],
        joints_t_ns=j_t[order[0]],
        state7=state7[order[0]],
        q_rad=q_rad[order[0]],
        local_truth=truth[order[0]],
        gaze_t_ns=g_t[order[2]],
        gaze=gaze[order[2]],
        wrench_t_ns=w_t[order[3]],
        wrench=wrench[order[3]],
        boundaries=boundaries,
        end_t_ns=int(end_t if end_t is not None else last_sample),
    )


# -- the cache ---------------------------------------------------------------------------------------------

_ARRAYS = (
    "frames_t_ns", "frames", "joints_t_ns", "state7", "q_rad", "local_truth", "gaze_t_ns", "gaze",
    "wrench_t_ns", "wrench",
)  # fmt: skip


def cache_path(home: Path, sha256: str, view_size: int) -> Path:
    return Path(home) / CACHE_DIR / f"{sha256}-{view_size}px.safetensors"


def save_cache(path: Path, ep: EpisodeStreams) -> None:
    from safetensors.numpy import save

    meta = {
        "format": CACHE_FORMAT,
        "episode_uid": ep.episode_uid,
        "sha256": ep.sha256,
        "view_size": str(ep.view_size),
        "boundaries": json.dumps(ep.boundaries),
        "end_t_ns": str(ep.end_t_ns),
    }
    blob = save({name: np.ascontiguousarray(getattr(ep, name)) for name in _ARRAYS}, metadata=meta)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    try:
        tmp.write_bytes(blob)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_cache(path: Path, sha256: str, view_size: int) -> EpisodeStreams | None:
    """The cached episode, or None when there is none or it does not fit (then it is rebuilt)."""
    from safetensors import SafetensorError, safe_open

    if not path.exists():
        return None
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            if (
                meta.get("format") != CACHE_FORMAT
                or meta.get("sha256") != sha256
                or meta.get("view_size") != str(view_size)
            ):
                log.info("%s: stale cache (format/digest/size differ), rebuilding", path)
                return None
            arrays = {name: f.get_tensor(name) for name in _ARRAYS}
        boundaries = [(str(n), int(t)) for n, t in json.loads(meta["boundaries"])]
        return EpisodeStreams(
            episode_uid=meta["episode_uid"],
            sha256=sha256,
            view_size=view_size,
            boundaries=boundaries,
            end_t_ns=int(meta["end_t_ns"]),
            **arrays,
        )
    except (SafetensorError, OSError, ValueError, KeyError) as e:
        log.warning("%s: unreadable cache (%s), rebuilding", path, e)
        return None


def _file_sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
    except OSError as e:
        raise DatasetError(f"{path}: cannot read the shard: {e}") from None
    return h.hexdigest()


def load_episode(home: Path, record, view_size: int, *, use_cache: bool = True):
    """The episode of a catalog record (services.ingest.catalog.EpisodeRecord) at `view_size`: from the
    cache when it fits, else decoded from its shard and cached."""
    path = cache_path(home, record.sha256, view_size)
    if use_cache:
        cached = load_cache(path, record.sha256, view_size)
        if cached is not None:
            return cached
    shard = Path(home) / record.path
    digest = _file_sha256(shard)
    if digest != record.sha256:
        raise DatasetError(f"{shard}: sha256 {digest} is not the catalog's {record.sha256}")
    ep = read_episode(shard, record.episode_uid, record.sha256, view_size)
    if use_cache:
        try:
            save_cache(path, ep)
        except OSError as e:  # a full disk costs speed, not the run
            log.warning("cannot write the decode cache %s: %s", path, e)
    return ep


# A cache file of the naming before caches were keyed by view size: <shard sha256>-<profile name>.safetensors
_OLD_CACHE_NAME = re.compile(r"[0-9a-f]{64}-(?!\d+px\.)[^.]+\.safetensors")


def remove_old_cache_files(home: Path) -> int:
    """Remove the cache files named by profile (nothing reads them since the caches are keyed by view
    size; each is a whole decoded episode); how many there were."""
    removed = 0
    try:
        entries = list(os.scandir(Path(home) / CACHE_DIR))
    except FileNotFoundError:
        return 0
    for entry in entries:
        if _OLD_CACHE_NAME.fullmatch(entry.name) and entry.is_file():
            Path(entry.path).unlink(missing_ok=True)
            removed += 1
    if removed:
        log.info("removed %d decode cache files of the naming before (by profile)", removed)
    return removed
