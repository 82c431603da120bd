"""Reading shards back: the messages of each stream, the Foxglove images, the metadata record.

`salvage_chunks` reads a file that may be torn (a killed writer) or damaged, chunk by chunk, keeping
every chunk that is complete and passes its CRC; recovery and `m2r shards verify` both use it.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer, Message, Metadata
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from services.common import wire
from services.ingest.mcap_records import CHANNEL_IDS, EYE_TOPICS, METADATA_NAME, STREAM_OF_CHANNEL

# What a torn or damaged file can raise while its records are parsed. A damaged length field makes mcap
# try to read or allocate that many bytes: MemoryError and OverflowError here mean a corrupt length
# (found by fuzzing flipped bits and truncations), not an exhausted machine.
READ_ERRORS = (
    McapError, CRCValidationError, zstandard.ZstdError, struct.error, ValueError, EOFError, MemoryError,
    OverflowError,
)  # fmt: skip
# No chunk the ingest writes is near this; a larger uncompressed_size is a damaged chunk header.
MAX_CHUNK_BYTES = 1 << 30


@dataclass
class ShardContents:
    metadata: dict[str, str]
    # stream → [(seq, payload bytes)] sorted by seq (payloads exactly as stored).
    messages: dict[str, list[tuple[int, bytes]]]
    # eye ("left", "right") → number of foxglove.CompressedImage messages.
    images: dict[str, int]

    def seqs(self, stream: str) -> list[int]:
        return [seq for seq, _ in self.messages.get(stream, [])]


def read_shard(path: Path) -> ShardContents:
    """Read a committed shard with mcap's indexed reader, validating chunk CRCs."""
    messages: dict[str, list[tuple[int, bytes]]] = {}
    images = dict.fromkeys(EYE_TOPICS, 0)
    eye_of_topic = {t: e for e, t in EYE_TOPICS.items()}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            stream = channel.metadata.get("stream")
            if stream in wire.STREAM_MESSAGES:
                seq = wire.decode(wire.STREAM_MESSAGES[stream], message.data).header.seq
                messages.setdefault(stream, []).append((seq, message.data))
            elif channel.topic in eye_of_topic:
                images[eye_of_topic[channel.topic]] += 1
        metadata = {}
        for record in reader.iter_metadata():
            if record.name == METADATA_NAME:
                metadata = dict(record.metadata)
    for items in messages.values():
        items.sort(key=lambda item: item[0])
    return ShardContents(metadata, messages, images)


@dataclass
class Salvage:
    """What a sequential, chunk-by-chunk read of a shard found."""

    messages: list[tuple[str, Message]] = field(default_factory=list)  # (stream, record), file order
    images: dict[str, int] = field(default_factory=lambda: dict.fromkeys(EYE_TOPICS, 0))
    chunks_ok: int = 0
    chunks_bad: int = 0  # complete chunks whose CRC or compression is damaged
    metadata: dict[str, str] = field(default_factory=dict)
    finished: bool = False  # a footer was reached (the file was finished, not torn)
    error: str = ""  # why reading stopped early: the torn tail, or damage outside chunks
    data_crc_ok: bool | None = None  # the data section's CRC (finished files only)


def salvage_chunks(path: Path) -> Salvage:
    """Read `path` record by record, keeping each chunk that is complete and passes its CRC."""
    out = Salvage()
    eye_of_channel = {CHANNEL_IDS[t]: e for e, t in EYE_TOPICS.items()}
    size = path.stat().st_size
    with open(path, "rb") as f:
        # validate_crcs here checks the data section's CRC at DataEnd; chunk CRCs are checked below.
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=max(size, 1))
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    try:
                        if record.uncompressed_size > MAX_CHUNK_BYTES:
                            raise ValueError(f"chunk claims {record.uncompressed_size} B uncompressed")
                        inner = breakup_chunk(record, validate_crc=True)
                    except READ_ERRORS:
                        out.chunks_bad += 1
                        continue
                    out.chunks_ok += 1
                    for item in inner:
                        if isinstance(item, Message):
                            _keep(out, item, eye_of_channel)
                elif isinstance(record, Message):
                    _keep(out, record, eye_of_channel)
                elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                    out.metadata = dict(record.metadata)
                elif isinstance(record, DataEnd):
                    out.data_crc_ok = True if record.data_section_crc else None
                elif isinstance(record, Footer):
                    out.finished = True
        except CRCValidationError as e:
            if isinstance(e.record, DataEnd):
                out.data_crc_ok = False
            out.error = str(e)
        except READ_ERRORS as e:
            out.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
    return out


def _keep(out: Salvage, record: Message, eye_of_channel: dict[int, str]) -> None:
    stream = STREAM_OF_CHANNEL.get(record.channel_id)
    if stream is not None:
        out.messages.append((stream, record))
    elif record.channel_id in eye_of_channel:
        out.images[eye_of_channel[record.channel_id]] += 1


def iter_stream_payloads(salvage: Salvage) -> Iterator[tuple[str, bytes]]:
    for stream, record in salvage.messages:
        yield stream, record.data
