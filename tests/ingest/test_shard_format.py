"""The shard writer's own record framing against mcap's readers and protobuf: standard MCAP, every index.

ShardWriter packs the per-message records (Message, MessageIndex) and the Chunk header itself (see
services/ingest/mcap_records.py); everything here is read back with mcap's library, never with our code.
Every test runs on both forms of the open chunk: the compiled Batch (mcap_records_compiled.pyx) and the
reference one (mcap_records.Batch); tests/ingest/test_mcap_records_compiled.py holds them to each other.
"""

from __future__ import annotations

import contextlib
import io
import random
import struct
import threading
from pathlib import Path

import pytest
import zstandard
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Chunk, Message, MessageIndex, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from foxglove.CompressedImage_pb2 import CompressedImage
from m2r.v1.stereo_pb2 import StereoFrame
from services.ingest import mcap_records, shard_writer
from services.ingest.mcap_records import (
    CHANNEL_IDS,
    IMAGE_CHANNELS,
    MESSAGE_FIXED,
    MESSAGE_HEADER,
    STREAM_OF_CHANNEL,
    ChunkJob,
    JoinedRecords,
    foxglove_image_parts,
    message_indexes,
    put_back_jpegs,
)
from services.ingest.shard_writer import ShardWriter
from services.ingest.validate import validate_stored
from tests.ingest.fake_master import FakeEpisode, build_episode

COUNTS = {"joints": 120, "wrench": 400, "gaze": 150, "stereo": 12}
BATCHES = {"compiled": shard_writer._compiled_batch(), "python": mcap_records.Batch}


@pytest.fixture(autouse=True, params=list(BATCHES))
def batch_form(request, monkeypatch):
    """The open chunk's form the ShardWriters of a test use; the compiled one must be built."""
    form = BATCHES[request.param]
    assert form is not None, "services/ingest/mcap_records_compiled.pyx is not built: `make setup` builds it"
    monkeypatch.setattr(shard_writer, "Batch", form)
    return request.param


def write(path: Path, episode: FakeEpisode, chunk_bytes: int = 4096, order=None) -> ShardWriter:
    writer = ShardWriter(path, chunk_bytes=chunk_bytes)
    for stream, _, payload in order or episode.order:
        accepted = validate_stored(episode.station, stream, episode.uid, payload)
        writer.write(stream, payload, accepted.message, accepted.seq, accepted.capture_wall_ns)
    return writer


def messages(reader) -> list[tuple[int, int, int, bytes]]:
    return sorted(
        (c.id, m.sequence, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)
    )


def test_the_shard_reads_the_same_as_mcaps_own_writer_would_write_it(tmp_path: Path) -> None:
    episode = build_episode("st-1", COUNTS)
    order = list(episode.order)
    random.Random(3).shuffle(order)  # arrival order is not capture order
    shard = write(tmp_path / "e.mcap.partial", episode, order=order).finish({"k": "v"}, tmp_path / "e.mcap")

    # The same messages through mcap's Writer (one codec, its own chunking): the reference view.
    ours = SeekingReader(open(shard.path, "rb"), validate_crcs=True)  # noqa: SIM115
    ref_file = io.BytesIO()
    ref = Writer(ref_file, chunk_size=4096, compression=CompressionType.ZSTD, enable_crcs=True)
    ref.start()
    summary = ours.get_summary()
    for sid, schema in sorted(summary.schemas.items()):
        assert ref.register_schema(schema.name, schema.encoding, schema.data) == sid
    for cid, ch in sorted(summary.channels.items()):
        assert ref.register_channel(ch.topic, ch.message_encoding, ch.schema_id, ch.metadata) == cid
    for _, channel, message in ours.iter_messages(log_time_order=False):
        ref.add_message(channel.id, message.log_time, message.data, message.publish_time, message.sequence)
    ref.add_metadata("m2r.episode", {"k": "v"})
    ref.finish()
    ref_file.seek(0)
    theirs = SeekingReader(ref_file, validate_crcs=True)

    assert messages(ours) == messages(theirs)
    a, b = summary.statistics, theirs.get_summary().statistics
    assert a.message_count == b.message_count == sum(1 for _ in ours.iter_messages())
    assert a.channel_message_counts == b.channel_message_counts
    assert (a.message_start_time, a.message_end_time) == (b.message_start_time, b.message_end_time)
    assert (a.channel_count, a.schema_count, a.metadata_count) == (7, 6, 1)
    assert a.chunk_count == len(summary.chunk_indexes) > 10
    assert [dict(m.metadata) for m in ours.iter_metadata()] == [{"k": "v"}]
    # Capture order on the way out, whatever the arrival order was.
    times = [m.log_time for _, _, m in ours.iter_messages(log_time_order=True)]
    assert times == sorted(times)
    # A reader that cannot seek (streams the file, channels before their messages) sees the same.
    with open(shard.path, "rb") as f:
        assert messages(NonSeekingReader(f, validate_crcs=True)) == messages(theirs)


def test_every_index_points_at_its_record(tmp_path: Path) -> None:
    episode = build_episode("st-1", COUNTS)
    shard = write(tmp_path / "e.mcap.partial", episode).finish({}, tmp_path / "e.mcap")
    data = shard.path.read_bytes()
    with open(shard.path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    counts: dict[int, int] = {}
    for index in summary.chunk_indexes:
        chunk_reader = StreamReader(
            io.BytesIO(data[index.chunk_start_offset :]), skip_magic=True, emit_chunks=True
        )
        chunk = next(iter(chunk_reader.records))
        assert isinstance(chunk, Chunk) and chunk.compression == index.compression
        assert (chunk.message_start_time, chunk.message_end_time) == (
            index.message_start_time, index.message_end_time,
        )  # fmt: skip
        assert index.compressed_size == len(chunk.data) and index.uncompressed_size == chunk.uncompressed_size
        inner = [r for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message)]
        assert min(m.log_time for m in inner) == chunk.message_start_time
        assert max(m.log_time for m in inner) == chunk.message_end_time
        channels = {m.channel_id for m in inner}
        assert set(index.message_index_offsets) == channels
        assert (channels <= IMAGE_CHANNELS) == (chunk.compression == "")  # one kind per chunk
        records = _chunk_records(chunk)
        for channel, offset in index.message_index_offsets.items():
            reader = StreamReader(io.BytesIO(data[offset:]), skip_magic=True)
            record = next(iter(reader.records))
            assert isinstance(record, MessageIndex) and record.channel_id == channel
            mine = [m for m in inner if m.channel_id == channel]
            assert [t for t, _ in record.records] == [m.log_time for m in mine]
            assert [records[o] for _, o in record.records] == [
                (m.channel_id, m.sequence, m.data) for m in mine
            ]
            counts[channel] = counts.get(channel, 0) + len(record.records)
        end = index.message_index_offsets and max(index.message_index_offsets.values())
        assert (
            index.chunk_start_offset + index.chunk_length <= min(index.message_index_offsets.values()) <= end
        )
    assert counts == summary.statistics.channel_message_counts
    assert {STREAM_OF_CHANNEL.get(c, "image") for c in counts} == {*COUNTS, "events", "image"}


def _chunk_records(chunk: Chunk) -> dict[int, tuple[int, int, bytes]]:
    """Offset within the chunk's records → (channel, sequence, data) of the Message record there."""
    raw = zstandard.ZstdDecompressor().decompress(chunk.data, chunk.uncompressed_size) if chunk.compression \
        else chunk.data  # fmt: skip
    out, pos = {}, 0
    while pos < len(raw):
        opcode, length = struct.unpack_from("<BQ", raw, pos)
        assert opcode == 0x05
        channel, sequence = struct.unpack_from("<HI", raw, pos + 9)
        out[pos] = (channel, sequence, raw[pos + 9 + 22 : pos + 9 + length])
        pos += 9 + length
    return out


def test_channels_and_schemas_come_before_any_chunk(tmp_path: Path) -> None:
    writer = write(tmp_path / "e.mcap.partial", build_episode("st-1", COUNTS))
    writer.close()  # a partial: no summary to find the channels in
    records = []
    with open(writer.path, "rb") as f, contextlib.suppress(EndOfFile):  # no footer: it ends after a chunk
        records.extend(StreamReader(f, emit_chunks=True).records)
    first_chunk = next(i for i, r in enumerate(records) if isinstance(r, Chunk))
    head = records[:first_chunk]
    assert {r.id for r in head if isinstance(r, Channel)} == set(CHANNEL_IDS.values())
    assert {r.name for r in head if isinstance(r, Schema)} == {
        "m2r.v1.JointState", "m2r.v1.Wrench", "m2r.v1.Gaze", "m2r.v1.StereoFrame", "m2r.v1.EpisodeEvent",
        "foxglove.CompressedImage",
    }  # fmt: skip
    assert not any(isinstance(r, (Channel, Schema)) for r in records[first_chunk:])


@pytest.mark.parametrize(
    ("jpeg", "frame_id", "stamp_ns"),
    [
        (b"\xff\xd8\xff\xe0" + bytes(range(256)) * 80, "head_left_optical", 1_765_000_000_123_456_789),
        (b"\xff\xd8", "", 3_000_000_000),  # no frame id; whole seconds (nanos 0 is not written)
        (b"x", "kamera_ü", 999),  # under a second; a UTF-8 frame id
    ],
)
def test_foxglove_images_are_exactly_what_protobuf_serializes(
    jpeg: bytes, frame_id: str, stamp_ns: int
) -> None:
    image = CompressedImage(data=jpeg, format="jpeg", frame_id=frame_id)
    image.timestamp.FromNanoseconds(stamp_ns)
    head, body, tail = foxglove_image_parts(jpeg, frame_id, stamp_ns)
    assert body is jpeg and head + body + tail == image.SerializeToString()


class _FullDisk:
    """A file whose writes fail after `left` bytes, like a full disk."""

    def __init__(self, f, left: int) -> None:
        self._f, self._left = f, left

    def write(self, data) -> int:
        if len(data) > self._left:
            raise OSError(28, "No space left on device")
        self._left -= len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_a_write_error_on_the_io_threads_reaches_the_owner(tmp_path: Path) -> None:
    episode = build_episode("st-1", COUNTS)
    writer = ShardWriter(tmp_path / "e.mcap.partial", chunk_bytes=4096)
    writer._file = _FullDisk(writer._file, 20_000)
    with pytest.raises(OSError, match="No space"):
        for stream, _, payload in episode.order:
            accepted = validate_stored(episode.station, stream, episode.uid, payload)
            writer.write(stream, payload, accepted.message, accepted.seq, accepted.capture_wall_ns)
        writer.sync()
    with pytest.raises(OSError, match="No space"):
        writer.finish({}, tmp_path / "e.mcap")
    writer.discard()
    assert not (tmp_path / "e.mcap").exists() and not writer.path.exists()


def test_writers_on_many_threads_each_get_their_chunks_in_order(tmp_path: Path) -> None:
    episodes = [build_episode(f"st-{k}", COUNTS) for k in range(6)]
    shards = {}

    def run(episode: FakeEpisode) -> None:
        shards[episode.uid] = write(
            tmp_path / f"{episode.uid}.mcap.partial", episode, chunk_bytes=2048
        ).finish({}, tmp_path / f"{episode.uid}.mcap")

    threads = [threading.Thread(target=run, args=(e,)) for e in episodes]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(shard_writer.io_thread_native_ids()) == shard_writer.IO_THREADS
    for episode in episodes:
        episode.captured = len(episode.order)
        with open(shards[episode.uid].path, "rb") as f:
            got = [(c.metadata.get("stream"), m.data) for _, c, m in SeekingReader(f).iter_messages(
                log_time_order=False) if c.metadata.get("stream")]  # fmt: skip
        # Chunk by chunk in file order, each kind's messages in the order they were written.
        for kind in (lambda s: s == "stereo", lambda s: s != "stereo"):
            stored = [without_jpegs(p) if s == "stereo" else p for s, _, p in episode.order if kind(s)]
            assert [p for s, p in got if kind(s)] == stored


def without_jpegs(payload: bytes) -> bytes:
    """What /stereo holds of a received stereo frame, by protobuf alone: the frame less its JPEG bytes."""
    frame = StereoFrame.FromString(payload)
    frame.left.ClearField("jpeg")
    frame.right.ClearField("jpeg")
    return frame.SerializeToString()


def test_each_jpeg_is_stored_once_where_foxglove_shows_it(tmp_path: Path) -> None:
    episode = build_episode("st-1", COUNTS)
    # chunk_bytes below one record's size: a chunk is closed at every chance the writer takes
    shard = write(tmp_path / "e.mcap.partial", episode, chunk_bytes=64).finish({}, tmp_path / "e.mcap")
    frames = [StereoFrame.FromString(p) for s, _, p in episode.order if s == "stereo"]
    with open(shard.path, "rb") as f:
        reader = SeekingReader(f)
        by_topic: dict[str, list[Message]] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(message)
    assert [m.data for m in by_topic["/stereo"]] == [without_jpegs(f.SerializeToString()) for f in frames]
    for eye in ("left", "right"):
        images = [CompressedImage.FromString(m.data) for m in by_topic[f"/stereo/{eye}"]]
        assert [i.data for i in images] == [getattr(f, eye).jpeg for f in frames]
        assert [m.sequence for m in by_topic[f"/stereo/{eye}"]] == [m.sequence for m in by_topic["/stereo"]]

    chunks_of: dict[int, set[int]] = {}  # a frame's sequence → the chunks holding its records
    with open(shard.path, "rb") as f:
        records = StreamReader(f, emit_chunks=True).records
        for i, chunk in enumerate(r for r in records if isinstance(r, Chunk)):
            for m in breakup_chunk(chunk):
                if isinstance(m, Message) and m.channel_id in IMAGE_CHANNELS:
                    chunks_of.setdefault(m.sequence, set()).add(i)
    assert len(chunks_of) == len(frames) and all(len(c) == 1 for c in chunks_of.values())  # a torn tail
    # keeps or loses a frame whole


def test_a_frame_stored_whole_by_an_earlier_writer_reads_back_as_stored() -> None:
    episode = build_episode("st-1", {"stereo": 2})
    stored = next(p for s, _, p in episode.order if s == "stereo")
    images = {"left": b"\xff\xd8other", "right": b"\xff\xd8other"}
    whole = StereoFrame.FromString(stored)
    assert not put_back_jpegs(whole, images) and whole.SerializeToString() == stored
    rest = StereoFrame.FromString(without_jpegs(stored))
    assert put_back_jpegs(rest, images) and rest.left.jpeg == images["left"]


def test_verify_names_a_stereo_frame_whose_eye_image_is_missing(tmp_path: Path) -> None:
    from services.ingest.shard_reader import salvage_chunks
    from services.ingest.verify import stereo_problems

    episode = build_episode("st-1", COUNTS)
    shard = write(tmp_path / "e.mcap.partial", episode).finish({}, tmp_path / "e.mcap")
    salvage = salvage_chunks(shard.path)
    assert stereo_problems(salvage) == []
    right = salvage.eyes._records["right"]
    del right[next(iter(right))]  # as if that eye's record were lost: the frame keeps no right JPEG
    assert stereo_problems(salvage) == ["1 stereo frame(s) without a right JPEG"]


def test_a_chunk_whose_headers_do_not_add_up_is_refused() -> None:
    """The chunk index is read off the Message headers (message_indexes): headers that are not Message
    records, or whose lengths do not cover the chunk's bytes, are a bug and must fail loudly, never
    index the wrong bytes."""
    head = MESSAGE_HEADER.pack(0x05, MESSAGE_FIXED + 3, 2, 7, 100, 100)
    assert message_indexes(head).size == len(head) + 3
    with pytest.raises(ValueError, match="Message record headers"):
        message_indexes(b"\x06" + head[1:])
    with pytest.raises(ValueError, match="Message record headers"):
        message_indexes(b"")
    job = ChunkJob(0, True, JoinedRecords([head, b"abcd"], None))  # one byte more than the header says
    with pytest.raises(RuntimeError, match="headers say"):
        job.encode()
