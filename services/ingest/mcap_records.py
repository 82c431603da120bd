"""The bytes of a shard: its channel layout, its MCAP records, and chunks with their codec.

Layout of a shard (channel ids are fixed, so a torn file's chunks can be read without its channels):

    1 /joints  2 /wrench  3 /gaze  5 /events    m2r.v1 messages, the payload bytes as received
    4 /stereo                                   m2r.v1.StereoFrame without its eyes' JPEG bytes
    6 /stereo/left  7 /stereo/right             foxglove.CompressedImage, each eye's JPEG as received
    metadata "m2r.episode"                      counters and labels, written at commit

Each JPEG is stored once, where Foxglove shows it: a stereo frame is split at write
(`stereo_without_jpegs`) and joined back at read (`put_back_jpegs`, by the records' sequence), so a
reader gets the frame as received. Storing the JPEGs in /stereo too, as shards written before did (the
join leaves such frames as they are), made a shard 1.6× its payload, and the second copy's CRC, hash and
write cost the ingest a sixth of its goodput in the transport benchmark (bench/transport.py).

Every message's log_time and publish_time is its capture_wall_ns and its MCAP sequence is its seq
(mod 2^32), so a shard plays back in capture order whatever order messages arrived in.

File order: magic, Header, the Schema and Channel records (outside any chunk, so a reader streaming the
file knows every channel before its first message: `opening_records`), then chunks, each followed by its
MessageIndex records; at the end (`closing_records`), the Metadata record, DataEnd, the summary (schemas,
channels, Statistics, ChunkIndexes, an empty AttachmentIndex group, MetadataIndex, SummaryOffsets) and
the Footer with the summary's CRC: the layout of mcap's own `Writer`. Every chunk carries the CRC of its
records. The data section's CRC in DataEnd is 0 ("not computed", as mcap's Writer leaves it by default):
it would be a third pass over every byte after the chunk CRCs and the SHA-256, which covers the whole
file and which `m2r shards verify` checks against the catalog.

Compression: zstd (level -5) for data chunks, none for JPEG chunks. Messages are batched by kind, image
messages (/stereo and the two foxglove channels) apart from the rest, and a batch becomes one chunk when
its records reach `chunk_bytes` (a stereo frame's three records always in one chunk), so every chunk holds
one kind.

Why not mcap's `Writer`: it frames every Message record in Python (a dataclass, a BytesIO record builder,
per-message statistics), measured as the shard writer's bound (61 % of its time before this layout), it
applies one codec to every chunk, and it copies each chunk twice more. Here the records written per
message or per chunk are packed with `struct` (the Message header, `MESSAGE_HEADER`, and the Chunk
record's, `chunk_header`) or numpy (the MessageIndex records, read off the chunk's Message headers:
`message_indexes`, so adding a message keeps no index); every other record (Header, Schema, Channel,
ChunkIndex, Metadata, MetadataIndex, Statistics, DataEnd, SummaryOffset, Footer) is written by mcap's
own record classes. tests/ingest/test_shard_format.py reads the result back with mcap's seeking and
streaming readers and checks every index against the records it points at. A stereo frame's two
foxglove.CompressedImage messages are serialized around the JPEG bytes (`foxglove_image_parts`, checked
against protobuf's own serialization) instead of copying them into a new message.

Nothing here touches a file: shard_writer.py fills the `Batch`es, hands each closed one to its I/O
threads as a `ChunkJob`, and appends what `ChunkJob.encode` made. `Batch` here is the reference form;
mcap_records_compiled.pyx is the same contract compiled (the same bytes, tested byte for byte), which
frames each record into one reused buffer and indexes it in C, for half the shard writer's CPU
(docs/benchmarks.md §3).
"""

from __future__ import annotations

import functools
import struct
import threading
import zlib
from typing import NamedTuple

import numpy as np
import zstandard
from google.protobuf.message import Message
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, MCAP0_MAGIC
from mcap_protobuf.schema import build_file_descriptor_set

from foxglove.CompressedImage_pb2 import CompressedImage
from m2r.v1.stereo_pb2 import StereoFrame
from services.common import wire
from services.common.keys import STREAMS

METADATA_NAME = "m2r.episode"

STREAM_TOPICS: dict[str, str] = {s: f"/{s}" for s in STREAMS}
EYE_TOPICS: dict[str, str] = {"left": "/stereo/left", "right": "/stereo/right"}
# Registration order fixes the ids: streams 1..5 in STREAMS order, then the two eyes.
CHANNEL_IDS: dict[str, int] = {
    **{topic: i for i, topic in enumerate(STREAM_TOPICS.values(), start=1)},
    **{topic: len(STREAMS) + i for i, topic in enumerate(EYE_TOPICS.values(), start=1)},
}
STREAM_OF_CHANNEL: dict[int, str] = {CHANNEL_IDS[t]: s for s, t in STREAM_TOPICS.items()}
STREAM_CHANNEL: dict[str, int] = {s: CHANNEL_IDS[t] for s, t in STREAM_TOPICS.items()}
IMAGE_CHANNELS: frozenset[int] = frozenset(
    {CHANNEL_IDS["/stereo"], *(CHANNEL_IDS[t] for t in EYE_TOPICS.values())}
)
# A fast level: on the recorded episode's data chunks zstd -5 compresses 1.6x as fast as -1 (0.62 of the
# bytes against 0.55); whole shards are 2.8 % larger and written 12 % faster (measured side by side).
ZSTD_LEVEL = -5

# Message record: opcode, record length, channel id, sequence, log_time, publish_time; then the data.
MESSAGE_HEADER = struct.Struct("<BQHIQQ")
MESSAGE_FIXED = MESSAGE_HEADER.size - 9  # the record length counts what follows opcode + length
_MESSAGE = int(Opcode.MESSAGE)  # struct packs a plain int in half the time of the IntEnum member
NO_TIME = 1 << 64


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


@functools.lru_cache(maxsize=4)  # a stereo frame's two eyes share their stamp
def _stamp_field(stamp_ns: int) -> bytes:
    """CompressedImage's field 1, the google.protobuf.Timestamp, serialized."""
    seconds, nanos = divmod(stamp_ns, 1_000_000_000)
    stamp = (b"\x08" + _varint(seconds) if seconds else b"") + (b"\x10" + _varint(nanos) if nanos else b"")
    return b"\x0a" + _varint(len(stamp)) + stamp


@functools.lru_cache(maxsize=16)  # one per eye's frame id
def _format_and_frame_id(frame_id: str) -> bytes:
    """CompressedImage's fields 3 and 4 (format "jpeg", the frame id), serialized."""
    name = frame_id.encode()
    return b"\x1a\x04jpeg" + (b"\x22" + _varint(len(name)) + name if name else b"")


def foxglove_image_parts(jpeg: bytes, frame_id: str, stamp_ns: int) -> tuple[bytes, bytes, bytes]:
    """foxglove.CompressedImage{timestamp, data=jpeg, format="jpeg", frame_id} serialized, in three parts
    whose concatenation is exactly CompressedImage(...).SerializeToString() (field-number order; tested),
    so the JPEG bytes are written as they are instead of being copied into a new message."""
    return _stamp_field(stamp_ns) + b"\x12" + _varint(len(jpeg)), jpeg, _format_and_frame_id(frame_id)


def stereo_without_jpegs(frame: StereoFrame) -> bytes:
    """What /stereo stores of a stereo frame: the frame serialized with its eyes' JPEG bytes left out."""
    rest = StereoFrame()
    rest.CopyFrom(frame)  # the caller's frame is left whole
    for eye in EYE_TOPICS:
        getattr(rest, eye).ClearField("jpeg")
    return rest.SerializeToString()


def put_back_jpegs(frame: StereoFrame, jpegs: dict[str, bytes]) -> bool:
    """Undo `stereo_without_jpegs` on `frame` (decoded from /stereo, changed in place): each eye's JPEG from
    its foxglove image (`jpegs`, eye → JPEG bytes, where the shard has that eye's image). An eye that still
    carries its JPEG (shards written before the split) keeps it. Whether anything was put back."""
    joined = False
    for eye, jpeg in jpegs.items():
        camera = getattr(frame, eye)
        if jpeg and not camera.jpeg:
            camera.jpeg = jpeg
            joined = True
    return joined


# The Message record header as numpy reads it, so a chunk's index comes from its headers in a few C calls
# (message_indexes) instead of per-message bookkeeping on the thread adding messages.
_HEADER_DTYPE = np.dtype(
    [("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"), ("log_time", "<u8"),
     ("publish_time", "<u8")]
)  # fmt: skip
assert _HEADER_DTYPE.itemsize == MESSAGE_HEADER.size
_INDEX_HEAD = struct.Struct("<BQHI")  # MessageIndex: opcode, record length, channel id, entries' byte length


class ChunkIndexing(NamedTuple):
    """What a chunk's Message headers say of it: its MessageIndex records and the ChunkIndex figures."""

    indexes: list[tuple[int, bytes]]  # (channel id, MessageIndex record), ascending channel ids
    counts: list[tuple[int, int]]  # (channel id, messages)
    count: int
    start: int  # least log_time
    end: int  # greatest log_time
    size: int  # bytes of the records the headers account for


def message_indexes(heads: bytes) -> ChunkIndexing:
    """Index a chunk from the Message record headers of its records, in record order, concatenated.

    Each header holds its record's length, so the records' offsets are a running sum; a channel's
    MessageIndex lists its (log_time, offset) pairs in record order, as mcap's Writer writes them.
    """
    h = np.frombuffer(heads, _HEADER_DTYPE)
    if not len(h) or (h["opcode"] != Opcode.MESSAGE).any():
        raise ValueError("a chunk's headers must be one or more Message record headers")
    sizes = h["length"] + 9  # the length counts what follows the opcode and itself
    log_time = h["log_time"]
    order = np.argsort(h["channel"], kind="stable")  # by channel, record order within one
    entries = np.empty((len(h), 2), "<u8")
    entries[:, 0] = log_time[order]
    entries[:, 1] = (np.cumsum(sizes) - sizes)[order]
    per_channel = np.bincount(h["channel"])
    body = entries.tobytes()
    indexes, counts, at = [], [], 0
    for ch in np.flatnonzero(per_channel).tolist():
        n = int(per_channel[ch])
        part = body[16 * at : 16 * (at + n)]
        indexes.append((ch, _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + len(part), ch, len(part)) + part))
        counts.append((ch, n))
        at += n
    return ChunkIndexing(indexes, counts, len(h), int(log_time.min()), int(log_time.max()), int(sizes.sum()))


def chunk_header(start: int, end: int, size: int, crc: int, compression: bytes, data_size: int) -> bytes:
    """A Chunk record up to its records: times, uncompressed size and CRC, compression, records length."""
    length = 8 + 8 + 8 + 4 + 4 + len(compression) + 8 + data_size
    return (
        struct.pack("<BQQQQII", Opcode.CHUNK, length, start, end, size, crc, len(compression))
        + compression
        + struct.pack("<Q", data_size)
    )


@functools.cache
def _schema_data(message_type: type[Message]) -> bytes:
    return build_file_descriptor_set(message_type).SerializeToString()


def opening_records() -> tuple[list[Schema], list[Channel], bytes]:
    """The shard's schemas and channels (ids fixed by CHANNEL_IDS), and the bytes that open the file:
    magic, Header, then those Schema and Channel records."""
    schemas: list[Schema] = []
    channels: list[Channel] = []
    schema_ids: dict[str, int] = {}

    def schema_id(message_type: type[Message]) -> int:
        name = wire.schema_name(message_type)
        if name not in schema_ids:
            schema_ids[name] = len(schemas) + 1
            schemas.append(
                Schema(schema_ids[name], _schema_data(message_type), SchemaEncoding.Protobuf, name)
            )
        return schema_ids[name]

    def channel(topic: str, message_type: type[Message], metadata: dict[str, str]) -> None:
        sid = schema_id(message_type)
        channels.append(Channel(CHANNEL_IDS[topic], topic, MessageEncoding.Protobuf, metadata, sid))

    for stream, topic in STREAM_TOPICS.items():
        channel(topic, wire.STREAM_MESSAGES[stream], {"stream": stream})
    for eye, topic in EYE_TOPICS.items():
        channel(topic, CompressedImage, {"eye": eye, "source": "/stereo"})
    builder = RecordBuilder()
    Header(profile="", library=f"m2r-ingest {LIBRARY_IDENTIFIER}").write(builder)
    for record in (*schemas, *channels):
        record.write(builder)
    return schemas, channels, MCAP0_MAGIC + builder.end()


def closing_records(
    pos: int,
    metadata: dict[str, str],
    schemas: list[Schema],
    channels: list[Channel],
    chunk_indexes: list[ChunkIndex],
    statistics: Statistics,
) -> tuple[bytes, bytes, bytes]:
    """What ends a shard whose chunks end at `pos`, as mcap's Writer.finish lays it out: the Metadata
    record, DataEnd, and the summary with the footer and the closing magic."""
    builder = RecordBuilder()
    Metadata(name=METADATA_NAME, metadata=metadata).write(builder)
    record = builder.end()
    metadata_index = MetadataIndex(offset=pos, length=len(record), name=METADATA_NAME)
    DataEnd(data_section_crc=0).write(builder)  # 0: not computed (see the module docstring)
    data_end = builder.end()

    summary_start = pos + len(record) + len(data_end)
    groups: list[SummaryOffset] = []

    def group(opcode: Opcode, records) -> None:
        start = builder.count
        for r in records:
            r.write(builder)
        groups.append(SummaryOffset(opcode, summary_start + start, builder.count - start))

    group(Opcode.SCHEMA, schemas)
    group(Opcode.CHANNEL, channels)
    group(Opcode.STATISTICS, [statistics])
    group(Opcode.CHUNK_INDEX, chunk_indexes)
    group(Opcode.ATTACHMENT_INDEX, [])
    group(Opcode.METADATA_INDEX, [metadata_index])
    summary_offset_start = summary_start + builder.count
    for offset in groups:
        offset.write(builder)
    summary = builder.end()
    footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
    summary_crc = zlib.crc32(footer_head, zlib.crc32(summary))
    Footer(summary_start, summary_offset_start, summary_crc).write(builder)
    return record, data_end, summary + builder.end() + MCAP0_MAGIC


class Batch:
    """The chunk being filled, for one codec: Message records only. This is the reference form (the
    compiled one, mcap_records_compiled.Batch, frames into one reused buffer; shard_writer.py takes it
    where it is built): each record is kept as its header (packed with MESSAGE_HEADER) followed by its
    data in one or more parts, and everything the chunk's index needs is in those headers
    (message_indexes), so adding a message is two appends.

    `add` calls `on_full(batch)` once the records reach `limit` bytes; `add_parts` does not (the caller
    closes the chunk after a whole stereo frame). `take` hands the records over as the closed chunk
    (`JoinedRecords`) and starts an empty batch."""

    __slots__ = ("_multipart", "heads", "limit", "on_full", "parts", "size")

    def __init__(self, limit: int, on_full, *, multipart: bool = False) -> None:
        self.limit, self.on_full, self._multipart = limit, on_full, multipart
        self._reset()

    def _reset(self) -> None:
        self.parts: list[bytes] = []
        # Where the headers are in parts: None when every message's data is one part (parts alternate
        # header, data); else the index in parts of each header.
        self.heads: list[int] | None = [] if self._multipart else None
        self.size = 0  # bytes of the records so far

    def add(self, channel: int, sequence: int, log_time: int, data: bytes) -> None:
        if self.heads is not None:
            self.add_parts(channel, sequence, log_time, (data,))
        else:
            parts = self.parts
            parts.append(
                MESSAGE_HEADER.pack(
                    _MESSAGE, MESSAGE_FIXED + len(data), channel, sequence, log_time, log_time
                )
            )
            parts.append(data)
            self.size += MESSAGE_HEADER.size + len(data)
        if self.size >= self.limit:
            self.on_full(self)

    def add_parts(self, channel: int, sequence: int, log_time: int, parts: tuple[bytes, ...]) -> None:
        if self.heads is None:
            raise TypeError("add_parts needs a Batch(multipart=True)")
        n = sum(len(d) for d in parts)
        self.heads.append(len(self.parts))
        self.parts.append(
            MESSAGE_HEADER.pack(_MESSAGE, MESSAGE_FIXED + n, channel, sequence, log_time, log_time)
        )
        self.parts += parts
        self.size += MESSAGE_HEADER.size + n

    @property
    def messages(self) -> int:
        return len(self.parts) // 2 if self.heads is None else len(self.heads)

    def take(self) -> JoinedRecords:
        taken = JoinedRecords(self.parts, self.heads)
        self._reset()
        return taken


class JoinedRecords:
    """A closed chunk of the reference Batch: its records joined when it is encoded."""

    __slots__ = ("heads", "parts")

    def __init__(self, parts: list[bytes], heads: list[int] | None) -> None:
        self.parts, self.heads = parts, heads

    def records(self) -> bytes:
        return b"".join(self.parts)

    def indexing(self) -> ChunkIndexing:
        heads = self.parts[0::2] if self.heads is None else [self.parts[i] for i in self.heads]
        return message_indexes(b"".join(heads))

    def release(self) -> None:
        self.parts = self.heads = None


_compressors = threading.local()


class ChunkJob:
    """A closed batch on its way to the file: encoded on any I/O thread, then appended in order."""

    __slots__ = (
        "closed", "compress", "compression", "count", "counts", "data", "end", "head", "indexes", "number",
        "size", "start",
    )  # fmt: skip

    def __init__(self, number: int, compress: bool, closed) -> None:
        self.number, self.compress = number, compress
        self.closed = closed  # Batch.take()'s result: JoinedRecords or mcap_records_compiled.Records

    def encode(self) -> None:
        """The Chunk record's header and records, and its MessageIndex records (no file position needed).

        Few, large C calls: crc32, compress and (later) the write and the hash each release the GIL,
        and taking it back can wait for the thread adding messages.
        """
        records = self.closed.records()
        indexing = self.closed.indexing()
        if indexing.size != len(records):  # a header whose length is not its record's: a bug, not data
            raise RuntimeError(f"chunk records are {len(records)} bytes, their headers say {indexing.size}")
        crc = zlib.crc32(records)
        if self.compress:
            zstd = getattr(_compressors, "zstd", None)
            if zstd is None:  # a compressor is not safe to share between threads
                zstd = _compressors.zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
            self.compression, self.data = "zstd", zstd.compress(records)
            del records
            self.release()  # compressed: the records' buffer is free already
        else:
            self.compression, self.data = "", records
        self.size = indexing.size
        self.indexes, self.counts = indexing.indexes, indexing.counts
        self.count, self.start, self.end = indexing.count, indexing.start, indexing.end
        self.head = chunk_header(
            self.start, self.end, self.size, crc, self.compression.encode(), len(self.data)
        )

    def release(self) -> None:
        """Once the chunk is written (or compressed): the batch's buffer may be reused."""
        if self.closed is not None:
            closed, self.closed = self.closed, None
            if getattr(self, "data", None) is closed:
                self.data = None
            closed.release()
