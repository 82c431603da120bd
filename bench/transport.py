"""1. Transport ceiling vs ingest goodput: the same stations' bytes to a bare subscriber and to the ingest.

Baseline: synthetic stations (bench/stations.py --raw) burst the template episode's messages (the real
master's payload mix: encoders, F/T, gaze, stereo 256² JPEG, events) through a real `m2r router` to a bare
zenoh-python subscriber (bench/raw_sub.py), reliable + BLOCK, shared memory off, all on loopback.
m2r: the same stations, now speaking the delivery protocol, burst to the real ingest (bench/ingest_proc.py
= IngestService with production settings), which validates, dedupes, writes MCAP shards, fsyncs, renames,
catalogues and acks. Goodput = payload bytes of complete committed episodes / (first put → last Ack).
Loss and duplicates are read back from the catalog. A third run profiles the ingest's writer thread
(cProfile: Python-level costs are inflated; the shard I/O and commit threads are not in it); where `perf`
may sample, a fourth one samples the writer thread at the C level (bench/native_profile.py), which hooks
nothing and splits its CPU between the interpreter, protobuf, the Zenoh bindings, libc and the kernel.
"""

from __future__ import annotations

import statistics

from bench import native_profile
from bench.common import Report, Row, Table, bench_args, finish, paired_row, percentile, ratio_row
from bench.fleet import run_ingest, run_raw
from bench.ingest_proc import WRITER
from bench.template import Template, ensure
from services.ingest.settings import IngestSettings


def main() -> None:
    args = bench_args(__doc__.splitlines()[0])
    report = Report("transport", "Transport ceiling vs ingest goodput")
    report.how = (
        "The same synthetic stations (the recorded master episode replayed under new ids) burst their "
        "messages through one `m2r router` on loopback (TCP, shared memory off, reliable + BLOCK): to a "
        "bare zenoh-python subscriber (baseline) and to the real ingest (m2r: validate, dedupe, MCAP, fsync, "
        "catalog, Ack). Rates run from the first put to the last receipt (baseline) or the last Ack (m2r)."
    )
    tpl_path = ensure(args.template, args.work)
    tpl = Template.load(tpl_path)
    stations = 4
    reps = 2 if args.quick else 6
    raw_eps = m2r_eps = 4 if args.quick else 8  # the same messages to both receivers
    # The ingest raises its own threads' priority ([ingest] nice); the bare subscriber runs at the default
    # and at that priority too, and the baseline is the priority faster on its median over the runs, so
    # no ratio comes from the priority alone. (Taking the faster of the two runs in each pair instead
    # would favour whichever run caught the shared machine in a fast spell: its speed changes by half
    # from one second to the next.)
    nice = IngestSettings().nice
    m2rs, pys, raws_at = [], [], {0: [], nice: []}
    for rep in range(reps):  # alternated, so both see the same neighbours' load
        for n in raws_at:
            raws_at[n].append(run_raw(args.work, tpl_path, stations, raw_eps, tag=f"raw{rep}n{n}", nice=n))
        m2rs.append(run_ingest(args.work, tpl_path, stations, m2r_eps, mode="burst", tag=f"m2r{rep}"))
        # the same ingest with its batch loop in Python (batch.py) instead of compiled: what that bought
        pys.append(
            run_ingest(args.work, tpl_path, stations, m2r_eps, mode="burst", python_loop=True, tag=f"py{rep}")
        )
    faster = max(raws_at, key=lambda n: statistics.median(r["bytes_per_s"] for r in raws_at[n]))
    raws = raws_at[faster]  # raws[i] pairs with m2rs[i]: they ran back to back
    prof = run_ingest(args.work, tpl_path, stations, 1, mode="burst", profile=True, tag="profile")
    no_perf = native_profile.unavailable()
    sampled = (
        None
        if no_perf
        else run_ingest(args.work, tpl_path, stations, m2r_eps, mode="burst", native_profile=True, tag="perf")
    )

    def med(xs, key):
        vals = sorted(x[key] for x in xs)
        return vals[len(vals) // 2]

    raw_m = statistics.median(r["msgs_per_s"] for r in raws)
    goodput = paired_row(
        "ingest goodput, bytes/s",
        [m["bytes_per_s"] / 1e6 for m in m2rs],
        [r["bytes_per_s"] / 1e6 for r in raws],
        "MB/s",
        "raw zenoh, the faster priority",
        0.70,
    )
    report.add(goodput)
    report.add(
        paired_row(
            "ingest goodput, messages/s",
            [m["msgs_per_s"] / 1e3 for m in m2rs],
            [r["msgs_per_s"] / 1e3 for r in raws],
            "k msg/s",
            "raw zenoh, the faster priority",
            0.50,
        )
    )
    both = m2rs + pys  # the Python loop must lose nothing either
    lost = sum(m["catalog"]["lost"] for m in both)
    dups = sum(m["catalog"]["duplicates"] for m in both)
    missing = sum(m["catalog"]["episodes"] - m["catalog"]["complete"] for m in both)
    gaps = sum(m["catalog"]["gaps_requested"] for m in both)
    episodes = sum(m["catalog"]["episodes"] for m in both)
    report.add(
        Row(
            "loss / duplicates in the catalog",
            lost + dups + missing,
            f"(lost {lost}, duplicates {dups}, incomplete {missing} of {episodes} episodes; "
            f"gaps refetched {gaps})",
            target="0",
            met=lost + dups + missing == 0,
        )
    )
    raw_lost = sum(r["expected"] - r["messages"] for at in raws_at.values() for r in at)
    report.add(Row("baseline messages not received", raw_lost, "", target="0", met=raw_lost == 0))
    py_ratio = statistics.median(p["bytes_per_s"] / r["bytes_per_s"] for p, r in zip(pys, raws, strict=True))
    report.add(
        Row(
            "ingest goodput with its batch loop in Python (batch.py, not compiled), bytes/s",
            statistics.median(p["bytes_per_s"] for p in pys) / 1e6,
            "MB/s",
            statistics.median(r["bytes_per_s"] for r in raws) / 1e6,
            "raw zenoh, the faster priority",
            py_ratio,
        )
    )
    report.add(
        Row(
            "writer thread CPU per message (ratio: the compiled loop's over the Python loop's)",
            statistics.median(_writer_us(m) for m in m2rs),
            "µs",
            statistics.median(_writer_us(p) for p in pys),
            "the Python loop",
            statistics.median(_writer_us(m) / _writer_us(p) for m, p in zip(m2rs, pys, strict=True)),
        )
    )

    cols = ["run", "MB/s", "k msg/s", "s", "messages", "CPU % sub/ingest", "CPU % router", "CPU % stations"]
    rows = []
    for i, m in enumerate(m2rs):
        for at in raws_at.values():
            r = at[i]
            baseline = " (the pair's baseline)" if r is raws[i] else ""
            rows.append(
                [
                    f"raw zenoh #{i + 1}, nice {r['nice']}{baseline}",
                    r["bytes_per_s"] / 1e6,
                    r["msgs_per_s"] / 1e3,
                    r["seconds"],
                    r["messages"],
                    r["cpu"]["sub"],
                    r["cpu"]["router"],
                    r["cpu"]["stations"],
                ]
            )
        for label, run in ((f"m2r ingest #{i + 1}", m), (f"m2r ingest #{i + 1}, Python loop", pys[i])):
            rows.append(
                [
                    label,
                    run["bytes_per_s"] / 1e6,
                    run["msgs_per_s"] / 1e3,
                    run["seconds"],
                    run["catalog"]["messages"],
                    run["cpu"]["ingest"],
                    run["cpu"]["router"],
                    run["cpu"]["stations"],
                ]
            )
    report.tables.append(Table("Runs (payload mix of one station: " + mix(tpl) + ")", cols, rows))

    # Where the ingest's time goes: threads, then the writer thread's profile.
    ing = m2rs[len(m2rs) // 2]["ingest"]
    threads = ing["threads_cpu_s"]
    writer_cpu = threads.get(WRITER, 0.0)
    busy = m2rs[len(m2rs) // 2]["seconds"]
    total_cpu = sum(threads.values())
    msgs = m2rs[len(m2rs) // 2]["catalog"]["messages"]
    delays = ing.get("threads_run_delay_s", {})
    switches = ing.get("threads_switches", {})
    report.tables.append(
        Table(
            f"Ingest CPU by thread (unprofiled run, {busy:.2f} s first put → last Ack; runnable = ready to "
            "run but waiting for a core, from /proc schedstat; switches: the thread's context switches, "
            "voluntary and not)",
            ["thread", "CPU s", "% of the run", "µs per message", "runnable s", "switches per 1000 messages"],
            [
                [
                    name,
                    cpu,
                    100 * cpu / busy,
                    1e6 * cpu / max(msgs, 1),
                    delays.get(name, 0.0),
                    1e3 * switches.get(name, 0) / max(msgs, 1),
                ]
                for name, cpu in threads.items()
                if cpu > 0
            ],
        )
    )
    p = prof["ingest"]["profile"]
    groups = {k: v for k, v in p["groups"].items() if not k.startswith("waiting")}
    work_s = sum(groups.values())
    report.tables.append(
        Table(
            "Writer thread, cProfile by component (idle waits left out)",
            ["component", "s", "% of busy time"],
            [[k, v, 100 * v / work_s] for k, v in groups.items() if v / work_s >= 0.005],
        )
    )
    report.tables.append(
        Table(
            "Writer thread, top functions by own time (cProfile)",
            ["function", "calls", "own s", "cumulative s"],
            [
                [t["function"], t["calls"], t["tottime_s"], t["cumtime_s"]]
                for t in p["top"]
                if not t["function"].endswith(".acquire")
            ][:12],
        )
    )
    _native_tables(report, sampled, no_perf)
    per_msg_us = 1e6 * writer_cpu / max(msgs, 1)
    ceiling = 1e6 / per_msg_us if per_msg_us else 0.0
    io_us = 1e6 * sum(v for k, v in threads.items() if k.startswith("shard I/O")) / max(msgs, 1)
    rx_us = 1e6 * sum(v for k, v in threads.items() if k.startswith("rx-")) / max(msgs, 1)
    raw_mid = raws[len(raws) // 2]
    raw_us = 1e6 * raw_mid["sub_cpu_s"] / max(raw_mid["messages"], 1)  # its own process CPU, all threads
    report.note(
        f"The ingest used {1e6 * total_cpu / max(msgs, 1):.1f} µs of CPU per message over all its threads: "
        f"the writer thread {per_msg_us:.1f} µs (draining the FIFO channel, validating the header, dedupe, "
        f"framing the MCAP records; {100 * writer_cpu / busy:.0f} % of the run's wall time), the shard "
        f"I/O threads {io_us:.1f} µs (CRC32, zstd, SHA-256 and the writes of the shard, "
        f"each JPEG once, in its eye's Foxglove channel), Zenoh's rx threads {rx_us:.1f} µs; the raw "
        f"subscriber only takes the bytes ({raw_us:.1f} µs). With a whole core the writer thread alone "
        f"would pass ~{ceiling / 1e3:.0f} k msg/s. " + _writer_wait(delays, writer_cpu, per_msg_us, busy)
    )
    med_at = {at[0]["nice"]: statistics.median(r["bytes_per_s"] for r in at) / 1e6 for at in raws_at.values()}
    report.note(
        f"Priorities: the ingest's writer, commit and shard I/O threads ran at nice {ing.get('nice')} (the "
        "default of `[ingest] nice`; below 0 it needs root, CAP_SYS_NICE or the unit's LimitNICE), the "
        "stations, the router and the ingest's Zenoh threads at nice 0; the bare subscriber at nice "
        + " and at nice ".join(f"{n} ({v:.1f} MB/s, median)" for n, v in med_at.items())
        + f"; the baseline is the faster of the two on its median, nice {faster}, each of its runs paired "
        "with the m2r run right after it."
    )
    mc, rc = m2rs[len(m2rs) // 2]["cpu"], raws[len(raws) // 2]["cpu"]
    report.note(
        f"CPU during the runs, % of one core: m2r run ingest {mc['ingest']:.0f}, stations "
        f"{mc['stations']:.0f}, router {mc['router']:.0f}, other users {mc['others']:.0f} (load "
        f"{mc['load1']:.1f}); raw run subscriber {rc['sub']:.0f}, stations {rc['stations']:.0f}, router "
        f"{rc['router']:.0f}, other users {rc['others']:.0f}; of the machine's {100 * _cores()} %. Stations, "
        "router and receiver share these cores, so where they are full the goodput ratio is bounded by the "
        "CPU the whole pipeline spends per message in each run, the receiver's share included."
    )
    # CPU-normalised: what each receiving side spends per message, independent of how much CPU the shared
    # machine happened to give it during its run.
    ing_cpu_us = 1e6 * total_cpu / max(msgs, 1)
    report.add(
        Row(
            "receiving-side CPU per message (ingest, all threads; ratio: ingest's over the subscriber's)",
            ing_cpu_us,
            "µs",
            raw_us,
            "raw subscriber",
            ing_cpu_us / raw_us if raw_us else None,
        )
    )
    report.add(
        ratio_row(
            "goodput ceiling with a whole core for the writer thread (1 / its CPU per message)",
            ceiling / 1e3,
            raw_m / 1e3,
            "k msg/s",
            "raw zenoh (measured)",
            None,
        )
    )
    # The whole pipeline: stations, router and receiver share the cores, so each run's goodput follows
    # the CPU all three spend per message; baseline / m2r of it predicts the goodput ratio.
    pipe_raw = [_pipeline_us(r, r["messages"]) for r in raws]
    pipe_m2r = [_pipeline_us(m, m["catalog"]["messages"]) for m in m2rs]
    pr, pm = (
        statistics.median(sum(x.values()) for x in pipe_raw),
        statistics.median(sum(x.values()) for x in pipe_m2r),
    )
    report.add(
        Row(
            "pipeline CPU per message (stations + router + receiver; ratio: m2r's over the baseline's)",
            pm,
            "µs",
            pr,
            "raw zenoh's pipeline",
            pm / pr if pr else None,
        )
    )
    mid_m, mid_r = (
        {k: statistics.median(x[k] for x in runs) for k in runs[0]} for runs in (pipe_m2r, pipe_raw)
    )
    upstream = mid_m["stations"] + mid_m["router"]
    report.note(
        "The pipeline's CPU per message (medians over the pairs, µs): m2r "
        + ", ".join(f"{k} {v:.2f}" for k, v in mid_m.items())
        + "; baseline "
        + ", ".join(f"{k} {v:.2f}" for k, v in mid_r.items())
        + f". Baseline over m2r, {100 * pr / pm:.1f} %, is what the goodput ratio comes to if the shared "
        f"cores bound both runs; measured, {100 * goodput.ratio:.1f} %. At the same stations and "
        f"router, 70 % needs the ingest at ≤ {pr / 0.70 - upstream:.2f} µs a message over all its threads "
        f"(it used {mid_m['receiver']:.2f}). By this account fewer, larger messages (batching a stream at "
        "the station) would not raise the ratio: the baseline would carry the same fewer messages, and the "
        "ingest's work per byte would weigh more."
    )
    top3 = ", ".join(f"{k} {100 * v / work_s:.0f} %" for k, v in list(groups.items())[:3])
    report.note(f"Profiled writer thread, largest components: {top3} (profiling inflates Python-side costs).")
    acks = [x for m in m2rs for x in m["ack_latency_ms"]]
    report.add(Row("end event → Ack under burst load, p50", percentile(acks, 50), "ms"))
    finish(report, args)


def _writer_us(run: dict) -> float:
    """The writer thread's CPU per committed message in one ingest run, µs."""
    return 1e6 * run["ingest"]["threads_cpu_s"].get(WRITER, 0.0) / max(run["catalog"]["messages"], 1)


def _native_tables(report: Report, sampled: dict | None, no_perf: str | None) -> None:
    """The writer thread's CPU by shared object (perf), or why there is none."""
    if sampled is None:
        report.note(f"No C-level sample of the writer thread: {no_perf}.")
        return
    native = sampled["ingest"]["native_profile"]
    if "error" in native:
        report.note(f"No C-level sample of the writer thread: {native['error']}.")
        return
    rows = [[k, v] for k, v in native["groups"].items() if v >= 0.5]
    title = (
        f"Writer thread sampled by perf at {native['frequency_hz']} Hz (a run of its own, nothing hooked; "
        f"{native['samples']} samples), CPU by component"
    )
    report.tables.append(Table(title, ["component", "% of its samples"], rows))
    report.tables.append(
        Table(
            "Writer thread, top symbols (perf)",
            ["shared object", "symbol", "% of its samples"],
            [[t["dso"], t["symbol"], t["share"]] for t in native["top"]],
        )
    )
    shares = "; ".join(f"{k} {v:.0f} %" for k, v in list(native["groups"].items())[:5])
    report.note(
        f"At the C level (perf, nothing hooked) the writer thread's CPU went to: {shares}. The drain and "
        "the batch loop are compiled (services/ingest/batch_compiled.pyx), so libpython's share is mostly "
        "not bytecode but the Python objects still made or touched per sample: the Zenoh bindings' "
        "Sample, ZBytes, KeyExpr and Encoding, the payload's bytes, and the episode's state (dicts, "
        "attributes, ints). No single symbol dominates."
    )


def _pipeline_us(run: dict, messages: int) -> dict[str, float]:
    """CPU per message (µs) of each process group of a run (stations, router, the receiver)."""
    return {
        ("receiver" if k in ("sub", "ingest") else k): 1e6 * v / max(messages, 1)
        for k, v in run["cpu_s"].items()
    }


def _writer_wait(delays: dict[str, float], writer_cpu: float, per_msg_us: float, wall_s: float) -> str:
    """What the writer thread's wait for a core (schedstat) and its idle time say bounds it."""
    run_delay = delays.get(WRITER, 0.0)
    wait = run_delay / max(writer_cpu, 1e-9)
    idle = max(0.0, 1.0 - (writer_cpu + run_delay) / max(wall_s, 1e-9))
    said = f"For every second of CPU it had, the writer thread spent {wait:.2f} s ready to run but waiting "
    if idle >= 0.2:
        return said + (
            f"for a core (schedstat), and it had nothing to take {100 * idle:.0f} % of the run: samples "
            "reached it more slowly than it took them, so it is not the bound alone; the cores that the "
            "stations, the router and the ingest's other threads share are (the pipeline's CPU below)."
        )
    if wait >= 0.5:
        return said + (
            "for a core (schedstat): what it lacks is CPU, which the stations, the router and the neighbours "
            "share."
        )
    others = sum(v for k, v in delays.items() if k != WRITER)
    return said + (
        "for a core (schedstat): it had one most of the time, so its own CPU per message "
        f"({per_msg_us:.1f} µs) bounds the goodput; the ingest's other threads waited "
        f"{others:.2f} s in all."
    )


def mix(tpl) -> str:
    counts, sizes = tpl.counts(), tpl.bytes_by_stream()
    per_s = tpl.payload_bytes / tpl.duration_s
    streams = ", ".join(
        f"{s} {counts[s] / tpl.duration_s:.3g}/s × {sizes[s] / counts[s]:.0f} B" for s in counts
    )
    return f"{streams}; {per_s / 1e3:.0f} kB/s, {len(tpl.messages) / tpl.duration_s:.0f} msg/s"


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0))


if __name__ == "__main__":
    main()
