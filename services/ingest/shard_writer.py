"""One MCAP shard per episode, as a file: opened, chunks appended in order, finished durable, hashed.

What goes into the file — the channel layout, the records, the chunks and their codecs — is
mcap_records.py; this module decides when and where those bytes are written.

Threads: the caller only frames records, into the open chunk's `Batch` (compiled where it is built,
mcap_records_compiled.pyx: the records framed straight into one reused buffer); closed batches go to
the shard I/O threads (see IO_THREADS), which compress, checksum, hash and append them, so that work
(C code that releases the GIL) runs beside the thread adding messages. Each chunk is one unbuffered
write, and its disk write is started at once (`sync_file_range`), so the device works while the episode
is recorded and the fsync at commit waits for the tail only.

Crash safety: the file is written as `<uid>.mcap.partial`; a killed process leaves every chunk already
handed to the OS; `finish` writes the metadata and summary, fsyncs, renames to `<uid>.mcap` and fsyncs
the directory. A crash loses at most the batches in progress and the chunks with the I/O threads (never
acked). The sha256 is computed from the bytes as they are written (one pass; `m2r shards verify`
re-reads the file to check it).
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import hashlib
import logging
import os
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from google.protobuf.message import Message
from mcap.records import ChunkIndex, Statistics

from services.ingest import mcap_records
from services.ingest.mcap_records import (
    CHANNEL_IDS,
    EYE_TOPICS,
    NO_TIME,
    STREAM_CHANNEL,
    ChunkJob,
    closing_records,
    foxglove_image_parts,
    opening_records,
    stereo_without_jpegs,
)

log = logging.getLogger("m2r.ingest")


def _compiled_batch():
    """mcap_records_compiled.Batch where it is built (setup.py), else None: the reference Batch runs."""
    try:
        from services.ingest.mcap_records_compiled import Batch as compiled
    except ImportError:
        return None
    return compiled


# The open chunks' form: the compiled one (the same bytes, framed into one reused buffer) where built.
Batch = _compiled_batch() or mcap_records.Batch
PARTIAL_SUFFIX = ".mcap.partial"
FINAL_SUFFIX = ".mcap"


def _writeback_starter():
    """`sync_file_range(fd, offset, n, SYNC_FILE_RANGE_WRITE)` where libc has it (Linux), else None.

    It starts the disk write of a range already handed to the OS without waiting for it, so a shard's
    chunks go to the device while the episode is still being recorded and the fsync at commit waits
    only for the tail (Python's os module does not expose the call).
    """
    try:
        fn = ctypes.CDLL(None, use_errno=True).sync_file_range
    except (AttributeError, OSError):
        return None
    fn.argtypes = (ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint)
    fn.restype = ctypes.c_int
    return fn


_SYNC_FILE_RANGE_WRITE = 2
_sync_file_range = _writeback_starter()

# Closed batches become chunks on IO_THREADS background threads shared by every ShardWriter of the
# process, in two stages: encoding (join, CRC32, zstd, the index records) runs for any chunks in parallel;
# appending (write, SHA-256, position and ChunkIndex) runs for one file's chunks one at a time in the order
# they were closed, on whichever thread finished the next one. zlib.crc32, hashlib, zstandard and file
# writes release the GIL, so that work runs beside the thread that adds messages. At most
# IO_CHUNKS_IN_FLIGHT chunks wait for the threads; the next batch to be closed waits for room.
IO_THREADS = 2
IO_CHUNKS_IN_FLIGHT = 16
_io_slots = threading.BoundedSemaphore(IO_CHUNKS_IN_FLIGHT)


class _IOPool:
    def __init__(self, threads: int) -> None:
        self._tasks: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self.native_ids: list[int] = []
        started = threading.Barrier(threads + 1)
        for i in range(threads):
            threading.Thread(target=self._run, args=(started,), name=f"m2r-shard-io-{i}", daemon=True).start()
        started.wait()

    def submit(self, task: Callable[[], None]) -> None:
        self._tasks.put(task)

    def _run(self, started: threading.Barrier) -> None:
        self.native_ids.append(threading.get_native_id())
        started.wait()
        while True:
            self._tasks.get()()  # tasks catch their own errors (ShardWriter._prepare)


_io_lock = threading.Lock()
_io: _IOPool | None = None


def _io_pool() -> _IOPool:
    global _io
    with _io_lock:
        if _io is None:
            _io = _IOPool(IO_THREADS)
        return _io


def _reset_io_after_fork() -> None:
    """A forked child has none of its parent's threads: it starts its own pool when it writes."""
    global _io, _io_slots, _io_lock
    _io, _io_slots, _io_lock = None, threading.BoundedSemaphore(IO_CHUNKS_IN_FLIGHT), threading.Lock()


os.register_at_fork(after_in_child=_reset_io_after_fork)


def start_io_threads() -> None:
    """Start the chunk I/O threads now, from the calling thread, whose priority they take (else the first
    chunk starts them)."""
    _io_pool()


def io_thread_native_ids() -> list[int]:
    """Native ids of the chunk I/O threads (started if they were not): for per-thread CPU accounting."""
    return list(_io_pool().native_ids)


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


@dataclass(frozen=True)
class CommittedShard:
    path: Path
    sha256: str
    size_bytes: int


class ShardWriter:
    """Writes one episode's shard; not thread-safe (one thread at a time owns it)."""

    def __init__(self, path: Path, *, chunk_bytes: int) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._chunk_bytes = chunk_bytes
        self._file = open(path, "wb", buffering=0)  # noqa: SIM115 - closed in finish()/close()
        self._sha256 = hashlib.sha256()
        self._pos = 0
        self._data = Batch(chunk_bytes, self._write_chunk)  # data messages: zstd chunks
        # JPEG-carrying messages: uncompressed chunks, closed after a whole frame (see write)
        self._images = Batch(chunk_bytes, self._write_chunk, multipart=True)
        # Append a message of a data (non-image) channel: (channel, sequence, log_time, data). The hot
        # path, one per received sample; the batch closes the chunk at chunk_bytes. The ingest's compiled
        # loop (batch_compiled.pyx) calls the compiled batch's C method directly.
        self.add = self._data.add
        self._chunk_indexes: list[ChunkIndex] = []
        self._channel_counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time = NO_TIME
        self._end_time = 0
        self._closed = False
        # Chunks handed to the I/O threads: numbered as closed, written in that order (see _prepare).
        self._jobs_cond = threading.Condition()
        self._jobs_submitted = self._jobs_written = self._jobs_pending = 0
        self._jobs_todo: collections.deque[ChunkJob] = collections.deque()  # closed, not started yet
        self._jobs_ready: dict[int, ChunkJob] = {}  # encoded, waiting for their turn to be written
        self._jobs_writing = False  # an I/O thread is writing this file's chunks in order
        self._error: BaseException | None = None  # of a chunk job; raised by the next call that waits
        # Kept for the summary at finish; the file opens with magic, Header, and these records.
        self._schemas, self._channels, opening = opening_records()
        self._write(opening)

    @property
    def size_bytes(self) -> int:
        """Bytes written so far (chunks still with the I/O thread not included)."""
        return self._pos

    # -- writing ------------------------------------------------------------------------------------
    def write(self, stream: str, payload: bytes, message: Message, seq: int, capture_wall_ns: int) -> None:
        """Append one message: `payload` exactly as received; `message` is its decoded form (used for
        stereo frames only: each eye's JPEG goes to its Foxglove image channel, the rest of the frame to
        /stereo, see mcap_records)."""
        sequence = seq & 0xFFFFFFFF
        if stream != "stereo":
            self.add(STREAM_CHANNEL[stream], sequence, capture_wall_ns, payload)
            return
        images = self._images
        eyes = []
        for eye, topic in EYE_TOPICS.items():
            camera = getattr(message, eye)
            jpeg = camera.jpeg
            if jpeg:
                image = foxglove_image_parts(jpeg, camera.frame_id, capture_wall_ns)
                eyes.append((CHANNEL_IDS[topic], image))
        rest = stereo_without_jpegs(message) if eyes else payload
        images.add_parts(CHANNEL_IDS["/stereo"], sequence, capture_wall_ns, (rest,))
        for channel, image in eyes:
            images.add_parts(channel, sequence, capture_wall_ns, image)
        if images.size >= self._chunk_bytes:  # after the whole frame: its records share one chunk
            self._write_chunk(images)

    def _write_chunk(self, batch) -> None:
        """Hand the batch's records to the I/O threads as the next chunk; the batch starts empty."""
        if not batch.messages:
            return
        self._raise_error()
        job = ChunkJob(self._jobs_submitted, batch is self._data, batch.take())
        self._jobs_submitted += 1
        _io_slots.acquire()
        with self._jobs_cond:
            self._jobs_pending += 1
            self._jobs_todo.append(job)
        _io_pool().submit(self._take_one)

    def _take_one(self) -> None:
        """An I/O thread's task: the oldest chunk of this file nobody has started (none: `_write_chunks`
        took them all)."""
        with self._jobs_cond:
            job = self._jobs_todo.popleft() if self._jobs_todo else None
        if job is not None:
            self._prepare(job)

    def _prepare(self, job: ChunkJob) -> None:
        """On any I/O thread: encode the chunk (stage 1, chunks in parallel), then write in order."""
        try:
            if self._error is None:
                job.encode()
        except BaseException as e:  # raised to the owner by _wait / the next chunk
            self._error = e
        with self._jobs_cond:
            self._jobs_ready[job.number] = job
            if self._jobs_writing:
                return  # the thread writing this file takes it in its turn
            self._jobs_writing = True
        while True:  # stage 2: this thread writes every encoded chunk that is next in file order
            with self._jobs_cond:
                job = self._jobs_ready.pop(self._jobs_written, None)
                if job is None:
                    self._jobs_writing = False
                    return
                self._jobs_written += 1
            try:
                if self._error is None:
                    self._append_chunk(job)
                job.release()
            except BaseException as e:
                self._error = e
            finally:
                _io_slots.release()
                with self._jobs_cond:
                    self._jobs_pending -= 1
                    self._jobs_cond.notify_all()

    def _append_chunk(self, job: ChunkJob) -> None:
        """Stage 2, in file order: the chunk and its message indexes at the end of the file, indexed."""
        chunk_start = self._pos
        index_start = pos = chunk_start + len(job.head) + len(job.data)
        offsets: dict[int, int] = {}
        for channel, record in job.indexes:
            offsets[channel] = pos
            pos += len(record)
        self._write(job.head, job.data, *(record for _, record in job.indexes))
        if _sync_file_range is not None:  # a hint: an error here changes nothing, the fsync at commit counts
            _sync_file_range(self._file.fileno(), chunk_start, pos - chunk_start, _SYNC_FILE_RANGE_WRITE)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=job.start,
                message_end_time=job.end,
                chunk_start_offset=chunk_start,
                chunk_length=len(job.head) + len(job.data),
                message_index_offsets=offsets,
                message_index_length=pos - index_start,
                compression=job.compression,
                compressed_size=len(job.data),
                uncompressed_size=job.size,
            )
        )
        for channel, n in job.counts:
            self._channel_counts[channel] = self._channel_counts.get(channel, 0) + n
        self._message_count += job.count
        self._start_time = min(self._start_time, job.start)
        self._end_time = max(self._end_time, job.end)

    def _wait(self) -> None:
        """Wait until the I/O threads have written every chunk of this file; raise their error if any."""
        with self._jobs_cond:
            while self._jobs_pending:
                self._jobs_cond.wait()
        self._raise_error()

    def _raise_error(self) -> None:
        if self._error is not None:
            raise self._error

    def _write_chunks(self) -> None:
        """Every batch in progress becomes a chunk; returns once all are written.

        Chunks of this file no I/O thread has started yet, and the batches in progress, are encoded and
        appended here, on the calling thread (a commit's), rather than queued behind other files' chunks;
        those already started are waited for.
        """
        while True:  # chunks still queued for the I/O threads: done here, not behind other files' work
            with self._jobs_cond:
                job = self._jobs_todo.popleft() if self._jobs_todo else None
            if job is None:
                break
            self._prepare(job)
        self._wait()
        for batch in (self._data, self._images):
            if batch.messages:
                job = ChunkJob(self._jobs_submitted, batch is self._data, batch.take())
                self._jobs_submitted += 1
                self._jobs_written += 1
                job.encode()
                self._append_chunk(job)
                job.release()

    def _write(self, *buffers: bytes) -> None:
        """Append `buffers` to the file, hashing them on the way."""
        for data in buffers:
            view = memoryview(data)
            while view:
                view = view[self._file.write(view) :]
            self._sha256.update(data)
            self._pos += len(data)

    def sync(self) -> None:
        """Close the chunks in progress and make everything written so far durable."""
        self._write_chunks()
        os.fsync(self._file.fileno())

    def move(self, new_path: Path) -> None:
        """Rename the file being written (recovery writes a temporary file, then takes the partial's name)."""
        os.replace(self.path, new_path)
        fsync_dir(new_path.parent)
        self.path = new_path

    # -- ending -------------------------------------------------------------------------------------
    def _finish_file(self, metadata: dict[str, str]) -> None:
        """Every chunk, then the records that end the file (mcap_records.closing_records)."""
        self._write_chunks()
        statistics = Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts=dict(sorted(self._channel_counts.items())),
            chunk_count=len(self._chunk_indexes),
            message_count=self._message_count,
            metadata_count=1,
            message_start_time=self._start_time if self._message_count else 0,
            message_end_time=self._end_time if self._message_count else 0,
            schema_count=len(self._schemas),
        )
        self._write(
            *closing_records(
                self._pos, metadata, self._schemas, self._channels, self._chunk_indexes, statistics
            )
        )

    def finish(self, metadata: dict[str, str], final: Path) -> CommittedShard:
        """Metadata, summary, fsync, rename to `final`, fsync the directory; the shard is then durable."""
        self._finish_file(metadata)
        os.fsync(self._file.fileno())
        self._file.close()
        self._closed = True
        os.replace(self.path, final)
        fsync_dir(final.parent)
        self.path = final
        return CommittedShard(final, self._sha256.hexdigest(), final.stat().st_size)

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
            with contextlib.suppress(OSError):  # the file is deleted anyway
                self._wait()
            self._file.close()
            for batch in (self._data, self._images):  # their buffers back to the pool now, not at GC
                batch.take().release()
        self.path.unlink(missing_ok=True)
