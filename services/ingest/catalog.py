"""The catalog: one SQLite row per committed episode (`M2R_HOME/catalog.sqlite`, WAL mode).

The ingest is the only writer; readers (`m2r shards`, the dashboard, the trainer's datasets) open it
with `Catalog.open_readonly` and may run while the ingest writes. Paths are stored relative to
M2R_HOME so a data directory can be moved as a whole.

    episodes         one row per episode: labels, capture times, totals, shard file, status
    episode_streams  one row per (episode, stream): messages stored, expected, lost
    schema_version   the version of this layout (SCHEMA_VERSION)
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from services.common.errors import M2RError
from services.common.keys import STREAMS

SCHEMA_VERSION = 1
CATALOG_FILE = "catalog.sqlite"
STATUSES: tuple[str, ...] = ("committed", "aborted", "recovered")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS episodes (
    episode_uid TEXT PRIMARY KEY,
    station TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('committed', 'aborted', 'recovered')),
    task TEXT NOT NULL DEFAULT '',
    bottle TEXT NOT NULL DEFAULT '',
    rig TEXT NOT NULL DEFAULT '',
    seed INTEGER,
    calibration_version TEXT NOT NULL DEFAULT '',
    task_success INTEGER,
    abort_reason TEXT NOT NULL DEFAULT '',
    start_wall_ns INTEGER,
    end_wall_ns INTEGER,
    start_mono_ns INTEGER,
    end_mono_ns INTEGER,
    subtasks_json TEXT NOT NULL DEFAULT '[]',
    messages INTEGER NOT NULL,
    gaps_requested INTEGER NOT NULL DEFAULT 0,
    duplicates_dropped INTEGER NOT NULL DEFAULT 0,
    lost INTEGER NOT NULL DEFAULT 0,
    recovered_messages INTEGER NOT NULL DEFAULT 0,
    bytes INTEGER NOT NULL,
    sha256 TEXT NOT NULL,
    path TEXT NOT NULL,
    committed_wall_ns INTEGER NOT NULL,
    ingest_id TEXT NOT NULL DEFAULT ''
);
CREATE INDEX IF NOT EXISTS episodes_by_station ON episodes (station, committed_wall_ns);
CREATE INDEX IF NOT EXISTS episodes_by_status ON episodes (status, committed_wall_ns);
CREATE TABLE IF NOT EXISTS episode_streams (
    episode_uid TEXT NOT NULL REFERENCES episodes (episode_uid) ON DELETE CASCADE,
    stream TEXT NOT NULL,
    messages INTEGER NOT NULL,
    expected INTEGER,
    lost INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (episode_uid, stream)
);
"""

_EPISODE_COLUMNS = [
    "episode_uid",
    "station",
    "status",
    "task",
    "bottle",
    "rig",
    "seed",
    "calibration_version",
    "task_success",
    "abort_reason",
    "start_wall_ns",
    "end_wall_ns",
    "start_mono_ns",
    "end_mono_ns",
    "subtasks_json",
    "messages",
    "gaps_requested",
    "duplicates_dropped",
    "lost",
    "recovered_messages",
    "bytes",
    "sha256",
    "path",
    "committed_wall_ns",
    "ingest_id",
]


class CatalogError(M2RError):
    """The catalog cannot be opened, has another schema version, or refused a row."""


@dataclass
class StreamRecord:
    messages: int
    expected: int | None = None  # from the end event; None when the episode never ended
    lost: int = 0


@dataclass
class EpisodeRecord:
    """Everything the catalog knows about one episode."""

    episode_uid: str
    station: str
    status: str  # one of STATUSES
    messages: int
    bytes: int
    sha256: str
    path: str  # relative to M2R_HOME, e.g. "shards/station-1/<uid>.mcap"
    committed_wall_ns: int
    task: str = ""
    bottle: str = ""
    rig: str = ""
    seed: int | None = None
    calibration_version: str = ""
    task_success: bool | None = None
    abort_reason: str = ""
    start_wall_ns: int | None = None
    end_wall_ns: int | None = None
    start_mono_ns: int | None = None
    end_mono_ns: int | None = None
    subtasks: list[dict] = field(default_factory=list)  # [{subtask, capture_wall_ns, capture_mono_ns, seq}]
    gaps_requested: int = 0
    duplicates_dropped: int = 0
    lost: int = 0
    recovered_messages: int = 0
    ingest_id: str = ""
    streams: dict[str, StreamRecord] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    def stream_counts(self) -> dict[str, int]:
        return {s: r.messages for s, r in self.streams.items()}


class Catalog:
    """The catalog database. Not shared between threads: open one per thread."""

    def __init__(self, path: Path, *, readonly: bool = False) -> None:
        self.path = path
        try:
            if readonly:
                if not path.exists():
                    raise CatalogError(f"no catalog at {path} (has the ingest committed anything?)")
                self._db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10.0)
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(path, timeout=10.0, isolation_level=None)
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=FULL")
                self._db.execute("PRAGMA foreign_keys=ON")
                self._db.executescript(_SCHEMA)
                self._init_version()
            self._check_version()
        except sqlite3.Error as e:
            raise CatalogError(_db_error(f"cannot open the catalog {path}", e)) from None

    @classmethod
    def open_readonly(cls, home: Path) -> Catalog:
        return cls(home / CATALOG_FILE, readonly=True)

    @classmethod
    def open(cls, home: Path) -> Catalog:
        return cls(home / CATALOG_FILE)

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> Catalog:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def _init_version(self) -> None:
        if self._db.execute("SELECT COUNT(*) FROM schema_version").fetchone()[0] == 0:
            self._db.execute("INSERT INTO schema_version (version) VALUES (?)", (SCHEMA_VERSION,))

    def _check_version(self) -> None:
        row = self._db.execute("SELECT MAX(version) FROM schema_version").fetchone()
        if row is None or row[0] != SCHEMA_VERSION:
            raise CatalogError(
                f"catalog {self.path} has schema version {row and row[0]}, this m2r reads {SCHEMA_VERSION}"
            )

    # -- writing ------------------------------------------------------------------------------------
    def insert(self, record: EpisodeRecord) -> None:
        """Add one episode and its streams in one transaction; CatalogError if the uid is already there."""
        if record.status not in STATUSES:
            raise CatalogError(f"episode {record.episode_uid}: unknown status {record.status!r}")
        values = _row_values(record)
        try:
            self._db.execute("BEGIN IMMEDIATE")
            self._db.execute(
                f"INSERT INTO episodes ({', '.join(_EPISODE_COLUMNS)}) "
                f"VALUES ({', '.join('?' * len(_EPISODE_COLUMNS))})",
                values,
            )
            self._db.executemany(
                "INSERT INTO episode_streams (episode_uid, stream, messages, expected, lost) "
                "VALUES (?, ?, ?, ?, ?)",
                [
                    (record.episode_uid, stream, s.messages, s.expected, s.lost)
                    for stream, s in record.streams.items()
                ],
            )
            self._db.execute("COMMIT")
        except sqlite3.Error as e:
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
            raise CatalogError(f"cannot add episode {record.episode_uid} to {self.path}: {e}") from None

    # -- reading ------------------------------------------------------------------------------------
    def get(self, episode_uid: str) -> EpisodeRecord | None:
        rows = self._select("WHERE e.episode_uid = ?", (episode_uid,))
        return rows[0] if rows else None

    def find(self, uid_prefix: str) -> list[EpisodeRecord]:
        """Episodes whose uid starts with `uid_prefix` (a short prefix is enough to name one)."""
        escaped = uid_prefix.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
        return self._select("WHERE e.episode_uid LIKE ? ESCAPE '\\'", (escaped + "%",))

    def episodes(
        self,
        *,
        station: str | None = None,
        statuses: Iterable[str] | None = None,
        since_wall_ns: int | None = None,
        limit: int | None = None,
    ) -> list[EpisodeRecord]:
        """Episodes in commit order, optionally filtered by station, status and commit time."""
        where, params = [], []
        if station is not None:
            where.append("e.station = ?")
            params.append(station)
        if statuses:
            statuses = list(statuses)
            where.append(f"e.status IN ({', '.join('?' * len(statuses))})")
            params.extend(statuses)
        if since_wall_ns is not None:
            where.append("e.committed_wall_ns >= ?")
            params.append(since_wall_ns)
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        if limit is not None:
            clause += f" ORDER BY e.committed_wall_ns DESC LIMIT {int(limit)}"
            return list(reversed(self._select(clause, tuple(params), ordered=True)))
        return self._select(clause, tuple(params))

    def known_episodes(self) -> dict[str, tuple[str, str, str]]:
        """uid → (station, status, sha256) of every catalogued episode (the ingest keeps this in memory)."""
        try:
            rows = self._db.execute("SELECT episode_uid, station, status, sha256 FROM episodes").fetchall()
        except sqlite3.Error as e:
            raise CatalogError(_db_error(f"cannot read the catalog {self.path}", e)) from None
        return {uid: (station, status, sha) for uid, station, status, sha in rows}

    def totals_by_station(self) -> dict[str, dict[str, int]]:
        """station → {status: episodes, "messages": n, "lost": n, "bytes": n} (for dashboards)."""
        try:
            rows = self._db.execute(
                "SELECT station, status, COUNT(*), SUM(messages), SUM(lost), SUM(bytes) FROM episodes "
                "GROUP BY station, status"
            ).fetchall()
        except sqlite3.Error as e:
            raise CatalogError(_db_error(f"cannot read the catalog {self.path}", e)) from None
        out: dict[str, dict[str, int]] = {}
        for station, status, n, messages, lost, size in rows:
            totals = out.setdefault(station, {"messages": 0, "lost": 0, "bytes": 0})
            totals[status] = n
            totals["messages"] += messages or 0
            totals["lost"] += lost or 0
            totals["bytes"] += size or 0
        return out

    def _select(self, clause: str, params: tuple, *, ordered: bool = False) -> list[EpisodeRecord]:
        columns = ", ".join(f"e.{c}" for c in _EPISODE_COLUMNS)
        order = "" if ordered else " ORDER BY e.committed_wall_ns, e.episode_uid"
        try:
            rows = self._db.execute(f"SELECT {columns} FROM episodes e {clause}{order}", params).fetchall()
            records = [_record(dict(zip(_EPISODE_COLUMNS, row, strict=True))) for row in rows]
            if records:
                by_uid = {r.episode_uid: r for r in records}
                marks = ", ".join("?" * len(by_uid))
                for uid, stream, messages, expected, lost in self._db.execute(
                    "SELECT episode_uid, stream, messages, expected, lost FROM episode_streams "
                    f"WHERE episode_uid IN ({marks})",
                    tuple(by_uid),
                ):
                    by_uid[uid].streams[stream] = StreamRecord(messages, expected, lost)
                order_of = {s: i for i, s in enumerate(STREAMS)}
                for r in records:
                    r.streams = dict(sorted(r.streams.items(), key=lambda kv: order_of.get(kv[0], 99)))
            return records
        except sqlite3.Error as e:
            raise CatalogError(_db_error(f"cannot read the catalog {self.path}", e)) from None


def _db_error(what: str, e: sqlite3.Error) -> str:
    """`what` failed with `e`; for a damaged file, also how to get a catalog back."""
    if getattr(e, "sqlite_errorname", "") not in ("SQLITE_CORRUPT", "SQLITE_NOTADB"):
        return f"{what}: {e}"
    # Every finished shard carries its own row (record_to_metadata): the ingest re-adds missing ones.
    return (
        f"{what}: {e}: the file is damaged; restore it from a backup, or stop the ingest, move it aside "
        "with its -wal and -shm files and start the ingest again, which rebuilds the catalog from the "
        "shards' own metadata"
    )


def _row_values(r: EpisodeRecord) -> tuple:
    seed = r.seed if r.seed is None or r.seed < (1 << 63) else None  # SQLite integers are signed 64-bit
    values = {
        **{c: getattr(r, c, None) for c in _EPISODE_COLUMNS if c != "subtasks_json"},
        "seed": seed,
        "task_success": None if r.task_success is None else int(r.task_success),
        "subtasks_json": json.dumps(r.subtasks),
    }
    return tuple(values[c] for c in _EPISODE_COLUMNS)


def _record(row: dict) -> EpisodeRecord:
    subtasks = json.loads(row.pop("subtasks_json") or "[]")
    success = row.pop("task_success")
    return EpisodeRecord(**row, subtasks=subtasks, task_success=None if success is None else bool(success))


# -- the same record inside the shard: the MCAP metadata record "m2r.episode" -------------------------
METADATA_FORMAT = "m2r.episode/1"
# Fields only the commit knows after the file is closed; the metadata cannot hold them.
_FILE_FIELDS = ("bytes", "sha256", "path")


def record_to_metadata(record: EpisodeRecord) -> dict[str, str]:
    """The string map written into the shard, from which `record_from_metadata` rebuilds the record."""
    out = {"format": METADATA_FORMAT}
    for name, value in record.to_dict().items():
        if name in _FILE_FIELDS:
            continue
        if name in ("streams", "subtasks"):
            out[name] = json.dumps(value, sort_keys=True)
        elif value is None:
            out[name] = ""
        elif isinstance(value, bool):
            out[name] = "true" if value else "false"
        else:
            out[name] = str(value)
    return out


def record_from_metadata(meta: dict[str, str], *, size_bytes: int, sha256: str, path: str) -> EpisodeRecord:
    """Rebuild a catalog row from a shard's metadata (for a shard whose row was never written)."""
    if meta.get("format") != METADATA_FORMAT:
        raise CatalogError(f"shard metadata format {meta.get('format')!r} is not {METADATA_FORMAT!r}")

    def integer(name: str) -> int | None:
        text = meta.get(name, "")
        return int(text) if text else None

    try:
        streams = {s: StreamRecord(**v) for s, v in json.loads(meta.get("streams", "{}")).items()}
        success = meta.get("task_success", "")
        return EpisodeRecord(
            episode_uid=meta["episode_uid"],
            station=meta["station"],
            status=meta["status"],
            messages=int(meta["messages"]),
            bytes=size_bytes,
            sha256=sha256,
            path=path,
            committed_wall_ns=int(meta["committed_wall_ns"]),
            task=meta.get("task", ""),
            bottle=meta.get("bottle", ""),
            rig=meta.get("rig", ""),
            seed=integer("seed"),
            calibration_version=meta.get("calibration_version", ""),
            task_success=None if not success else success == "true",
            abort_reason=meta.get("abort_reason", ""),
            start_wall_ns=integer("start_wall_ns"),
            end_wall_ns=integer("end_wall_ns"),
            start_mono_ns=integer("start_mono_ns"),
            end_mono_ns=integer("end_mono_ns"),
            subtasks=json.loads(meta.get("subtasks", "[]")),
            gaps_requested=int(meta.get("gaps_requested", "0")),
            duplicates_dropped=int(meta.get("duplicates_dropped", "0")),
            lost=int(meta.get("lost", "0")),
            recovered_messages=int(meta.get("recovered_messages", "0")),
            ingest_id=meta.get("ingest_id", ""),
            streams=streams,
        )
    except (KeyError, ValueError, TypeError) as e:
        raise CatalogError(f"shard metadata is incomplete or malformed: {e!r}") from None
