"""Pure translation of m2r messages into rerun archetypes, and the one function that logs them.

Nothing here holds state or talks to Zenoh: each function maps decoded messages (one, or a batch of one
stream of one station) to `Item`s (one `log` call each, stamped with one capture time) or `Columns`
(one `send_columns` call: many samples of one entity with their capture times). `emit` hands either to a
`rerun.RecordingStream`. Time is the capture time of the message header, never the arrival time:
`capture_wall` (wall clock, a timestamp: lines stations up) and `capture_mono` (the station's monotonic
clock, a duration).

Images are logged as the JPEG bytes that arrived (`EncodedImage`): the viewer decodes them, this process
never does. Gaze points are logged in the pixel space of the same image, so a 2-D view of
`stations/<s>/stereo/<eye>` draws the point over the picture.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from m2r.v1 import events_pb2, gaze_pb2, ingest_pb2, joints_pb2, stereo_pb2, wrench_pb2
from services.common.errors import WireError
from services.common.task import SUBTASKS, WIRE_NAMES

TIMELINE_WALL = "capture_wall"
TIMELINE_MONO = "capture_mono"

ARMS = ("left", "right")
EYES = ("left", "right")
FORCE_NAMES = ("fx [N]", "fy [N]", "fz [N]")
TORQUE_NAMES = ("tx [N·m]", "ty [N·m]", "tz [N·m]")
JOINT_NAMES = tuple(f"q{i} [rad]" for i in range(1, 7))
GRIPPER_NAMES = ("left [mm]", "right [mm]")
EPISODE_COUNTER_NAMES = ("open", "committed", "aborted", "recovered")
LOSS_COUNTER_NAMES = ("duplicates dropped", "gaps re-asked", "messages lost")

# Colours: one per arm (RGB), the gaze marker, and the ground-truth tip.
ARM_COLOURS = {"left": (66, 135, 245), "right": (245, 130, 48)}
GAZE_COLOUR = (255, 230, 0)
GAZE_RADIUS_PX = 5.0
MOCAP_COLOUR = (40, 200, 90)

JPEG_SOI = b"\xff\xd8"
SUBTASK_NAMES = {events_pb2.Subtask.SUBTASK_UNSPECIFIED: "-"} | {
    events_pb2.Subtask.Value(WIRE_NAMES[s]): s for s in SUBTASKS
}


@dataclass(frozen=True)
class Item:
    """One `rec.log(path, archetype)`: static, or at the capture time of the `Stamped` that holds it."""

    path: str
    archetype: Any
    static: bool = False


@dataclass(frozen=True)
class Stamped:
    """Items that share one capture time (ns); mono_ns None: only the wall timeline is set."""

    wall_ns: int
    mono_ns: int | None
    items: tuple[Item, ...]


@dataclass(frozen=True)
class Columns:
    """One `rec.send_columns`: N samples of one entity, with their capture times (ns)."""

    path: str
    wall_ns: np.ndarray
    mono_ns: np.ndarray
    columns: Any  # rr.ComponentColumnList of N rows


# -- entity paths ----------------------------------------------------------------------------------------


def station_path(station: str) -> str:
    return f"stations/{rr.escape_entity_path_part(station)}"


def stereo_path(station: str, eye: str) -> str:
    """A 2-D view rooted here shows the eye's image with the gaze point on it."""
    return f"{station_path(station)}/stereo/{eye}"


def ft_path(station: str, arm: str, quantity: str) -> str:
    return f"{station_path(station)}/ft/{arm}/{quantity}"


def joints_path(station: str, arm: str) -> str:
    return f"{station_path(station)}/joints/{arm}"


def world_path(station: str) -> str:
    return f"{station_path(station)}/world"


def arm_path(station: str, arm: str) -> str:
    return f"{world_path(station)}/{arm}_arm"


# -- static data: series names, arm bases ------------------------------------------------------------------


def station_static_items(station: str, bases: dict[str, tuple[Sequence[float], float]]) -> list[Item]:
    """What a station's entities need once: plot series names and colours, the arm bases in the world.

    `bases` maps arm → (base xyz in the world (m), yaw about z (rad)).
    """
    items = []
    for arm in ARMS:
        for quantity, names in (("force", FORCE_NAMES), ("torque", TORQUE_NAMES)):
            items.append(Item(ft_path(station, arm, quantity), rr.SeriesLines(names=list(names)), True))
        items.append(Item(joints_path(station, arm), rr.SeriesLines(names=list(JOINT_NAMES)), True))
        xyz, yaw = bases[arm]
        items.append(
            Item(
                arm_path(station, arm),
                rr.Transform3D(
                    translation=list(xyz), rotation=rr.RotationAxisAngle(axis=[0, 0, 1], radians=yaw)
                ),
                True,
            )
        )
    items.append(
        Item(
            f"{station_path(station)}/joints/gripper",
            rr.SeriesLines(names=list(GRIPPER_NAMES), colors=[ARM_COLOURS[a] for a in ARMS]),
            True,
        )
    )
    items.append(
        Item(
            f"{station_path(station)}/ingest/episodes",
            rr.SeriesLines(names=list(EPISODE_COUNTER_NAMES)),
            True,
        )
    )
    items.append(
        Item(f"{station_path(station)}/ingest/loss", rr.SeriesLines(names=list(LOSS_COUNTER_NAMES)), True)
    )
    return items


# -- stereo and gaze -----------------------------------------------------------------------------------------


def stereo_items(frame: stereo_pb2.StereoFrame) -> Stamped:
    """Both eyes as the JPEG bytes that came over the wire; WireError when an eye is not a JPEG."""
    station = frame.header.station
    items = []
    for eye in EYES:
        image = getattr(frame, eye)
        if not image.jpeg.startswith(JPEG_SOI):
            raise WireError(f"{station} stereo seq {frame.header.seq}: {eye} eye is not a JPEG", "not_jpeg")
        items.append(
            Item(
                f"{stereo_path(station, eye)}/image",
                rr.EncodedImage(contents=image.jpeg, media_type="image/jpeg"),
            )
        )
    return Stamped(frame.header.capture_wall_ns, frame.header.capture_mono_ns, tuple(items))


def gaze_columns(station: str, samples: Sequence[gaze_pb2.Gaze]) -> list[Columns]:
    """Per eye, one point per valid sample and an empty one per invalid sample (no fix: nothing drawn)."""
    wall, mono = stamps(samples)
    valid = np.array([g.valid for g in samples], dtype=bool)
    lengths = valid.astype(np.int64)
    out = []
    for eye in EYES:
        positions = np.array(
            [[getattr(g, f"{eye}_px").x_px, getattr(g, f"{eye}_px").y_px] for g in samples if g.valid],
            dtype=np.float32,
        ).reshape(-1, 2)
        n = len(positions)
        columns = rr.Points2D.columns(
            positions=positions,
            radii=np.full(n, GAZE_RADIUS_PX, dtype=np.float32),
            colors=np.tile(np.array(GAZE_COLOUR, dtype=np.uint8), (n, 1)),
        ).partition(lengths)
        out.append(Columns(f"{stereo_path(station, eye)}/gaze", wall, mono, columns))
    return out


# -- F/T, joints ---------------------------------------------------------------------------------------------


def wrench_columns(station: str, samples: Sequence[wrench_pb2.Wrench]) -> list[Columns]:
    """Six channels per arm: force (N) and torque (N·m) as two 3-line plots, every sample given."""
    wall, mono = stamps(samples)
    out = []
    for arm in ARMS:
        for quantity, field_name in (("force", "force_n"), ("torque", "torque_nm")):
            values = np.array(
                [_xyz(getattr(getattr(w, arm), field_name)) for w in samples], dtype=np.float64
            ).reshape(-1, 3)
            out.append(
                Columns(ft_path(station, arm, quantity), wall, mono, rr.Scalars.columns(scalars=values))
            )
    return out


def check_joints(state: joints_pb2.JointState) -> None:
    """WireError ("bad_joints") unless both arms carry six finite encoder angles."""
    for arm in ARMS:
        q = getattr(state, arm).encoder_rad
        if len(q) != 6 or not np.isfinite(np.asarray(q, dtype=np.float64)).all():
            raise WireError(
                f"{state.header.station} joints seq {state.header.seq}: {arm} arm needs 6 finite angles, "
                f"got {list(q)}",
                "bad_joints",
            )


def joints_columns(station: str, samples: Sequence[joints_pb2.JointState]) -> list[Columns]:
    """Encoder angles (rad) per arm and both gripper openings (mm); WireError for a bad sample."""
    for s in samples:
        check_joints(s)
    wall, mono = stamps(samples)
    out = []
    for arm in ARMS:
        q = np.array([list(getattr(s, arm).encoder_rad) for s in samples], dtype=np.float64).reshape(-1, 6)
        out.append(Columns(joints_path(station, arm), wall, mono, rr.Scalars.columns(scalars=q)))
    grip_mm = np.array([[s.left.gripper_m * 1e3, s.right.gripper_m * 1e3] for s in samples]).reshape(-1, 2)
    out.append(
        Columns(f"{station_path(station)}/joints/gripper", wall, mono, rr.Scalars.columns(scalars=grip_mm))
    )
    return out


# -- the arms in 3-D -----------------------------------------------------------------------------------------


def arm_items(state: joints_pb2.JointState, chain) -> Stamped:
    """Both arms drawn from their encoders: the DH chain (links), its joints, and the tip poses.

    `chain(q_rad) -> (K, 3)` gives the chain's points in the arm's base frame (base, joints, flange,
    tip). The message's own tips are drawn too: fk_tip and calibrated_tip in the arm's colour, mocap_tip
    (ground truth, when present) in green, so the kinematic gap of the master shows.
    """
    station = state.header.station
    items = []
    for arm in ARMS:
        joints = getattr(state, arm)
        points = np.asarray(chain(np.array(joints.encoder_rad, dtype=np.float64)), dtype=np.float32)
        colour = ARM_COLOURS[arm]
        path = arm_path(station, arm)
        items.append(Item(f"{path}/links", rr.LineStrips3D([points], colors=[colour], radii=[0.012])))
        items.append(Item(f"{path}/joints", rr.Points3D(points[:-1], colors=[colour], radii=[0.02])))
        tips = [_position(joints.fk_tip), _position(joints.calibrated_tip)]
        labels = ["fk_tip", "calibrated_tip"]
        colours = [colour, colour]
        if joints.HasField("mocap_tip"):
            tips.append(_position(joints.mocap_tip))
            labels.append("mocap_tip")
            colours.append(MOCAP_COLOUR)
        items.append(
            Item(
                f"{path}/tips",
                rr.Points3D(tips, colors=colours, labels=labels, radii=[0.012], show_labels=False),
            )
        )
    return Stamped(state.header.capture_wall_ns, state.header.capture_mono_ns, tuple(items))


# -- events, station status, ingest counters ----------------------------------------------------------------


@dataclass
class StationState:
    """What the status panel of one station shows; updated by events, ingest status and the dashboard."""

    episode_uid: str = ""
    bottle: str = ""
    seed: int = 0
    subtask: str = "-"
    episodes_seen: int = 0
    last_outcome: str = ""
    last_event: str = ""
    counters: ingest_pb2.StationCounters | None = None
    bad_payloads: dict[str, int] = field(default_factory=dict)

    def apply(self, event: events_pb2.EpisodeEvent) -> str:
        """Update from an episode event; returns the line for the station's event log."""
        self.last_event = self._apply(event)
        return self.last_event

    def _apply(self, event: events_pb2.EpisodeEvent) -> str:
        uid = event.header.episode_uid
        kind = event.WhichOneof("kind")
        if kind == "start":
            self.episode_uid, self.bottle, self.seed = uid, event.start.bottle, event.start.seed
            self.subtask, self.last_outcome = "-", "recording"
            self.episodes_seen += 1
            return (
                f"start {uid[:8]} task {event.start.task} bottle {event.start.bottle} seed {event.start.seed}"
            )
        if kind == "subtask":
            self.subtask = SUBTASK_NAMES.get(event.subtask.subtask, str(event.subtask.subtask))
            return f"subtask {self.subtask} ({uid[:8]})"
        if kind == "end":
            self.subtask = "-"
            self.last_outcome = "success" if event.end.task_success else "failure"
            total = sum(s.count for s in event.end.streams)
            return f"end {uid[:8]}: {self.last_outcome}, {total} messages"
        if kind == "abort":
            self.subtask, self.last_outcome = "-", f"aborted: {event.abort.reason}"
            return f"abort {uid[:8]}: {event.abort.reason}"
        return f"event without kind ({uid[:8]})"


def event_items(event: events_pb2.EpisodeEvent, state: StationState) -> Stamped:
    """The event as a line of the station's log and the refreshed status panel (state is updated)."""
    line = state.apply(event)
    station = event.header.station
    level = rr.TextLogLevel.WARN if event.WhichOneof("kind") == "abort" else rr.TextLogLevel.INFO
    items = (
        Item(f"{station_path(station)}/events", rr.TextLog(line, level=level)),
        status_item(station, state),
    )
    return Stamped(event.header.capture_wall_ns, event.header.capture_mono_ns, items)


def status_item(station: str, state: StationState) -> Item:
    """The station's status panel as markdown: subtask, episode, ingest counters, what the dashboard lost."""
    c = state.counters
    lines = [
        f"### {station}",
        f"- **Subtask: {state.subtask}**",
        f"- episode `{state.episode_uid[:8] or '-'}`, bottle {state.bottle or '-'}, seed {state.seed}: "
        f"{state.last_outcome or 'waiting'} ({state.episodes_seen} seen)",
        f"- last event: {state.last_event or '-'}",
    ]
    if c is None:
        lines.append("- ingest: no status received")
    else:
        lines += [
            f"- episodes: {c.episodes_committed} committed, {c.episodes_open} open, "
            f"{c.episodes_aborted} aborted, {c.episodes_recovered} recovered",
            f"- loss: {c.messages_lost} lost, {c.gaps_requested} re-asked, "
            f"{c.duplicates_dropped} duplicates; {c.messages_written} written",
        ]
    bad = ", ".join(f"{k} {v}" for k, v in sorted(state.bad_payloads.items())) or "none"
    lines.append(f"- dashboard skipped: {bad}")
    return Item(
        f"{station_path(station)}/status", rr.TextDocument("\n".join(lines), media_type="text/markdown")
    )


def ingest_items(status: ingest_pb2.IngestStatus, states: dict[str, StationState]) -> Stamped:
    """Counters of the ingest: per station episodes and loss (plots + status panel), fleet rejects."""
    items = []
    for c in status.stations:
        state = states.setdefault(c.station, StationState())
        state.counters = c
        root = station_path(c.station)
        episodes = [c.episodes_open, c.episodes_committed, c.episodes_aborted, c.episodes_recovered]
        loss = [c.duplicates_dropped, c.gaps_requested, c.messages_lost]
        items.append(Item(f"{root}/ingest/episodes", rr.Scalars(np.array(episodes, dtype=np.float64))))
        items.append(Item(f"{root}/ingest/loss", rr.Scalars(np.array(loss, dtype=np.float64))))
        items.append(status_item(c.station, state))
    for reason, count in sorted(status.rejected.items()):
        items.append(Item(f"ingest/rejected/{rr.escape_entity_path_part(reason)}", rr.Scalars(float(count))))
    rejected = ", ".join(f"{k} {v}" for k, v in sorted(status.rejected.items())) or "none"
    text = (
        f"## ingest {status.ingest_id}\n\n**Written:** {status.bytes_written / 1e6:.1f} MB\n\n"
        f"**Rejected:** {rejected}"
    )
    items.append(Item("ingest/summary", rr.TextDocument(text, media_type="text/markdown")))
    return Stamped(status.stamp_wall_ns, None, tuple(items))


# -- logging -------------------------------------------------------------------------------------------------


def stamps(samples: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """(wall, mono) capture times (ns) of a batch of stream messages."""
    wall = np.array([s.header.capture_wall_ns for s in samples], dtype=np.int64)
    mono = np.array([s.header.capture_mono_ns for s in samples], dtype=np.int64)
    return wall, mono


def emit(rec: rr.RecordingStream, batches: Iterable[Stamped | Columns | Item]) -> None:
    """Log items (static ones as they are, stamped ones at their capture time) and column batches."""
    for b in batches:
        if isinstance(b, Columns):
            indexes = [
                rr.TimeColumn(TIMELINE_WALL, timestamp=b.wall_ns.astype("datetime64[ns]")),
                rr.TimeColumn(TIMELINE_MONO, duration=b.mono_ns.astype("timedelta64[ns]")),
            ]
            rec.send_columns(b.path, indexes=indexes, columns=b.columns)
        elif isinstance(b, Stamped):
            rec.reset_time()
            rec.set_time(TIMELINE_WALL, timestamp=np.datetime64(b.wall_ns, "ns"))
            if b.mono_ns is not None:
                rec.set_time(TIMELINE_MONO, duration=np.timedelta64(b.mono_ns, "ns"))
            for item in b.items:
                rec.log(item.path, item.archetype, static=item.static)
        else:
            rec.log(b.path, b.archetype, static=b.static)


def _xyz(v) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


def _position(pose) -> tuple[float, float, float]:
    return _xyz(pose.position_m)
