"""The replay rig: re-publishes recorded shards at their original timing (capture stamps preserved
relative to the episode start), as a station would have sent them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from mcap.reader import make_reader

from m2r.v1 import events_pb2
from services.common import wire
from services.common.errors import M2RError, WireError
from services.ingest.shard_reader import READ_ERRORS, read_shard
from services.master.rig import EpisodeInfo, Sample


class ShardReadError(M2RError):
    """A shard given to the replay rig that cannot be read: torn, damaged, or not an MCAP file."""

    def __init__(self, path: Path, cause: Exception) -> None:
        why = f"{type(cause).__name__}: {cause}" if str(cause) else type(cause).__name__
        super().__init__(f"shard {path} cannot be read (torn, damaged or not a shard?): {why}")


def check_shard(path: Path) -> None:
    """Read the shard's summary, which a torn file or one that is no MCAP at all lacks (a cheap check:
    the chunks themselves are checked as the episode is read)."""
    try:
        with open(path, "rb") as f:
            make_reader(f).get_summary()
    except (*READ_ERRORS, OSError) as e:
        raise ShardReadError(path, e) from None


class ReplayEpisode:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.task_success = False
        self._messages = self._read()
        start = next(
            (m for s, m in self._messages if s == "events" and m.WhichOneof("kind") == "start"), None
        )
        if start is None:
            raise M2RError(f"shard {path} has no episode start event")
        self.info = EpisodeInfo(task=start.start.task, bottle=start.start.bottle, seed=start.start.seed)
        self.start_mono_ns = start.header.capture_mono_ns

    def _read(self) -> list[tuple[str, object]]:
        """Every stream's messages as received (stereo frames whole), in capture order as MCAP plays them."""
        try:
            contents = read_shard(self.path)
            messages = [
                (stream, wire.decode(wire.STREAM_MESSAGES[stream], payload))
                for stream, items in contents.messages.items()
                for _, payload in items
            ]
        except FileNotFoundError:
            raise M2RError(f"shard {self.path} does not exist") from None
        except (*READ_ERRORS, WireError, OSError) as e:
            raise ShardReadError(self.path, e) from None
        messages.sort(key=lambda item: item[1].header.capture_wall_ns)  # the shard's log_time
        return messages

    def __iter__(self) -> Iterator[Sample]:
        # The agent writes its own start/end events; the recorded subtask boundaries are replayed.
        for stream, message in self._messages:
            if stream == "events":
                kind = message.WhichOneof("kind")
                if kind == "end":
                    self.task_success = message.end.task_success
                if kind != "subtask":
                    continue
            offset = message.header.capture_mono_ns - self.start_mono_ns
            message.ClearField("header")
            data = message if stream != "events" else events_pb2.EpisodeEvent(subtask=message.subtask)
            yield Sample(stream, self.start_mono_ns + offset, None, data)


class ReplayRig:
    name = "replay"

    def __init__(self, shards: list[str]) -> None:
        self.paths = [Path(p) for p in shards]
        missing = [str(p) for p in self.paths if not p.exists()]
        if missing:
            raise M2RError(f"shard(s) not found: {', '.join(missing)}")
        for path in self.paths:  # here, before the agent opens its Zenoh session
            check_shard(path)

    @property
    def rates_hz(self) -> dict[str, float]:
        from services.master.settings import StreamRates

        return StreamRates().as_dict()

    def connect(self) -> None:
        pass

    def episodes(self) -> Iterator[ReplayEpisode]:
        for path in self.paths:
            yield ReplayEpisode(path)

    def disconnect(self) -> None:
        pass
