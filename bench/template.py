"""A real master episode, recorded once, that synthetic stations replay pre-encoded under new identities.

    .venv/bin/python -m bench.template OUT.pkl [--seed 0]

The recording goes through the master's own path: the sim rig (services/master/rigs/sim.py) at the default
rates (encoders 100 Hz, F/T 500 Hz both arms in one message, gaze 120 Hz, stereo 256² at 10 Hz) and the
EpisodeRecorder (services/master/recorder.py: FK, calibration, the JPEG encode of encode.py, headers,
seqs, spool). What it published is kept in publish order with each message's capture offset.

Replaying: every stream message starts with its Header (field 1, written first by protobuf), so a copy
for another station/episode is `new header + the template's remaining bytes` — no re-encoding of the body.
"""

from __future__ import annotations

import argparse
import collections
import json
import struct
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

FORMAT = "m2r.bench-template/1"


@dataclass
class Template:
    """messages: (stream, capture offset from the episode start in ns, payload) in publish order."""

    messages: list[tuple[str, int, bytes]]
    duration_s: float
    record_s: float  # how long recording took (sim + render + encode)

    def counts(self) -> dict[str, int]:
        return dict(collections.Counter(s for s, _, _ in self.messages))

    def bytes_by_stream(self) -> dict[str, int]:
        out: collections.Counter = collections.Counter()
        for s, _, p in self.messages:
            out[s] += len(p)
        return dict(out)

    @property
    def payload_bytes(self) -> int:
        return sum(len(p) for _, _, p in self.messages)

    def save(self, path: Path) -> None:
        """A JSON index (length-prefixed) followed by the payloads back to back: data, never code."""
        index = {
            "format": FORMAT,
            "duration_s": self.duration_s,
            "record_s": self.record_s,
            "messages": [(s, t, len(p)) for s, t, p in self.messages],
        }
        head = json.dumps(index).encode()
        path.write_bytes(struct.pack("<Q", len(head)) + head + b"".join(p for _, _, p in self.messages))

    @classmethod
    def load(cls, path: Path) -> Template:
        data = Path(path).read_bytes()
        (n,) = struct.unpack_from("<Q", data)
        index = json.loads(data[8 : 8 + n])
        if index.get("format") != FORMAT:
            raise ValueError(f"{path} is not a {FORMAT} file")
        pos, messages = 8 + n, []
        for stream, offset_ns, size in index["messages"]:
            messages.append((stream, offset_ns, data[pos : pos + size]))
            pos += size
        return cls(messages, index["duration_s"], index["record_s"])


def record(seed: int = 0) -> Template:
    """One sim episode through the master's recorder; nothing goes on the network."""
    import services.sim  # noqa: F401  (selects the GL backend before mujoco is imported)
    from services.master.recorder import EpisodeRecorder
    from services.master.rigs.sim import SimRig
    from services.master.spool import Spool

    t0 = time.perf_counter()
    rig = SimRig(first_seed=seed)
    rig.connect()
    out: list[tuple[str, bytes]] = []
    with tempfile.TemporaryDirectory(prefix="m2r-bench-spool-") as spool_dir:
        spool = Spool(Path(spool_dir), 1 << 34)
        try:
            episode = next(iter(rig.episodes()))
            recorder = EpisodeRecorder(
                "template", spool, lambda stream, payload: out.append((stream, payload))
            )
            recorder.start(episode.info, rig.name, rig.rates_hz, episode.start_mono_ns)
            last = episode.start_mono_ns
            for sample in episode:
                recorder.record(sample)
                last = sample.capture_mono_ns
            recorder.end(last, task_success=bool(episode.task_success))
        finally:
            spool.close()
            rig.disconnect()
    from services.common import wire

    messages = []
    for stream, payload in out:
        h = wire.decode(wire.STREAM_MESSAGES[stream], payload).header
        messages.append((stream, h.capture_mono_ns, payload))
    t_first = messages[0][1]
    messages = [(s, t - t_first, p) for s, t, p in messages]
    return Template(messages, messages[-1][1] / 1e9, time.perf_counter() - t0)


def ensure(path: Path | None, work: Path) -> Path:
    """The template file at `path`, else work/template.pkl (recorded now when it is not there yet)."""
    if path is not None and Path(path).exists():
        return Path(path)
    target = work / "template.pkl"
    if not target.exists():
        record().save(target)
    return target


# -- replaying it under another identity --------------------------------------------------------------------


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    n = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        n |= (b & 0x7F) << shift
        if not b & 0x80:
            return n, pos
        shift += 7


class Replayer:
    """Builds the template's messages for (station, episode_uid), stamping capture_wall_ns when built."""

    def __init__(self, template: Template) -> None:
        from m2r.v1 import header_pb2

        self._Header = header_pb2.Header
        self.template = template
        self.parts: list[tuple[str, int, object, bytes]] = []  # stream, offset ns, template header, rest
        # (stream, seq) → index, for answering resend queries from the "spool"
        self.index: dict[tuple[str, int], int] = {}
        for i, (stream, offset, payload) in enumerate(template.messages):
            if payload[0] != 0x0A:
                raise ValueError(f"{stream} message does not start with its header field")
            n, pos = _read_varint(payload, 1)
            header = header_pb2.Header.FromString(payload[pos : pos + n])
            self.parts.append((stream, offset, header, payload[pos + n :]))
            self.index[(stream, header.seq)] = i

    def __len__(self) -> int:
        return len(self.parts)

    def build(self, i: int, station: str, episode_uid: str, wall_ns: int) -> tuple[str, bytes]:
        stream, _, th, rest = self.parts[i]
        h = self._Header(
            station=station,
            episode_uid=episode_uid,
            stream=th.stream,
            seq=th.seq,
            capture_mono_ns=th.capture_mono_ns,
            capture_wall_ns=wall_ns,
        ).SerializeToString()
        return stream, b"\x0a" + _varint(len(h)) + h + rest

    def offset_ns(self, i: int) -> int:
        return self.parts[i][1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    t = record(args.seed)
    t.save(args.out)
    counts, sizes = t.counts(), t.bytes_by_stream()
    mix = ", ".join(f"{s} {counts[s]} × {sizes[s] / counts[s]:.0f} B" for s in counts)
    print(
        f"template: {t.duration_s:.1f} s episode, {len(t.messages)} messages, {t.payload_bytes / 1e6:.2f} MB "
        f"({mix}); recorded in {t.record_s:.1f} s"
    )


if __name__ == "__main__":
    main()
