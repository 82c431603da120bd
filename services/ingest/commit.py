"""Turning an episode into its catalog record, and a finished shard without a row back into one."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

from services.common.keys import STREAMS
from services.ingest.catalog import CatalogError, EpisodeRecord, StreamRecord, record_from_metadata
from services.ingest.episode import Episode
from services.ingest.shard_reader import salvage_chunks

log = logging.getLogger("m2r.ingest")


def build_record(
    ep: Episode, status: str, reason: str, *, ingest_id: str, committed_wall_ns: int
) -> EpisodeRecord:
    """The catalog record of `ep` as it is committed with `status`; file fields are filled in later."""
    lost = ep.lost()
    expected = ep.expected()
    counts = ep.counts()
    return EpisodeRecord(
        episode_uid=ep.uid,
        station=ep.station,
        status=status,
        messages=sum(counts.values()),
        bytes=0,
        sha256="",
        path="",
        committed_wall_ns=committed_wall_ns,
        task=ep.task,
        bottle=ep.bottle,
        rig=ep.rig,
        seed=ep.seed,
        calibration_version=ep.calibration_version,
        task_success=ep.task_success,
        abort_reason="" if status == "committed" else (ep.abort_reason or reason),
        start_wall_ns=ep.first_wall_ns,
        end_wall_ns=ep.last_wall_ns,
        start_mono_ns=ep.first_mono_ns,
        end_mono_ns=ep.last_mono_ns,
        subtasks=[vars(s) for s in ep.subtasks],
        gaps_requested=ep.gaps_requested(),
        duplicates_dropped=ep.duplicates,
        lost=sum(lost.values()),
        recovered_messages=ep.recovered_messages,
        ingest_id=ingest_id,
        streams={s: StreamRecord(counts[s], expected[s], lost[s]) for s in STREAMS},
    )


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def record_of_finished_shard(path: Path, home: Path, station: str, uid: str) -> EpisodeRecord:
    """The catalog record a finished shard's metadata describes (CatalogError if it cannot)."""
    salvage = salvage_chunks(path)
    if not salvage.finished or salvage.error:
        raise CatalogError(f"the file is not a finished shard ({salvage.error or 'no footer'})")
    record = record_from_metadata(
        salvage.metadata,
        size_bytes=path.stat().st_size,
        sha256=file_sha256(path),
        path=str(path.relative_to(home)),
    )
    if record.episode_uid != uid or record.station != station:
        raise CatalogError(f"its metadata names {record.station}/{record.episode_uid}")
    return record


def log_commit(record: EpisodeRecord) -> None:
    """One line per committed episode; loss is logged loudly, stream by stream."""
    log.info(
        "episode %s of %s %s: %d messages, %d lost, %d duplicates dropped, %d gaps requested%s",
        record.episode_uid,
        record.station,
        record.status,
        record.messages,
        record.lost,
        record.duplicates_dropped,
        record.gaps_requested,
        f" ({record.abort_reason})" if record.abort_reason else "",
    )
    if record.lost:
        lost = {s: r.lost for s, r in record.streams.items() if r.lost}
        log.warning(
            "episode %s of %s lost %d messages: %s", record.episode_uid, record.station, record.lost, lost
        )
