"""The real ingest (services.ingest.service.IngestService, production settings), with measuring hooks.

    python -m bench.ingest_proc --endpoint EP --fleet F --home DIR --out OUT.json [--probe] [--profile]
        [--python-loop]

Nothing of the ingest is replaced; a few methods are wrapped to observe them:

    --probe    Ingestor.handle_samples: publish→stored latency of every live message (time.time_ns() once
               its batch is written — the Ingestor's `stored_walls` hook — minus the capture_wall_ns the
               station stamped when it put the message; commits run on the commit threads, so end→Ack is
               measured by the stations); make_durable: commit durations (finish, fsync, rename,
               catalog, Ack) and of their parts (ShardWriter._write_chunks: the last chunks;
               ShardWriter.finish; Catalog.insert); the largest batch the writer thread drained
               (the Zenoh channel in front of it holds at most queue_max_samples) and the inbox's
               queued bytes every 0.1 s
    --profile  cProfile on the writer thread (IngestService._writer), grouped by component
    --native-profile PERF.DATA
               `perf record` of the writer thread (bench/native_profile.py): its CPU by shared object,
               with nothing of Python hooked

    --python-loop
               the drain, the batch loop and the shard framing in Python (the references in batch.py
               and mcap_records.py) instead of compiled

Always: CPU time, run delay and context switches per thread (/proc/self/task/*/stat, schedstat, status;
Zenoh's Rust threads have names, the Python threads — writer, shard I/O, commit — are told apart by their
native ids), the ingest's counters, the inbox's
backpressure waits, the writer's batch sizes.
Prints "ready" once subscribed; stops (like SIGINT) on "stop" or EOF on stdin, then writes OUT.json.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import cProfile
import json
import logging
import os
import pstats
import re
import sys
import threading
import time
from array import array
from pathlib import Path

from bench import native_profile
from bench.common import short_func
from services.common.config import CommonConfig, ServiceConfig, ZenohSettings
from services.ingest import batch, mcap_records, shard_writer
from services.ingest import commit as commit_module
from services.ingest import ingestor as ingestor_module
from services.ingest import service as service_module
from services.ingest.catalog import Catalog
from services.ingest.ingestor import Ingestor
from services.ingest.service import IngestService
from services.ingest.settings import IngestSettings
from services.ingest.shard_writer import ShardWriter, io_thread_native_ids

CLK_TCK = os.sysconf("SC_CLK_TCK")
# Python-created threads are all "python" in /proc; in this process (main thread idle on stdin), once the
# writer, shard I/O and commit threads are told apart by id, that is zenoh-python's callback dispatch
# (liveliness changes and resend replies: the demo streams go through a FIFO channel instead).
THREAD_NAMES = {"python": "Zenoh callbacks (Python: replies, liveliness)"}
WRITER = "writer thread (Python)"
SHARD_IO = "shard I/O threads (CRC, zstd, SHA-256, writes)"
COMMIT = "commit threads (fsync, rename, catalog, Ack)"


def thread_cpu() -> list[tuple[int, str, float, float, int]]:
    """(tid, name, CPU s, s spent runnable but waiting for a CPU: schedstat's run delay, context switches:
    voluntary and not) per thread."""
    out = []
    for tid in os.listdir("/proc/self/task"):
        try:
            base = f"/proc/self/task/{tid}"
            comm = Path(f"{base}/comm").read_text().strip()
            stat = Path(f"{base}/stat").read_text()
            fields = stat[stat.rindex(")") + 2 :].split()
            delay_ns = int(Path(f"{base}/schedstat").read_text().split()[1])
            status = Path(f"{base}/status").read_text()
            switches = sum(int(n) for n in re.findall(r"ctxt_switches:\s+(\d+)", status))
            cpu_s = (int(fields[11]) + int(fields[12])) / CLK_TCK
            out.append((int(tid), comm, cpu_s, delay_ns / 1e9, switches))
        except (OSError, ValueError):
            continue
    return out


def group_of(filename: str, func: str) -> str:
    """A component name for a profiled function (see docs/benchmarks.md, the ingest's time)."""
    f = func.lower()
    if filename == "~":
        if "zstd" in f or "compress" in f:
            return "zstd compression"
        if "crc32" in f:
            return "CRC32 (mcap)"
        if "sha256" in f or "_hashlib" in f or "openssl" in f:
            return "SHA-256 of the shard"
        if "fsync" in f:
            return "fsync"
        if "write" in f and ("bufferedwriter" in f or "fileio" in f):
            return "file writes"
        if "acquire" in f or "wait" in f or "sleep" in f:
            return "waiting for samples (idle)"
        if "try_recv" in f or "to_bytes" in f:
            return "zenoh receive (try_recv, to_bytes)"
        if "bytesio" in f or "_struct" in f:
            return "record framing (struct, BytesIO)"
        if "fromstring" in f or "serializetostring" in f or "parsefromstring" in f or "message" in f:
            return "protobuf (C: parse/serialize)"
        if "sqlite" in f or "execute" in f or "commit" in f:
            return "catalog (SQLite)"
        return "other builtins"
    path = filename.replace("\\", "/")
    if "/services/ingest/" in path:
        return "ingest: " + path.rsplit("/", 1)[-1].removesuffix(".py")
    if "/mcap/" in path:
        return "mcap records (Python)"
    if "/google/protobuf/" in path or "_pb2" in path:
        return "protobuf (Python side)"
    if path.endswith("threading.py") or path.endswith("queue.py"):
        return "waiting for samples (idle)"
    if "/sqlite3/" in path:
        return "catalog (SQLite)"
    if path.endswith("/enum.py"):
        return "enum (Python)"
    if "/services/common/" in path:
        return "common: " + path.rsplit("/", 1)[-1].removesuffix(".py")
    return "other Python"


def profile_summary(prof: cProfile.Profile, top: int = 20) -> dict:
    st = pstats.Stats(prof)
    rows = []
    groups: collections.Counter = collections.Counter()
    for (filename, line, func), (_cc, nc, tt, ct, _callers) in st.stats.items():
        groups[group_of(filename, func)] += tt
        short = "/".join(Path(filename).parts[-2:])
        rows.append(
            (tt, ct, nc, f"{short}:{line}({func})" if filename != "~" else short_func(filename, func))
        )
    rows.sort(reverse=True)
    return {
        "total_s": st.total_tt,
        "top": [{"function": r[3], "calls": r[2], "tottime_s": r[0], "cumtime_s": r[1]} for r in rows[:top]],
        "groups": dict(groups.most_common()),
    }


def _timed(fn, into: list[float]):
    """`fn`, wrapped so that each call's duration (s) is appended to `into`."""

    def timed(*a, **kw):
        t0 = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            into.append(time.perf_counter() - t0)

    return timed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--endpoint", required=True)
    p.add_argument("--fleet", default="bench")
    p.add_argument("--home", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--probe", action="store_true")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--native-profile", type=Path, metavar="PERF.DATA")
    p.add_argument("--python-loop", action="store_true")
    args = p.parse_args()
    logging.basicConfig(level="INFO", format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.python_loop:  # what is compiled: the samples' drain, their handling, the chunks' framing
        Ingestor.handle_samples = Ingestor.handle_samples_reference
        service_module.drain = batch.drain_reference
        shard_writer.Batch = mcap_records.Batch

    latency = array("q")
    commits: list[float] = []
    phases: dict[str, list[float]] = collections.defaultdict(list)
    queue_max = [0]
    if args.probe:
        handle_samples, make_durable = Ingestor.handle_samples, commit_module.make_durable

        def _handle_samples(self, samples):
            self.stored_walls = walls = []
            try:
                handle_samples(self, samples)
            finally:
                self.stored_walls = None
            now = time.time_ns()
            latency.extend(now - w for w in walls)

        Ingestor.handle_samples = _handle_samples
        commit_module.make_durable = ingestor_module.make_durable = _timed(make_durable, commits)
        ShardWriter._write_chunks = _timed(ShardWriter._write_chunks, phases["last chunks"])
        finish = "finish (last chunks, summary, fsyncs, rename)"
        ShardWriter.finish = _timed(ShardWriter.finish, phases[finish])
        Catalog.insert = _timed(Catalog.insert, phases["catalog insert"])
    prof = cProfile.Profile() if args.profile else None
    writer_tid = [0]
    writer = IngestService._writer

    def _writer(self):
        writer_tid[0] = threading.get_native_id()
        if prof is not None:
            prof.enable()
        try:
            writer(self)
        finally:
            if prof is not None:
                prof.disable()

    IngestService._writer = _writer

    cfg = ServiceConfig(
        CommonConfig(fleet=args.fleet, zenoh=ZenohSettings(connect=[args.endpoint], shared_memory=False)),
        IngestSettings(),
    )
    args.home.mkdir(parents=True, exist_ok=True)
    service = IngestService(cfg, home=args.home)
    service.start()
    stop = threading.Event()

    def watch_queue() -> None:
        while not stop.wait(0.1):
            queue_max[0] = max(queue_max[0], service._inbox.queued_bytes, service.batch_max_bytes)

    watcher = threading.Thread(target=watch_queue, daemon=True)
    if args.probe:
        watcher.start()
    io_tids = io_thread_native_ids()
    sampler = None
    if args.native_profile:
        sampler = native_profile.ThreadSampler(writer_tid[0], args.native_profile)
    with sampler or contextlib.nullcontext():
        cpu0 = {tid: (cpu, delay, sw) for tid, _, cpu, delay, sw in thread_cpu()}
        t0 = time.monotonic()
        print("ready", flush=True)
        for line in sys.stdin:
            if line.strip() == "stop":
                break
        wall = time.monotonic() - t0
    threads = collections.Counter()
    run_delay = collections.Counter()
    switches = collections.Counter()
    named = {writer_tid[0]: WRITER, **dict.fromkeys(io_tids, SHARD_IO)}
    named.update(dict.fromkeys(service._ingestor.commit_thread_native_ids, COMMIT))
    for tid, comm, cpu, delay, sw in thread_cpu():
        name = named.get(tid) or THREAD_NAMES.get(comm, comm)
        cpu_before, delay_before, sw_before = cpu0.get(tid, (0.0, 0.0, 0))
        threads[name] += cpu - cpu_before
        run_delay[name] += delay - delay_before
        switches[name] += sw - sw_before
    stop.set()
    service.stop()
    snap = service.counters.snapshot()
    stations = snap.stations.values()
    out = {
        "wall_s": wall,
        "threads_cpu_s": dict(threads.most_common()),
        "threads_run_delay_s": dict(run_delay),
        "threads_switches": dict(switches),
        "messages_written": sum(s.messages_written for s in stations),
        "bytes_written": snap.bytes_written,
        "duplicates_dropped": sum(s.duplicates_dropped for s in stations),
        "gaps_requested": sum(s.gaps_requested for s in stations),
        "messages_lost": sum(s.messages_lost for s in stations),
        "episodes_committed": sum(s.episodes_committed for s in stations),
        "rejected": dict(snap.rejected),
        "events": dict(snap.events),
        "backpressure_waits": service.backpressure_waits,
        "queue_max_bytes": max(queue_max[0], service.batch_max_bytes),
        "nice": service.nice,
        "batches": service.batches,
        "batch_max_samples": service.batch_max_samples,
        "batch_max_bytes": service.batch_max_bytes,
        "latency_ms": _percentiles(latency),
        "commit_s": commits,
        "commit_phases_s": phases,
        "profile": profile_summary(prof) if prof is not None else None,
        "native_profile": native_profile.summary(args.native_profile) if sampler is not None else None,
    }
    args.out.write_text(json.dumps(out))
    print("stopped", flush=True)


def _percentiles(values: array) -> dict:
    import numpy as np

    if not values:
        return {"count": 0}
    a = np.frombuffer(values, dtype=np.int64) / 1e6
    q = np.percentile(a, [50, 90, 99, 99.9])
    return {"count": len(a), "p50": q[0], "p90": q[1], "p99": q[2], "p999": q[3], "max": float(a.max())}


if __name__ == "__main__":
    main()
