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

Compression: zstd (level 1) for data chunks, none for JPEG chunks. Messages are batched by kind, image
messages (/stereo and the two foxglove channels) apart from the rest, and a batch becomes one chunk when
its records reach `chunk_bytes` (a stereo frame's three records always in one chunk), so every chunk holds
one kind.

Why not mcap's `Writer`: it frames every Message record in Python (a dataclass, a BytesIO record builder,
per-message statistics), measured as the shard writer's bound (61 % of its time before this layout), it
applies one codec to every chunk, and it copies each chunk twice more. Here the records written per
message or per chunk — Message, MessageIndex and the Chunk record's header — are packed with `struct`
(`MESSAGE_HEADER`, `message_index`, `chunk_header`); every other record (Header, Schema, Channel,
ChunkIndex, Metadata, MetadataIndex, Statistics, DataEnd, SummaryOffset, Footer) is written by mcap's
own record classes. tests/ingest/test_shard_format.py reads the result back with mcap's seeking and
streaming readers and checks every index against the records it points at. A stereo frame's two
foxglove.CompressedImage messages are serialized around the JPEG bytes (`foxglove_image_parts`, checked
against protobuf's own serialization) instead of copying them into a new message.

Nothing here touches a file: shard_writer.py fills the `Batch`es, hands each closed one to its I/O
threads as a `ChunkJob`, and appends what `ChunkJob.encode` made.
"""

from __future__ import annotations

import functools
import struct
import threading
import zlib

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
ZSTD_LEVEL = 1  # ~1.7x level 3's speed on these chunks for a 3 % larger output (measured)

# Message record: opcode, record length, channel id, sequence, log_time, publish_time; then the data.
MESSAGE_HEADER = struct.Struct("<BQHIQQ")
MESSAGE_FIXED = MESSAGE_HEADER.size - 9  # the record length counts what follows opcode + length
NO_TIME = 1 << 64


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def foxglove_image_parts(jpeg: bytes, frame_id: str, stamp_ns: int) -> tuple[bytes, bytes, bytes]:
    """foxglove.CompressedImage{timestamp, data=jpeg, format="jpeg", frame_id} serialized, in three parts
    whose concatenation is exactly CompressedImage(...).SerializeToString() (field-number order; tested),
    so the JPEG bytes are written as they are instead of being copied into a new message."""
    seconds, nanos = divmod(stamp_ns, 1_000_000_000)
    stamp = (b"\x08" + _varint(seconds) if seconds else b"") + (b"\x10" + _varint(nanos) if nanos else b"")
    head = b"\x0a" + _varint(len(stamp)) + stamp + b"\x12" + _varint(len(jpeg))
    name = frame_id.encode()
    tail = b"\x1a\x04jpeg" + (b"\x22" + _varint(len(name)) + name if name else b"")
    return head, jpeg, tail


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


def message_index(channel_id: int, entries: list[int]) -> bytes:
    """A MessageIndex record: channel id, then (log_time, offset) pairs, `entries` flat."""
    n = len(entries)
    return struct.pack(f"<BQHI{n}Q", Opcode.MESSAGE_INDEX, 6 + 8 * n, channel_id, 8 * n, *entries)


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
    """The records of the chunk being filled, for one codec."""

    __slots__ = ("count", "end", "index", "parts", "size", "start")

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.parts: list[bytes] = []  # Message record headers and data, alternating
        # channel id → its MessageIndex entries, flat: log_time, offset in the chunk, log_time, ...
        self.index: list[list[int]] = [[] for _ in range(len(CHANNEL_IDS) + 1)]
        self.size = 0  # bytes of the records so far = offset of the next one
        self.count = 0
        self.start = NO_TIME
        self.end = -1


_compressors = threading.local()


class ChunkJob:
    """A closed batch on its way to the file: encoded on any I/O thread, then appended in order."""

    __slots__ = (
        "compress", "compression", "count", "counts", "data", "end", "head", "index", "indexes", "number",
        "parts", "size", "start",
    )  # fmt: skip

    def __init__(self, number: int, compress: bool, batch: Batch) -> None:
        self.number, self.compress = number, compress
        self.parts, self.index = batch.parts, batch.index
        self.start, self.end, self.count = batch.start, batch.end, batch.count

    def encode(self) -> None:
        """The Chunk record's header and records, and its MessageIndex records (no file position needed).

        Few, large C calls: crc32, compress and (later) the write and the hash each release the GIL,
        and taking it back can wait for the thread adding messages.
        """
        records = b"".join(self.parts)
        crc = zlib.crc32(records)
        if self.compress:
            zstd = getattr(_compressors, "zstd", None)
            if zstd is None:  # a compressor is not safe to share between threads
                zstd = _compressors.zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
            self.compression, self.data = "zstd", zstd.compress(records)
        else:
            self.compression, self.data = "", records
        self.size = len(records)
        self.head = chunk_header(
            self.start, self.end, self.size, crc, self.compression.encode(), len(self.data)
        )
        self.indexes = [(ch, message_index(ch, entries)) for ch, entries in enumerate(self.index) if entries]
        self.counts = [(ch, len(entries) // 2) for ch, entries in enumerate(self.index) if entries]
        self.parts = self.index = None
