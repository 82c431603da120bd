"""3. Shard writing vs the disk: the ingest's MCAP writer against a plain sequential write of the same bytes.

m2r: services.ingest.shard_writer.ShardWriter, as the ingest's batch path drives it: one `add` per data
message (its channel and 32-bit sequence resolved beforehand, as the path's key cache has them) and one
`write` per stereo frame or event (decoded beforehand, as validation does), on one thread, then `finish`
(the last chunks, metadata, summary, fsync, rename, directory fsync) on one of COMMIT_THREADS threads, as
the ingest's CommitPool runs it, while the next episode is written; its chunks are checksummed,
compressed, hashed and written by the writer's shard I/O threads, as in the ingest. The run ends when
the last shard is durable.
Baseline: the shard files it produced, read into memory first, written again with plain 1 MiB `write`s
+ fsync + close, one file per shard, into the same directory. The rate is shard bytes per second; runs
alternate so both see the same load. CPU is measured per thread (the writing thread, the shard I/O
threads, the commit threads). For context, the same writer also runs with every stage on the writing
thread (how much its threads buy; the profile runs that way too, so one cProfile sees all of it), and
with its open chunks in Python (mcap_records.Batch, the reference of the compiled framing: what compiling
bought).
"""

from __future__ import annotations

import contextlib
import cProfile
import os
import pstats
import statistics
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from bench.common import Report, Row, Table, bench_args, finish, paired_row
from bench.ingest_proc import group_of
from bench.template import Replayer, Template, ensure

TARGET = 0.80  # of the plain write's rate


def _messages(rep: Replayer, episodes: int):
    """Each episode's messages as the writer gets them: (True, (channel, seq32, wall, payload)) for data
    streams (services/ingest/batch.py stores those with `add`), (False, (stream, payload, message, seq,
    wall)) for the rest (`write`). The loop that replays them costs one test and one call a message, as
    the ingest's own loop does: no list is built per message on the timed side."""
    from services.ingest.mcap_records import STREAM_CHANNEL
    from services.ingest.validate import HEADER_ONLY_STREAMS, decode_payload

    out = []
    for _ in range(episodes):
        uid = uuid.uuid4().hex
        msgs = []
        for i in range(len(rep)):
            stream, payload = rep.build(i, "disk", uid, time.time_ns())
            m = decode_payload(stream, payload)
            seq, wall = m.header.seq, m.header.capture_wall_ns
            if stream in HEADER_ONLY_STREAMS:
                msgs.append((True, (STREAM_CHANNEL[stream], seq & 0xFFFFFFFF, wall, payload)))
            else:
                msgs.append((False, (stream, payload, m, seq, wall)))
        out.append((uid, msgs))
    return out


def _payload_bytes(episodes) -> int:
    return sum(len(args[3] if is_add else args[1]) for _, msgs in episodes for is_add, args in msgs)


def _io_cpu_s() -> float:
    """CPU seconds of the shard I/O threads so far."""
    from services.ingest.shard_writer import io_thread_native_ids

    ids = set(io_thread_native_ids())
    return sum(
        time.clock_gettime(time.pthread_getcpuclockid(t.ident))
        for t in threading.enumerate()
        if t.native_id in ids
    )


class _InlinePool:
    """Stands in for the shard I/O pool while profiling: every chunk is written on the calling thread."""

    def submit(self, task) -> None:
        task()


@contextlib.contextmanager
def _python_framing():
    """The shard writer with the reference (Python) open chunk instead of the compiled one."""
    from services.ingest import mcap_records, shard_writer

    saved = shard_writer.Batch
    shard_writer.Batch = mcap_records.Batch
    try:
        yield
    finally:
        shard_writer.Batch = saved


@contextlib.contextmanager
def _inline_io():
    from services.ingest import shard_writer

    saved = shard_writer._io_pool
    shard_writer._io_pool = _InlinePool  # called for the pool: an _InlinePool
    try:
        yield
    finally:
        shard_writer._io_pool = saved


def write_mcap(
    directory: Path, episodes, chunk_bytes: int, profiler=None, commit_threads: int | None = None
) -> tuple[float, list[Path]]:
    """Write every episode's shard; finish each on `commit_threads` threads (the ingest's CommitPool
    count by default; 0: inline, for the profile). Returns the seconds until the last is durable."""
    from services.ingest.commit import COMMIT_THREADS
    from services.ingest.shard_writer import ShardWriter, final_path, partial_path

    threads = COMMIT_THREADS if commit_threads is None else commit_threads
    commits = ThreadPoolExecutor(threads, thread_name_prefix="bench-commit") if threads else None
    finished = []  # futures of CommittedShard, or CommittedShard when inline
    t0 = time.perf_counter()
    if profiler is not None:
        profiler.enable()
    for uid, msgs in episodes:
        w = ShardWriter(partial_path(directory, "disk", uid), chunk_bytes=chunk_bytes)
        add, write = w.add, w.write
        for is_add, args in msgs:
            if is_add:
                add(*args)
            else:
                write(*args)
        final = final_path(directory, "disk", uid)
        if commits is None:
            finished.append(w.finish({"bench": "disk"}, final))
        else:
            finished.append(commits.submit(w.finish, {"bench": "disk"}, final))
    shards = [f if commits is None else f.result() for f in finished]
    if profiler is not None:
        profiler.disable()
    dt = time.perf_counter() - t0
    if commits is not None:
        commits.shutdown()
    return dt, [s.path for s in shards]


def c_work(blobs: list[bytes]) -> dict[str, float]:
    """CPU seconds, on one thread, of the C work every shard's bytes need whoever frames them: the
    SHA-256 of each file, the CRC32 of each chunk's records, the zstd of each compressed chunk's records
    (at the writer's level). The chunks are read back from the shards with mcap's reader."""
    import hashlib
    import io
    import zlib

    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from services.ingest.mcap_records import ZSTD_LEVEL

    chunks = []  # (compressed?, the records)
    for blob in blobs:
        for record in StreamReader(io.BytesIO(blob), emit_chunks=True).records:
            if isinstance(record, Chunk):
                z = record.compression == "zstd"
                chunks.append((z, zstandard.decompress(record.data) if z else record.data))
    zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    t0 = time.thread_time()
    for blob in blobs:
        hashlib.sha256(blob).digest()
    t1 = time.thread_time()
    for _, records in chunks:
        zlib.crc32(records)
    t2 = time.thread_time()
    for z, records in chunks:
        if z:
            zstd.compress(records)
    t3 = time.thread_time()
    return {"SHA-256": t1 - t0, "CRC32": t2 - t1, "zstd": t3 - t2}


def write_plain(directory: Path, blobs: list[bytes], block: int = 1 << 20) -> float:
    directory.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for blob in blobs:
        path = directory / f"{uuid.uuid4().hex}.bin"
        with open(path, "wb", buffering=0) as f:
            view = memoryview(blob)
            for lo in range(0, len(blob), block):
                f.write(view[lo : lo + block])
            os.fsync(f.fileno())
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    return time.perf_counter() - t0


def main() -> None:
    args = bench_args(__doc__.splitlines()[0])
    report = Report("disk", "Shard writing vs the disk")
    report.how = (
        "The ingest's ShardWriter (write per message on one thread; finish = last chunks + summary + "
        "fsync + rename + dir fsync on the commit threads, as the ingest's CommitPool runs it, while the "
        "next episode is written) on the recorded master episode, against a plain 1 MiB-block sequential "
        "write + fsync of the very bytes it produced, same directory, alternated."
    )
    from services.ingest.settings import IngestSettings

    chunk = IngestSettings().chunk_bytes
    rep = Replayer(Template.load(ensure(args.template, args.work)))
    n_eps = 6 if args.quick else 20
    reps = 5 if args.quick else 7
    episodes = _messages(rep, n_eps)
    payload = _payload_bytes(episodes)
    root = args.work / "disk"
    mcap_t, plain_t, shard_bytes, writer_cpu, io_cpu, commit_cpu = [], [], 0, [], [], []
    one_t, one_cpu = [], []  # the same writer with every stage on the writing thread
    floors, plain_cpu = [], []  # c_work of each run's shards; the plain write's CPU (its syscalls)
    py_t = []  # the same writer with the Python framing
    _io_cpu_s()  # starts the I/O threads outside the timing
    for r in range(reps):
        c0, io0, p0 = time.thread_time(), _io_cpu_s(), time.process_time()
        dt, paths = write_mcap(root / f"mcap{r}", episodes, chunk)
        writer_cpu.append(time.thread_time() - c0)
        io_cpu.append(_io_cpu_s() - io0)
        commit_cpu.append(time.process_time() - p0 - writer_cpu[-1] - io_cpu[-1])  # the rest: commits
        blobs = [p.read_bytes() for p in paths]
        shard_bytes = sum(len(b) for b in blobs)
        mcap_t.append(dt)
        c0 = time.thread_time()
        plain_t.append(write_plain(root / f"plain{r}", blobs))
        plain_cpu.append(time.thread_time() - c0)
        floors.append(c_work(blobs))
        for p in paths:
            p.unlink()
        with _python_framing():
            dt, paths = write_mcap(root / f"py{r}", episodes, chunk)
            py_t.append(dt)
        for p in paths:
            p.unlink()
        with _inline_io():
            c0 = time.process_time()
            dt, paths = write_mcap(root / f"one{r}", episodes, chunk, commit_threads=0)
            one_t.append(dt)
            one_cpu.append(time.process_time() - c0)
        for p in paths:
            p.unlink()
    prof = cProfile.Profile()
    with _inline_io():
        write_mcap(root / "profiled", episodes[:2], chunk, prof, commit_threads=0)
    mcap_s, plain_s = sorted(mcap_t)[reps // 2], sorted(plain_t)[reps // 2]
    rate_row = paired_row(
        "MCAP shard write rate",
        [shard_bytes / t / 1e6 for t in mcap_t],
        [shard_bytes / t / 1e6 for t in plain_t],
        "MB/s",
        "plain write + fsync",
        TARGET,
    )
    report.add(rate_row)

    def context_row(what: str, times: list[float], against: str) -> Row:
        """The same shards written another way: its rate against the writer's, paired run by run."""
        ratio = statistics.median(m / t for m, t in zip(mcap_t, times, strict=True))  # rate ratio
        rate = shard_bytes / sorted(times)[reps // 2] / 1e6
        return Row(what, rate, "MB/s", shard_bytes / sorted(mcap_t)[reps // 2] / 1e6, against, ratio)

    report.add(context_row("the same writer with every stage on one thread (context)", one_t, "its threads"))
    report.add(
        context_row(
            "the same writer framing its chunks in Python (context)",
            py_t,
            "compiled (mcap_records_compiled.pyx)",
        )
    )
    floor_s = [sum(f.values()) for f in floors]
    report.add(
        Row(
            "its C work alone, one core (SHA-256 + CRC32 + zstd of the same shards; context)",
            shard_bytes / sorted(floor_s)[reps // 2] / 1e6,
            "MB/s",
            shard_bytes / plain_s / 1e6,
            "plain write + fsync",
            statistics.median(p / f for p, f in zip(plain_t, floor_s, strict=True)),
        )
    )
    report.add(Row("payload rate through the writer", payload / mcap_s / 1e6, "MB/s of received bytes"))
    report.add(
        Row("shard bytes per payload byte", shard_bytes / payload, "(each JPEG once, in its eye's channel)")
    )
    report.tables.append(
        Table(
            f"Runs ({n_eps} episodes, {shard_bytes / 1e6:.0f} MB of shards, {payload / 1e6:.0f} MB payload)",
            [
                "run",
                "MCAP s",
                "plain s",
                "MCAP MB/s",
                "plain MB/s",
                "writing thread CPU s",
                "shard I/O CPU s",
                "commit threads CPU s",
            ],
            [
                [i + 1, m, p, shard_bytes / m / 1e6, shard_bytes / p / 1e6, w, io, c]
                for i, (m, p, w, io, c) in enumerate(
                    zip(mcap_t, plain_t, writer_cpu, io_cpu, commit_cpu, strict=True)
                )
            ],
        )
    )
    st = pstats.Stats(prof)
    groups: dict[str, float] = {}
    for (filename, _line, func), (_cc, _nc, tt, _ct, _c) in st.stats.items():
        g = group_of(filename, func)
        groups[g] = groups.get(g, 0.0) + tt
    total = sum(groups.values())
    top = sorted(groups.items(), key=lambda kv: -kv[1])
    report.tables.append(
        Table(
            "ShardWriter time by component (cProfile, 2 episodes, chunk work inline)",
            ["component", "s", "%"],
            [[k, v, 100 * v / total] for k, v in top if v / total >= 0.01],
        )
    )
    w_cpu, i_cpu = sorted(writer_cpu)[reps // 2], sorted(io_cpu)[reps // 2]
    c_cpu = sorted(commit_cpu)[reps // 2]
    report.note(
        f"CPU per MCAP run (medians): writing thread {w_cpu:.3f} s, shard I/O threads {i_cpu:.3f} s, commit "
        f"threads {c_cpu:.3f} s (the last chunks of each shard, its summary, fsync) = "
        f"{(w_cpu + i_cpu + c_cpu) / mcap_s:.0%} of one core over the {mcap_s:.3f} s run; the plain write "
        "copies into the page cache and waits for the device."
    )
    one_s, one_c = sorted(one_t)[reps // 2], sorted(one_cpu)[reps // 2]
    report.note(
        f"With every stage on the writing thread (no I/O or commit threads) the same shards took "
        f"{one_s:.3f} s for {one_c:.3f} s of CPU, against {mcap_s:.3f} s for {w_cpu + i_cpu + c_cpu:.3f} s "
        "threaded: the threads overlap C work (CRC32, zstd, SHA-256, writes, fsync) that releases the GIL, "
        "but each has to take the GIL back after every such call, so the Python of every stage (a call per "
        "message and the stereo frames' split on the writing thread, the bookkeeping per chunk) runs one at "
        "a time."
    )
    plain_rates = [shard_bytes / t / 1e6 for t in plain_t]
    report.note(
        f"The baseline is the device as the runs found it: the plain write + fsync of the same bytes ran at "
        f"{min(plain_rates):,.0f}-{max(plain_rates):,.0f} MB/s over these runs (a virtual disk behind the "
        "host's cache; its rate has ranged from under 200 MB/s to nearly 2 GB/s within an hour on this "
        f"machine), while the writer's threads need {w_cpu + i_cpu + c_cpu:.3f} CPU-s per run "
        f"({(w_cpu + i_cpu + c_cpu) / mcap_s:.1f} of the {os.cpu_count()} cores over its {mcap_s:.3f} s; "
        f"the writing thread alone {w_cpu:.3f} s, a ceiling of {shard_bytes / w_cpu / 1e6:,.0f} MB/s): "
        "where the device is fast the ratio measures the writer's CPU (framing, CRC32, zstd, SHA-256), not "
        "the disk."
    )
    floor = {k: statistics.median(f[k] for f in floors) for k in floors[0]}
    floor_total, write_cpu = sum(floor.values()), statistics.median(plain_cpu)
    cores = os.cpu_count() or 1
    writer_total = w_cpu + i_cpu + c_cpu
    best_s = max(plain_s, (floor_total + write_cpu) / cores)  # that work and the write's own, every core
    floor_note = (
        f"What no framing can save: the C work every shard's bytes need took {floor_total:.3f} CPU-s per run "
        "on one core ("
        + ", ".join(f"{k} {v:.3f} s" for k, v in floor.items())
        + f"), {floor_total / writer_total:.0%} of the writer's {writer_total:.3f} CPU-s; the plain write's "
        f"own system calls took {write_cpu:.3f} CPU-s."
    )
    if not rate_row.met:
        floor_note += (
            f" With only that work and those calls, spread over all {cores} cores, a writer would take at "
            f"least {best_s:.3f} s, {plain_s / best_s:.0%} of the median plain write's rate: "
        )
        if plain_s / best_s < TARGET:
            floor_note += (
                "the device writes faster than the cores can hash, checksum and compress, so no framing of "
                "the records meets the target here, only less of that work per byte."
            )
        else:
            floor_note += (
                f"that work leaves room for the target; the writer's {writer_total - floor_total:.3f} CPU-s "
                "beyond it (its own writes, the calls per message and the stereo frames' split on the "
                "writing thread, the Python per chunk, the copies into the chunks) and the GIL those stages "
                "share are what keep it from that rate."
            )
    report.note(floor_note)
    if not rate_row.met:  # the row's own verdict (the median of the pairs' ratios)
        python_share = sum(
            v for k, v in groups.items() if "Python" in k or k.startswith("ingest") or "framing" in k
        )
        c_share = {
            k: 100 * groups.get(k, 0.0) / total
            for k in ("SHA-256 of the shard", "CRC32 (mcap)", "zstd compression")
        }
        report.note(
            f"Median MCAP run {mcap_s:.3f} s against {plain_s:.3f} s for the plain write of the same bytes: "
            f"the writing thread frames the records per message and the shard I/O and commit threads "
            f"encode the chunks (SHA-256 {c_share['SHA-256 of the shard']:.0f} %, CRC32 "
            f"{c_share['CRC32 (mcap)']:.0f} %, zstd {c_share['zstd compression']:.0f} % of the profiled "
            f"time; Python {100 * python_share / total:.0f} %), on top of the disk time both pay "
            f"(fsync {100 * groups.get('fsync', 0) / total:.0f} % of the profile)."
        )
    finish(report, args)


if __name__ == "__main__":
    main()
