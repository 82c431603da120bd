"""Checking shards against the catalog: what `m2r shards verify` runs (and the end-to-end tests).

Each catalogued shard is re-read from its first byte: size and sha256 against the catalog, every chunk's
CRC and the data section's CRC (when the writer computed one), a footer, per-stream message counts
against the catalog and against the file's own summary statistics, no seq stored twice, one Foxglove
image per eye per stereo frame (each frame's JPEGs live only there), and the metadata record naming the
same episode. A finished shard on disk with no catalog row is a problem too.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader

from services.common.errors import WireError
from services.common.keys import STREAMS
from services.ingest.catalog import Catalog, EpisodeRecord
from services.ingest.commit import file_sha256
from services.ingest.mcap_records import CHANNEL_IDS, EYE_TOPICS, STREAM_TOPICS
from services.ingest.shard_reader import READ_ERRORS, Salvage, salvage_chunks
from services.ingest.shard_writer import FINAL_SUFFIX, PARTIAL_SUFFIX


@dataclass
class ShardCheck:
    episode_uid: str
    path: str
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass
class VerifyReport:
    checks: list[ShardCheck]
    open_partials: list[str]  # shards being written (or waiting for recovery): not errors

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)


def stereo_problems(salvage: Salvage) -> list[str]:
    """Stereo frames that come back without an eye's JPEG: /stereo stores a frame without them, so an eye
    image missing from the file is that JPEG lost (mcap_records)."""
    missing: collections.Counter[str] = collections.Counter()
    for stream, record in salvage.messages:
        if stream != "stereo":
            continue
        try:
            frame = salvage.stereo_frame(record)
        except WireError as e:
            return [f"stereo seq {record.sequence}: {e}"]
        for eye in EYE_TOPICS:
            if not getattr(frame, eye).jpeg:
                missing[eye] += 1
    return [f"{n} stereo frame(s) without a {eye} JPEG" for eye, n in missing.items()]


def verify_record(home: Path, record: EpisodeRecord) -> ShardCheck:
    path = home / record.path
    check = ShardCheck(record.episode_uid, str(path))
    problems = check.problems
    if not path.is_file():
        problems.append("file is missing")
        return check
    size = path.stat().st_size
    if size != record.bytes:
        problems.append(f"size {size} B, catalog says {record.bytes} B")
    sha = file_sha256(path)
    if sha != record.sha256:
        problems.append(f"sha256 {sha}, catalog says {record.sha256}")

    salvage = salvage_chunks(path)
    if salvage.chunks_bad:
        problems.append(f"{salvage.chunks_bad} chunk(s) fail their CRC or do not decompress")
    if salvage.error:
        problems.append(f"unreadable past some point: {salvage.error}")
    elif not salvage.finished:
        problems.append("no footer: the file was not finished")
    if salvage.data_crc_ok is False:
        problems.append("the data section's CRC does not match")

    counts = collections.Counter(stream for stream, _ in salvage.messages)
    seqs: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for stream, message in salvage.messages:
        seqs[stream][message.sequence] += 1
    for stream in STREAMS:
        expected = record.streams[stream].messages if stream in record.streams else 0
        if counts[stream] != expected:
            problems.append(f"{stream}: {counts[stream]} messages in the file, catalog says {expected}")
        repeated = sum(n - 1 for n in seqs[stream].values() if n > 1)
        if repeated:
            problems.append(f"{stream}: {repeated} seq(s) stored more than once")
    for eye, n in salvage.images.items():
        if n > counts["stereo"]:
            problems.append(f"{n} {eye} images for {counts['stereo']} stereo frames")
    problems.extend(stereo_problems(salvage))
    if sum(counts.values()) != record.messages:
        problems.append(f"{sum(counts.values())} messages in the file, catalog says {record.messages} in all")

    meta = salvage.metadata
    if not meta:
        problems.append("no m2r.episode metadata record")
    else:
        for name in ("episode_uid", "station", "status"):
            if meta.get(name) != str(getattr(record, name)):
                problems.append(
                    f"metadata {name} = {meta.get(name)!r}, catalog says {getattr(record, name)!r}"
                )
    if not problems:
        _check_summary(path, counts, problems)
    return check


def _check_summary(path: Path, counts: collections.Counter, problems: list[str]) -> None:
    """The indexed reader's view (what Foxglove and mcap's seeking reader use) must agree."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f, validate_crcs=True).get_summary()
    except READ_ERRORS as e:
        problems.append(f"the summary section is unreadable: {e}")
        return
    if summary is None or summary.statistics is None:
        problems.append("no summary statistics")
        return
    for stream, topic in STREAM_TOPICS.items():
        n = summary.statistics.channel_message_counts.get(CHANNEL_IDS[topic], 0)
        if n != counts[stream]:
            problems.append(f"{stream}: summary counts {n} messages, the chunks hold {counts[stream]}")


def verify_home(home: Path, catalog: Catalog, uids: list[str] | None = None) -> VerifyReport:
    """Verify every catalogued shard (or those named), and flag shards on disk the catalog lacks."""
    records = catalog.episodes() if not uids else [r for u in uids for r in catalog.find(u)]
    checks = [verify_record(home, r) for r in records]
    shards = home / "shards"
    partials = sorted(str(p) for p in shards.glob(f"*/*{PARTIAL_SUFFIX}")) if shards.is_dir() else []
    if not uids and shards.is_dir():
        known = {r.episode_uid for r in records}
        for path in sorted(shards.glob(f"*/*{FINAL_SUFFIX}")):
            uid = path.name[: -len(FINAL_SUFFIX)]
            if uid not in known:
                checks.append(ShardCheck(uid, str(path), ["shard on disk has no catalog row"]))
    return VerifyReport(checks, partials)
