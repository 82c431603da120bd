"""Start-up recovery: every `*.partial` shard a killed ingest left behind becomes an open episode again.

For each partial, the complete chunks (see shard_reader.salvage_chunks: a torn tail loses at most the
chunks in progress) are streamed into a new file `<uid>.mcap.partial.tmp`, which is fsynced and then
renamed over the partial: a crash during recovery leaves the old partial intact and a `.tmp` that the
next start deletes. The episode's (stream, seq) sets are rebuilt from what was kept, so the delivery
protocol fetches only the rest from the master's spool.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from services.common.errors import WireError
from services.common.keys import KeySpaceError, check_name
from services.ingest.episode import Episode
from services.ingest.shard_reader import salvage_chunks
from services.ingest.shard_writer import PARTIAL_SUFFIX, ShardWriter
from services.ingest.validate import validate_stored

log = logging.getLogger("m2r.ingest")

TMP_SUFFIX = ".tmp"


@dataclass(frozen=True)
class PartialShard:
    station: str
    episode_uid: str
    path: Path


@dataclass
class RecoveryReport:
    path: Path
    messages_kept: int = 0
    chunks_ok: int = 0
    chunks_bad: int = 0
    invalid: int = 0  # stored messages that no longer decode or match (should never happen)
    duplicates: int = 0
    torn: str = ""  # why the sequential read stopped, if it did before a footer


def find_partials(shards_dir: Path) -> list[PartialShard]:
    """Every `<shards>/<station>/<uid>.mcap.partial` whose names are valid; others are logged and left."""
    found = []
    for path in sorted(shards_dir.glob(f"*/*{PARTIAL_SUFFIX}")):
        station, uid = path.parent.name, path.name[: -len(PARTIAL_SUFFIX)]
        try:
            check_name("station", station)
            check_name("episode", uid)
        except KeySpaceError as e:
            log.error("ignoring %s: %s", path, e)
            continue
        found.append(PartialShard(station, uid, path))
    return found


def remove_temporaries(shards_dir: Path) -> list[Path]:
    """Delete the `.partial.tmp` files of a recovery that was itself interrupted (its partial is intact)."""
    removed = []
    for path in sorted(shards_dir.glob(f"*/*{PARTIAL_SUFFIX}{TMP_SUFFIX}")):
        path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def recover_partial(
    partial: PartialShard, *, chunk_bytes: int, now_mono_s: float
) -> tuple[Episode, ShardWriter, RecoveryReport]:
    """Rebuild `partial` into a fresh partial holding its complete chunks; return the open episode."""
    salvage = salvage_chunks(partial.path)
    report = RecoveryReport(
        partial.path, chunks_ok=salvage.chunks_ok, chunks_bad=salvage.chunks_bad, torn=salvage.error
    )
    episode = Episode(partial.station, partial.episode_uid, now_mono_s, recovered=True)
    tmp = partial.path.with_name(partial.path.name + TMP_SUFFIX)
    writer = ShardWriter(tmp, chunk_bytes=chunk_bytes)
    try:
        for stream, record in salvage.messages:
            try:
                accepted = validate_stored(
                    partial.station, stream, partial.episode_uid, salvage.payload(stream, record)
                )
            except WireError as e:
                report.invalid += 1
                log.error("recovery of %s: dropping a stored %s message: %s", partial.path, stream, e)
                continue
            if not episode.store(
                stream,
                accepted.seq,
                accepted.message,
                accepted.capture_wall_ns,
                accepted.capture_mono_ns,
                len(accepted.payload),
            ):
                report.duplicates += 1
                continue
            writer.write(stream, accepted.payload, accepted.message, accepted.seq, accepted.capture_wall_ns)
            report.messages_kept += 1
        writer.sync()
        writer.move(partial.path)
    except BaseException:
        writer.discard()
        raise
    episode.recovered_messages = report.messages_kept
    return episode, writer, report


def recover_all(
    shards_dir: Path, catalogued: set[str], chunk_bytes: int, now_mono_s: float
) -> Iterator[tuple[Episode, ShardWriter]]:
    """Recover every partial under `shards_dir`; a partial of an episode already catalogued is removed."""
    for partial in find_partials(shards_dir):
        if partial.episode_uid in catalogued:
            log.warning("%s: episode already catalogued; removing the stale partial", partial.path)
            partial.path.unlink(missing_ok=True)
            continue
        try:
            episode, writer, report = recover_partial(partial, chunk_bytes=chunk_bytes, now_mono_s=now_mono_s)
        except OSError as e:
            log.error("cannot recover %s: %s (left as it is for the next start)", partial.path, e)
            continue
        log.warning(
            "recovered %s: %d messages from %d complete chunks (%d damaged)%s; waiting for its end",
            partial.path,
            report.messages_kept,
            report.chunks_ok,
            report.chunks_bad,
            f", stopped at a torn tail: {report.torn}" if report.torn else "",
        )
        yield episode, writer
