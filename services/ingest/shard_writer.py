"""One MCAP shard per episode: a channel per stream holding the received bytes, plus Foxglove images.

Layout of a shard (channel ids are fixed, so a torn file's chunks can be read without its channels):

    1 /joints  2 /wrench  3 /gaze  4 /stereo  5 /events     m2r.v1 messages, the payload bytes as received
    6 /stereo/left  7 /stereo/right                          foxglove.CompressedImage, the same JPEG bytes
    metadata "m2r.episode"                                   counters and labels, written at commit

Every message's log_time and publish_time is its capture_wall_ns and its MCAP sequence is its seq
(mod 2^32), so a shard plays back in capture order whatever order messages arrived in.

Compression: zstd for data chunks, none for JPEG chunks. mcap 1.6.0's `Writer` applies the one codec it
was constructed with to every chunk (`Writer.__finalize_chunk` reads `self.__compression`) and has no
per-chunk or per-channel option. So messages are batched here by kind, image messages (/stereo and the
two foxglove channels) apart from the rest; when a batch reaches `chunk_bytes` the Writer's codec is set
for that kind, the batch is added and closed as one chunk with the public `Writer.flush()`. The Writer's
own size trigger is disabled, so every chunk holds one kind. The codec switch sets the Writer's
name-mangled private attribute: mcap is pinned at 1.6.0 and tests/ingest/test_shard_writer.py checks
every chunk's codec, so an upgrade that breaks this fails a test; if the attribute is ever gone, every
chunk is zstd and a warning says so. A crash loses at most the two batches in progress (never acked).

Crash safety: the file is written as `<uid>.mcap.partial`; `finish` writes the metadata and summary,
fsyncs, renames to `<uid>.mcap` and fsyncs the directory. The sha256 is computed from the bytes as they
are written (one pass; `m2r shards verify` re-reads the file to check it).
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from google.protobuf.message import Message
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from foxglove.CompressedImage_pb2 import CompressedImage
from services.common import wire
from services.common.keys import STREAMS

log = logging.getLogger("m2r.ingest")

PARTIAL_SUFFIX = ".mcap.partial"
FINAL_SUFFIX = ".mcap"
METADATA_NAME = "m2r.episode"

STREAM_TOPICS: dict[str, str] = {s: f"/{s}" for s in STREAMS}
EYE_TOPICS: dict[str, str] = {"left": "/stereo/left", "right": "/stereo/right"}
# Registration order fixes the ids: streams 1..5 in STREAMS order, then the two eyes.
CHANNEL_IDS: dict[str, int] = {
    **{topic: i for i, topic in enumerate(STREAM_TOPICS.values(), start=1)},
    **{topic: len(STREAMS) + i for i, topic in enumerate(EYE_TOPICS.values(), start=1)},
}
STREAM_OF_CHANNEL: dict[int, str] = {CHANNEL_IDS[t]: s for s, t in STREAM_TOPICS.items()}
IMAGE_CHANNELS: frozenset[int] = frozenset(
    {CHANNEL_IDS["/stereo"], *(CHANNEL_IDS[t] for t in EYE_TOPICS.values())}
)
_COMPRESSION_ATTR = "_Writer__compression"  # mcap 1.6.0's private field read at each chunk's end


def partial_path(shards_dir: Path, station: str, episode_uid: str) -> Path:
    return shards_dir / station / f"{episode_uid}{PARTIAL_SUFFIX}"


def final_path(shards_dir: Path, station: str, episode_uid: str) -> Path:
    return shards_dir / station / f"{episode_uid}{FINAL_SUFFIX}"


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _HashingFile:
    """The file object mcap writes to: passes bytes through and hashes them on the way."""

    def __init__(self, f) -> None:
        self._f = f
        self.sha256 = hashlib.sha256()

    def write(self, data: bytes) -> int:
        self.sha256.update(data)
        return self._f.write(data)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        self._f.flush()


@dataclass(frozen=True)
class CommittedShard:
    path: Path
    sha256: str
    size_bytes: int


class ShardWriter:
    """Writes one episode's shard; not thread-safe (the ingest's writer thread owns it)."""

    def __init__(self, path: Path, *, chunk_bytes: int) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._chunk_bytes = chunk_bytes
        self._file = open(path, "wb")  # noqa: SIM115 - closed in finish()/close()
        self._out = _HashingFile(self._file)
        self._mcap = Writer(
            self._out,
            chunk_size=1 << 62,  # chunks are closed here, one kind at a time (see the module docstring)
            compression=CompressionType.ZSTD,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._per_chunk_codec = hasattr(self._mcap, _COMPRESSION_ATTR)
        if not self._per_chunk_codec:
            log.warning("this mcap Writer has no per-chunk codec switch: JPEG chunks will be zstd too")
        self._mcap.start(profile="", library=f"m2r-ingest {LIBRARY_IDENTIFIER}")
        # Messages waiting for their chunk, by codec: (channel, log_time, data, sequence).
        self._pending: dict[CompressionType, list[tuple[int, int, bytes, int]]] = {
            CompressionType.ZSTD: [],
            CompressionType.NONE: [],
        }
        self._pending_bytes = dict.fromkeys(self._pending, 0)
        self._closed = False
        self._register_channels()

    def _register_channels(self) -> None:
        schema_ids: dict[str, int] = {}

        def schema_id(message_type: type[Message]) -> int:
            name = wire.schema_name(message_type)
            if name not in schema_ids:
                schema_ids[name] = self._mcap.register_schema(
                    name=name,
                    encoding=SchemaEncoding.Protobuf,
                    data=build_file_descriptor_set(message_type).SerializeToString(),
                )
            return schema_ids[name]

        for stream, topic in STREAM_TOPICS.items():
            cid = self._mcap.register_channel(
                topic, MessageEncoding.Protobuf, schema_id(wire.STREAM_MESSAGES[stream]), {"stream": stream}
            )
            self._check_channel_id(topic, cid)
        for eye, topic in EYE_TOPICS.items():
            cid = self._mcap.register_channel(
                topic, MessageEncoding.Protobuf, schema_id(CompressedImage), {"eye": eye, "source": "/stereo"}
            )
            self._check_channel_id(topic, cid)

    @staticmethod
    def _check_channel_id(topic: str, cid: int) -> None:
        if cid != CHANNEL_IDS[topic]:  # registration order is the channel-id contract of CHANNEL_IDS
            raise RuntimeError(f"mcap gave channel {topic} id {cid}, expected {CHANNEL_IDS[topic]}")

    @property
    def size_bytes(self) -> int:
        return self._out.tell()

    # -- writing ------------------------------------------------------------------------------------
    def write(self, stream: str, payload: bytes, message: Message, seq: int, capture_wall_ns: int) -> None:
        """Append one message: `payload` exactly as received; `message` is its decoded form."""
        channel = CHANNEL_IDS[STREAM_TOPICS[stream]]
        sequence = seq & 0xFFFFFFFF
        if stream != "stereo":
            self._add(CompressionType.ZSTD, channel, capture_wall_ns, payload, sequence)
            return
        self._add(CompressionType.NONE, channel, capture_wall_ns, payload, sequence)
        for eye, topic in EYE_TOPICS.items():
            camera = getattr(message, eye)
            if not camera.jpeg:
                continue
            image = CompressedImage(data=camera.jpeg, format="jpeg", frame_id=camera.frame_id)
            image.timestamp.FromNanoseconds(capture_wall_ns)
            self._add(
                CompressionType.NONE, CHANNEL_IDS[topic], capture_wall_ns, image.SerializeToString(), sequence
            )

    def _add(self, codec: CompressionType, channel: int, log_time: int, data: bytes, sequence: int) -> None:
        self._pending[codec].append((channel, log_time, data, sequence))
        self._pending_bytes[codec] += len(data)
        if self._pending_bytes[codec] >= self._chunk_bytes:
            self._write_chunk(codec)

    def _write_chunk(self, codec: CompressionType) -> None:
        batch = self._pending[codec]
        if not batch:
            return
        if self._per_chunk_codec:
            setattr(self._mcap, _COMPRESSION_ATTR, codec)
        for channel, log_time, data, sequence in batch:
            self._mcap.add_message(channel, log_time, data, log_time, sequence)
        self._mcap.flush()  # closes the chunk: every message in it is of this codec's kind
        batch.clear()
        self._pending_bytes[codec] = 0

    def _write_chunks(self) -> None:
        for codec in self._pending:
            self._write_chunk(codec)

    def sync(self) -> None:
        """Close the chunks in progress and make everything written so far durable."""
        self._write_chunks()
        self._file.flush()
        os.fsync(self._file.fileno())

    def move(self, new_path: Path) -> None:
        """Rename the file being written (recovery writes a temporary file, then takes the partial's name)."""
        os.replace(self.path, new_path)
        fsync_dir(new_path.parent)
        self.path = new_path

    # -- ending -------------------------------------------------------------------------------------
    def finish(self, metadata: dict[str, str], final: Path) -> CommittedShard:
        """Metadata, summary, fsync, rename to `final`, fsync the directory; the shard is then durable."""
        self._write_chunks()
        self._mcap.add_metadata(METADATA_NAME, metadata)
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._closed = True
        os.replace(self.path, final)
        fsync_dir(final.parent)
        self.path = final
        return CommittedShard(final, self._out.sha256.hexdigest(), final.stat().st_size)

    def close(self) -> None:
        """Stop without finishing: complete chunks are made durable, the file stays `.partial`."""
        if self._closed:
            return
        self._closed = True
        try:
            self.sync()
        finally:
            self._file.close()

    def discard(self) -> None:
        """Close and delete the file (an episode that turned out to be committed already)."""
        if not self._closed:
            self._closed = True
            self._file.close()
        self.path.unlink(missing_ok=True)
