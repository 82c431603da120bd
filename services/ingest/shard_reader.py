"""Reading shards back: the messages of each stream, the Foxglove images, the metadata record.

Stereo frames come back as received: /stereo stores them without their JPEGs, which are joined back from
the eyes' Foxglove images by sequence (mcap_records.put_back_jpegs).

`salvage_chunks` reads a file that may be torn (a killed writer) or damaged, chunk by chunk, keeping
every chunk that is complete and passes its CRC; recovery and `m2r shards verify` both use it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer, Message, Metadata
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from foxglove.CompressedImage_pb2 import CompressedImage
from services.common import wire
from services.ingest.mcap_records import (
    CHANNEL_IDS,
    EYE_TOPICS,
    METADATA_NAME,
    STREAM_OF_CHANNEL,
    put_back_jpegs,
)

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
    # stream → [(seq, payload bytes)] sorted by seq (payloads as received: stereo frames joined back).
    messages: dict[str, list[tuple[int, bytes]]]
    # eye ("left", "right") → number of foxglove.CompressedImage messages.
    images: dict[str, int]

    def seqs(self, stream: str) -> list[int]:
        return [seq for seq, _ in self.messages.get(stream, [])]


def read_shard(path: Path) -> ShardContents:
    """Read a committed shard with mcap's indexed reader, validating chunk CRCs."""
    messages: dict[str, list[tuple[int, bytes]]] = {}
    eyes = _EyeImages()
    stereo: list[tuple[int, Message, object]] = []  # (index in messages["stereo"], record, frame)
    eye_of_topic = {t: e for e, t in EYE_TOPICS.items()}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            stream = channel.metadata.get("stream")
            if stream in wire.STREAM_MESSAGES:
                decoded = wire.decode(wire.STREAM_MESSAGES[stream], message.data)
                items = messages.setdefault(stream, [])
                if stream == "stereo":
                    stereo.append((len(items), message, decoded))
                items.append((decoded.header.seq, message.data))
            elif channel.topic in eye_of_topic:
                eyes.add(eye_of_topic[channel.topic], message)
        metadata = {}
        for record in reader.iter_metadata():
            if record.name == METADATA_NAME:
                metadata = dict(record.metadata)
    for i, message, frame in stereo:
        seq, _ = messages["stereo"][i]
        messages["stereo"][i] = (seq, eyes.join(message, frame))
    for items in messages.values():
        items.sort(key=lambda item: item[0])
    return ShardContents(metadata, messages, eyes.counts())


class _EyeImages:
    """The eyes' foxglove images of a shard by MCAP sequence, to join back into its stereo frames."""

    def __init__(self) -> None:
        self._records: dict[str, dict[int, Message]] = {eye: {} for eye in EYE_TOPICS}

    def add(self, eye: str, record: Message) -> None:
        self._records[eye][record.sequence] = record

    def counts(self) -> dict[str, int]:
        return {eye: len(records) for eye, records in self._records.items()}

    def _jpegs(self, sequence: int) -> dict[str, bytes]:
        """Eye → the JPEG of that eye's image of the frame `sequence` (eyes without one left out)."""
        jpegs = {}
        for eye, records in self._records.items():
            image = records.get(sequence)
            if image is not None:
                jpegs[eye] = wire.decode(CompressedImage, image.data).data
        return jpegs

    def frame(self, stereo: Message, frame=None):
        """The /stereo record's frame decoded, its eyes' JPEGs put back (`frame`: the record decoded, if the
        caller has it; it is changed). WireError for a record that does not decode."""
        if frame is None:
            frame = wire.decode(wire.STREAM_MESSAGES["stereo"], stereo.data)
        put_back_jpegs(frame, self._jpegs(stereo.sequence))
        return frame

    def join(self, stereo: Message, frame=None) -> bytes:
        """The /stereo record's frame as received (its bytes as stored where nothing was split off)."""
        jpegs = self._jpegs(stereo.sequence)
        if not jpegs:
            return stereo.data
        if frame is None:
            frame = wire.decode(wire.STREAM_MESSAGES["stereo"], stereo.data)
        return frame.SerializeToString() if put_back_jpegs(frame, jpegs) else stereo.data


@dataclass
class Salvage:
    """What a sequential, chunk-by-chunk read of a shard found."""

    messages: list[tuple[str, Message]] = field(default_factory=list)  # (stream, record), file order
    eyes: _EyeImages = field(default_factory=_EyeImages)
    chunks_ok: int = 0
    chunks_bad: int = 0  # complete chunks whose CRC or compression is damaged
    metadata: dict[str, str] = field(default_factory=dict)
    finished: bool = False  # a footer was reached (the file was finished, not torn)
    error: str = ""  # why reading stopped early: the torn tail, or damage outside chunks
    data_crc_ok: bool | None = None  # the data section's CRC (finished files only)

    @property
    def images(self) -> dict[str, int]:
        """Eye ("left", "right") → number of foxglove.CompressedImage messages kept."""
        return self.eyes.counts()

    def payload(self, stream: str, record: Message) -> bytes:
        """A kept message's payload as received (a stereo frame with its eyes' JPEGs put back)."""
        return self.eyes.join(record) if stream == "stereo" else record.data

    def stereo_frame(self, record: Message):
        """A kept /stereo record decoded, its eyes' JPEGs put back."""
        return self.eyes.frame(record)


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
        out.eyes.add(eye_of_channel[record.channel_id], record)
