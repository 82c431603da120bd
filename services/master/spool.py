"""The master's spool: every message of an unacknowledged episode, on disk, until the ingest acks it.

Layout: <root>/<episode_uid>/<stream>.log, records of [u32 little-endian length][payload bytes], in seq
order (seq i is the i-th record). A crash can leave a torn last record; reopening ignores it. An episode
that reached its end has a `<stream>.log` for events whose last record is the end (or abort) event.

Each record is handed to the OS as it is appended, before it is published, so a killed master's spool
holds everything it published; an episode's files are fsynced when it closes (`sync`).
"""

from __future__ import annotations

import logging
import os
import shutil
import struct
import threading
from collections.abc import Iterator
from pathlib import Path

from services.common.errors import M2RError

log = logging.getLogger(__name__)
_LEN = struct.Struct("<I")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class SpoolFullError(M2RError):
    """The spool reached its configured size: nothing more can be recorded until episodes are acked."""


class _StreamLog:
    """One stream of one episode: an append-only file plus the offset of every record."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offsets: list[int] = []
        size = 0
        if path.exists():
            data = path.read_bytes()
            pos = 0
            while pos + _LEN.size <= len(data):
                (n,) = _LEN.unpack_from(data, pos)
                if pos + _LEN.size + n > len(data):
                    break  # torn tail from a crash: the record was never complete
                self.offsets.append(pos)
                pos += _LEN.size + n
            size = pos
            if pos != len(data):
                log.warning("spool %s: dropping a torn last record (%d B)", path, len(data) - pos)
                with open(path, "r+b") as f:
                    f.truncate(pos)
        self.size = size
        self.file = open(path, "ab")  # noqa: SIM115 - held open for the episode's life

    def append(self, payload: bytes) -> int:
        self.offsets.append(self.size)
        self.file.write(_LEN.pack(len(payload)))
        self.file.write(payload)
        # Into the OS before the caller publishes it, so a killed master keeps all it put on the wire.
        # Measured: ~3 µs an append with the flush, ~1 µs more than without; at a station's 730 messages/s
        # (stereo 60 kB) 2.2 ms a second instead of 1.3-1.9, a fraction of a percent of one core.
        self.file.flush()
        self.size += _LEN.size + len(payload)
        return len(self.offsets) - 1

    def sync(self) -> None:
        os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()


class Spool:
    """Thread-safe: the recording thread appends while Zenoh's threads serve resends and acks."""

    def __init__(self, root: Path, max_bytes: int) -> None:
        self.root = root
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._episodes: dict[str, dict[str, _StreamLog]] = {}
        root.mkdir(parents=True, exist_ok=True)
        for episode_dir in sorted(p for p in root.iterdir() if p.is_dir()):
            self._episodes[episode_dir.name] = {
                f.stem: _StreamLog(f) for f in sorted(episode_dir.glob("*.log"))
            }

    @property
    def bytes_used(self) -> int:
        with self._lock:
            return sum(s.size for streams in self._episodes.values() for s in streams.values())

    def episodes(self) -> list[str]:
        with self._lock:
            return list(self._episodes)

    def append(self, episode_uid: str, stream: str, payload: bytes) -> int:
        """Store one message; returns its seq (its index in the stream). Raises SpoolFullError."""
        with self._lock:
            used = sum(s.size for streams in self._episodes.values() for s in streams.values())
            if used + len(payload) + _LEN.size > self.max_bytes:
                raise SpoolFullError(
                    f"spool {self.root} is full ({used} of {self.max_bytes} B): the ingest has not acked "
                    f"{len(self._episodes)} episode(s); is it running and reachable?"
                )
            streams = self._episodes.setdefault(episode_uid, {})
            if stream not in streams:
                (self.root / episode_uid).mkdir(exist_ok=True)
                streams[stream] = _StreamLog(self.root / episode_uid / f"{stream}.log")
            return streams[stream].append(payload)

    def sync(self, episode_uid: str) -> None:
        """fsync the episode's files and directory, so that its close also survives a power cut."""
        with self._lock:
            streams = list(self._episodes.get(episode_uid, {}).values())
            for s in streams:
                s.sync()
        if streams:  # and the directory entries that name them
            _fsync_dir(self.root / episode_uid)
            _fsync_dir(self.root)

    def count(self, episode_uid: str, stream: str) -> int:
        with self._lock:
            s = self._episodes.get(episode_uid, {}).get(stream)
            return len(s.offsets) if s else 0

    def iter_read(self, episode_uid: str, stream: str, seqs: list[int]) -> Iterator[bytes]:
        """The stored bytes of each requested seq that the spool has (others are skipped), one at a time.

        Only the offsets are taken under the lock: a long resend must not hold up the recorder. The file
        is opened then too, so an ack deleting the episode meanwhile leaves the read intact."""
        with self._lock:
            s = self._episodes.get(episode_uid, {}).get(stream)
            if s is None:
                return
            offsets = [s.offsets[seq] for seq in seqs if 0 <= seq < len(s.offsets)]
            f = open(s.path, "rb")  # noqa: SIM115 - closed below, once the lock is released
        with f:
            for offset in offsets:
                f.seek(offset)
                (n,) = _LEN.unpack(f.read(_LEN.size))
                yield f.read(n)

    def read(self, episode_uid: str, stream: str, seqs: list[int]) -> list[bytes]:
        return list(self.iter_read(episode_uid, stream, seqs))

    def last(self, episode_uid: str, stream: str) -> bytes | None:
        found = self.read(episode_uid, stream, [self.count(episode_uid, stream) - 1])
        return found[0] if found else None

    def delete(self, episode_uid: str) -> bool:
        """Forget an acknowledged episode; False if it was not here."""
        with self._lock:
            streams = self._episodes.pop(episode_uid, None)
            if streams is None:
                return False
            for s in streams.values():
                s.close()
        shutil.rmtree(self.root / episode_uid, ignore_errors=True)
        return True

    def close(self) -> None:
        with self._lock:
            for streams in self._episodes.values():
                for s in streams.values():
                    s.close()
