"""Benchmark (not collected by pytest): ingest write throughput through a real router, end to end.

    .venv/bin/python -m tests.ingest.bench_throughput [--frames 400] [--small 20000]

One fake master publishes one episode as fast as it can; the time from its first put to the Ack is the
ingest's end-to-end rate (Zenoh on loopback, validate, dedupe, MCAP write, fsync, rename, catalog).
"small" messages are wrench samples (~130 B); frames are StereoFrames of two 256x256 JPEGs of noise
(~2 x 55 KiB, the worst case for the codec; real scenes are 6-11 KiB per eye).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import simplejpeg

from m2r.v1 import header_pb2
from services.common import wire
from services.ingest.catalog import Catalog
from tests.conftest import RouterProcess, free_port
from tests.ingest.conftest import running_ingest
from tests.ingest.fake_master import FakeMaster, stream_message


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=400, help="stereo frames")
    parser.add_argument("--small", type=int, default=20000, help="wrench messages")
    args = parser.parse_args()
    noise = np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8)
    big_jpeg = simplejpeg.encode_jpeg(noise, quality=90)
    router = RouterProcess(f"tcp/127.0.0.1:{free_port()}")
    try:
        for label, counts in (
            ("small", {"joints": 1, "wrench": args.small, "gaze": 1, "stereo": 1}),
            ("frames", {"joints": 1, "wrench": 1, "gaze": 1, "stereo": args.frames}),
        ):
            home = Path(tempfile.mkdtemp(prefix="m2r-bench-"))
            with (
                running_ingest(router.endpoint, home, chunk_bytes=1 << 20, status_period_s=1.0),
                FakeMaster(router.endpoint, "bench") as master,
            ):
                master.wait_for_subscriber()
                episode = master.new_episode(counts)
                if label == "frames":
                    _swap_jpegs(episode, big_jpeg)
                payload_bytes = sum(len(p) for _, _, p in episode.order)
                t0 = time.perf_counter()
                master.publish(episode)
                master.end(episode)
                assert master.wait_acked([episode.uid], timeout_s=300)
                dt = time.perf_counter() - t0
            with Catalog.open_readonly(home) as catalog:
                record = catalog.get(episode.uid)
            assert record.lost == 0 and record.messages == len(episode.order) + 1
            print(
                f"{label:>6}: {record.messages} messages, {payload_bytes / 1e6:.1f} MB payload, "
                f"shard {record.bytes / 1e6:.1f} MB in {dt:.2f} s -> {record.messages / dt:,.0f} msg/s, "
                f"{payload_bytes / dt / 1e6:.1f} MB/s (gaps refetched: {record.gaps_requested})"
            )
    finally:
        router.stop()


def _swap_jpegs(episode, jpeg: bytes) -> None:
    for i, (stream, seq, payload) in enumerate(episode.order):
        if stream == "stereo":
            frame = wire.decode(wire.STREAM_MESSAGES["stereo"], payload)
            header = header_pb2.Header()
            header.CopyFrom(frame.header)
            new = stream_message("stereo", header, seq)
            new.left.jpeg = new.right.jpeg = jpeg
            episode.order[i] = (stream, seq, new.SerializeToString())


if __name__ == "__main__":
    main()
