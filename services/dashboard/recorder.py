"""Between the wire and rerun: decode and check each sample, batch it per station and stream, log batches.

A `Recorder` is driven by one thread (the dashboard's logging thread, or a test): `add` takes one raw
payload as it came from Zenoh, `flush` logs everything added since the last flush. A payload that does
not decode or breaks the contract is counted under a reason and skipped; nothing in here raises for bad
input. A station seen for the first time gets its static entities and the blueprint is re-sent with a tab
for it (which resets a layout the user rearranged: new stations are rare).
"""

from __future__ import annotations

import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import rerun as rr

from services.common import wire
from services.common.errors import M2RError, WireError
from services.common.keys import FleetKeys
from services.dashboard import blueprint
from services.dashboard import log as L
from services.dashboard.arms import arm_bases, chain_function
from services.dashboard.settings import DashboardSettings

# Batched streams (send_columns); stereo, events and the ingest status are logged one message at a time.
COLUMN_STREAMS = ("joints", "wrench", "gaze")


@dataclass
class RecorderCounters:
    """What the dashboard did: samples logged per stream, samples skipped per reason."""

    logged: Counter = field(default_factory=Counter)
    skipped: Counter = field(default_factory=Counter)

    def summary(self) -> str:
        logged = ", ".join(f"{k} {v}" for k, v in sorted(self.logged.items())) or "nothing"
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())) or "nothing"
        return f"logged {logged}; skipped {skipped}"


class Recorder:
    def __init__(self, rec: rr.RecordingStream, settings: DashboardSettings, keys: FleetKeys) -> None:
        self.rec = rec
        self.settings = settings
        self.keys = keys
        self.counters = RecorderCounters()
        self.states: dict[str, L.StationState] = {}
        self._chain = chain_function(settings.robot)
        self._bases = arm_bases(settings.left_base_xyz_m, settings.right_base_xyz_m, settings.base_yaw_rad)
        self._columns: dict[tuple[str, str], list] = defaultdict(list)
        self._stamped: list[L.Stamped] = []
        self._new_stations: list[str] = []
        self._dirty_status: set[str] = set()
        self._wrench_index: Counter = Counter()
        self._arm_last_wall_ns: dict[str, int] = {}
        self._last_wall_ns: dict[str, int] = {}  # per station
        self._latest_wall_ns = 0  # over the fleet, the ingest status included
        self._arm_period_ns = int(1e9 / settings.arm_3d_max_hz)

    # -- input -------------------------------------------------------------------------------------------

    def add(self, key: str, payload: bytes, encoding: str = "") -> bool:
        """One demo-stream sample as it came from Zenoh; False (and counted) when it was skipped."""
        try:
            station, stream = self.keys.parse_master_stream(key)
        except M2RError:
            self._skip(None, "unknown_key")
            return False
        try:
            message = self._decode(stream, payload, encoding)
            self._check_header(station, stream, message)
            self._accept(station, stream, message)
        except WireError as e:
            self._skip(station, e.reason)
            return False
        return True

    def add_ingest_status(self, payload: bytes, encoding: str = "") -> bool:
        from m2r.v1 import ingest_pb2

        try:
            self._check_schema(ingest_pb2.IngestStatus, encoding)
            status = wire.decode(ingest_pb2.IngestStatus, payload, max_bytes=self.settings.max_payload_bytes)
        except WireError as e:
            self._skip(None, f"ingest_status_{e.reason}")
            return False
        for c in status.stations:
            self._station(c.station)
        if status.stamp_wall_ns <= 0:
            status.stamp_wall_ns = time.time_ns()
        self._latest_wall_ns = max(self._latest_wall_ns, status.stamp_wall_ns)
        self._stamped.append(L.ingest_items(status, self.states))
        self.counters.logged["ingest_status"] += 1
        return True

    def _decode(self, stream: str, payload: bytes, encoding: str):
        message_type = wire.STREAM_MESSAGES[stream]
        self._check_schema(message_type, encoding)
        return wire.decode(message_type, payload, max_bytes=self.settings.max_payload_bytes)

    @staticmethod
    def _check_schema(message_type, encoding: str) -> None:
        # Zenoh's encoding carries the message name as its schema ("application/protobuf;m2r.v1.Gaze"):
        # protobuf would parse many wrong messages without complaint, so the name is checked when given.
        if ";" in encoding and not encoding.endswith(";" + wire.schema_name(message_type)):
            raise WireError(f"schema {encoding!r} is not {wire.schema_name(message_type)}", "wrong_schema")

    @staticmethod
    def _check_header(station: str, stream: str, message) -> None:
        h = message.header
        if h.station != station:
            raise WireError(f"header station {h.station!r} on {station!r}'s key", "station_mismatch")
        if h.stream != wire.STREAM_ENUM[stream]:
            raise WireError(f"header stream {h.stream} on the {stream} key", "wrong_stream")
        if h.capture_wall_ns <= 0:
            raise WireError("header has no capture time", "no_capture_time")

    def _accept(self, station: str, stream: str, message) -> None:
        self._station(station)
        if stream == "stereo":
            self._stamped.append(L.stereo_items(message))
        elif stream == "events":
            self._stamped.append(L.event_items(message, self.states[station]))
        elif stream == "wrench":
            index = self._wrench_index[station]
            self._wrench_index[station] += 1
            if index % self.settings.wrench_every:
                self.counters.logged["wrench_decimated"] += 1
                return
            self._columns[station, stream].append(message)
        elif stream == "joints":
            L.check_joints(message)
            self._columns[station, stream].append(message)
            wall = message.header.capture_wall_ns
            last = self._arm_last_wall_ns.get(station)
            if last is None or wall - last >= self._arm_period_ns or wall < last:
                self._arm_last_wall_ns[station] = wall
                self._stamped.append(L.arm_items(message, self._chain))
        else:
            self._columns[station, stream].append(message)
        wall = message.header.capture_wall_ns
        self._last_wall_ns[station] = max(self._last_wall_ns.get(station, 0), wall)
        self._latest_wall_ns = max(self._latest_wall_ns, wall)
        self.counters.logged[stream] += 1

    def _station(self, station: str) -> None:
        if station not in self.states:
            self.states[station] = L.StationState()
            self._new_stations.append(station)

    def _skip(self, station: str | None, reason: str) -> None:
        self.counters.skipped[reason] += 1
        if station is not None:  # a station that sends only bad payloads still gets its panel
            self._station(station)
            bad = self.states[station].bad_payloads
            bad[reason] = bad.get(reason, 0) + 1
            self._dirty_status.add(station)

    # -- output ------------------------------------------------------------------------------------------

    def flush(self) -> None:
        """Log what was added since the last call: new stations' static data and layout, then the data."""
        out: list = []
        if self._new_stations:
            for station in self._new_stations:
                out.extend(L.station_static_items(station, self._bases))
                out.append(L.status_item(station, self.states[station]))
            self._new_stations.clear()
            self.rec.send_blueprint(blueprint.build(list(self.states), self.settings.plot_window_s))
        for (station, stream), messages in self._columns.items():
            if not messages:
                continue
            if stream == "wrench":
                out.extend(L.wrench_columns(station, messages))
            elif stream == "joints":
                out.extend(L.joints_columns(station, messages))
            else:
                out.extend(L.gaze_columns(station, messages))
        self._columns.clear()
        out.extend(self._stamped)
        self._stamped = []
        for station in sorted(self._dirty_status):
            wall = self._last_wall_ns.get(station) or time.time_ns()
            out.append(L.Stamped(wall, None, (L.status_item(station, self.states[station]),)))
        self._dirty_status.clear()
        L.emit(self.rec, out)

    def log_self_status(self, dropped: int, queued: int) -> None:
        """The dashboard's own counters (fleet tab), stamped with the latest capture time seen: this
        machine's clock must not push the time cursor past the fleet's data."""
        logged = ", ".join(f"{k} {v}" for k, v in sorted(self.counters.logged.items())) or "-"
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(self.counters.skipped.items())) or "none"
        lines = [
            "## dashboard",
            f"**Stations:** {', '.join(sorted(self.states)) or 'none yet'}",
            "",
            f"**Logged:** {logged}",
            "",
            f"**Skipped:** {skipped}",
            "",
            f"**Dropped (queue full):** {dropped}; queued now {queued}",
        ]
        item = L.Item("dashboard/status", rr.TextDocument("\n".join(lines), media_type="text/markdown"))
        wall = self._latest_wall_ns or time.time_ns()
        L.emit(self.rec, [L.Stamped(wall, None, (item,))])
