"""2. Station capacity: how many default-profile stations, paced in real time, one ingest sustains.

Each station replays the recorded master episode (encoders 100 Hz, F/T 500 Hz, gaze 120 Hz, stereo 256²
JPEG 10 Hz, events) pre-encoded, each message put at its capture offset in real time, episodes back to
back, speaking the delivery protocol (spool queryable, Acks). One real ingest (production settings)
takes them all through one router. A point N is sustained when:

    zero loss      every episode committed complete, no duplicates, in the catalog
    latency        publish→stored p99 < 200 ms (stamped by the station at put, read once the ingest's
                   writer thread has written the message into its shard) and end→Ack p99 < 200 ms (the
                   commit: last chunks, fsync, rename, catalog, Ack)
    bounded RSS    the ingest's peak RSS in the last 40 % of the run ≤ 1.15 × its peak before + 16 MB,
                   and no batch its writer thread drained (nor its reply inbox) held more than 32 MiB
    offered        the stations' publish lateness p99 < 200 ms

The baseline of this benchmark is the real-time offer itself: the stations' publish lateness says whether
the load was offered at the rate claimed (the stations share the machine's cores with the ingest here;
a late put also starts its publish→stored latency late, so a point whose stations fell behind is not
sustained, whatever the ingest's latency).
"""

from __future__ import annotations

import math
from pathlib import Path

from bench.common import Report, Row, Table, bench_args, finish, percentile
from bench.fleet import run_ingest
from bench.template import Template, ensure

LAT_P99_MS = 200.0
QUEUE_MAX = 32 << 20
PER_PROCESS = 16


def point(work: Path, tpl: Path, n: int, episodes: int) -> dict:
    r = run_ingest(
        work, tpl, n, episodes, mode="paced", procs=math.ceil(n / PER_PROCESS), probe=True, tag=f"cap{n}"
    )
    ing, cat = r["ingest"], r["catalog"]
    rss = r["rss"]
    t_end = rss[-1][0] if rss else 0.0
    before = [b for t, b in rss if t < 0.6 * t_end] or [0]
    after = [b for t, b in rss if t >= 0.6 * t_end] or [0]
    rss_ok = max(after) <= 1.15 * max(before) + (16 << 20) and ing["queue_max_bytes"] <= QUEUE_MAX
    lat = ing["latency_ms"]
    ack_p99 = percentile(r["ack_latency_ms"], 99)
    loss_ok = cat["ok"] and cat["complete"] == cat["episodes"] and r["acked"] == r["episodes"]
    lat_ok = (
        lat.get("p99", math.inf) < LAT_P99_MS and (ack_p99 if ack_p99 is not None else math.inf) < LAT_P99_MS
    )
    offer_ok = r["lateness_p99_ms"] is not None and r["lateness_p99_ms"] < LAT_P99_MS
    return {
        "n": n,
        "cpu_ingest": r["cpu"]["ingest"],
        "cpu_router": r["cpu"]["router"],
        "cpu_stations": r["cpu"]["stations"],
        "cpu_others": r["cpu"]["others"],
        "load1": r["cpu"]["load1"],
        "lat_p50": lat.get("p50"),
        "lat_p99": lat.get("p99"),
        "lat_max": lat.get("max"),
        "ack_p99": ack_p99,
        "rss_max_mb": max(b for _, b in rss) / 1e6 if rss else None,
        "queue_max_mb": ing["queue_max_bytes"] / 1e6,
        "lost": cat["lost"] + (cat["episodes"] - cat["complete"]),
        "dups": cat["duplicates"],
        "gaps": cat["gaps_requested"],
        "late_p99": r["lateness_p99_ms"],
        # while the stations record (the stream rates; the 0.5 s between a station's episodes left out)
        "msgs_per_s": r["messages"] / max(episodes * Template.load(tpl).duration_s, 1e-9),
        "mb_per_s": r["bytes"] / 1e6 / max(episodes * Template.load(tpl).duration_s, 1e-9),
        "writer_cpu": ing["threads_cpu_s"].get("writer thread (Python)", 0.0) / max(ing["wall_s"], 1e-9),
        # CPU per message by thread group (µs): the writer, the shard I/O threads, all of them
        "us_writer": 1e6 * ing["threads_cpu_s"].get("writer thread (Python)", 0.0) / max(cat["messages"], 1),
        "us_io": 1e6
        * sum(v for k, v in ing["threads_cpu_s"].items() if k.startswith("shard I/O"))
        / max(cat["messages"], 1),
        "us_total": 1e6 * sum(ing["threads_cpu_s"].values()) / max(cat["messages"], 1),
        "commit_ms": _commit_ms(ing),
        "ok": loss_ok and lat_ok and rss_ok and offer_ok,
        "why": ", ".join(
            w
            for w, bad in (
                ("loss", not loss_ok),
                ("latency", not lat_ok),
                ("memory", not rss_ok),
                ("stations behind real time", not offer_ok),
            )
            if bad
        ),
    }


def _commit_ms(ing: dict) -> dict[str, tuple[float | None, float | None]]:
    """p50 / p99 (ms) of a whole commit and of each of its phases (bench/ingest_proc.py --probe)."""
    out = {}
    for name, seconds in (("commit", ing["commit_s"]), *ing["commit_phases_s"].items()):
        ms = [1e3 * s for s in seconds]
        out[name] = (percentile(ms, 50), percentile(ms, 99))
    return out


def main() -> None:
    args = bench_args(__doc__.splitlines()[0])
    report = Report("capacity", "Station capacity of one ingest")
    report.how = (
        "N synthetic stations replay the recorded master episode in real time (default rates, stereo 256² "
        "JPEG, pre-encoded) to one real ingest through one router; each point runs every station for "
        "whole episodes. Sustained = zero loss (catalog), publish→stored p99 and end→Ack p99 < 200 ms, "
        "bounded ingest RSS. Stations, router and ingest all share this machine's cores."
    )
    tpl = ensure(args.template, args.work)
    episodes = 2 if args.quick else 3
    sweep = [4, 8, 16, 32] if args.quick else [4, 8, 16, 24, 32, 40, 48, 64]
    points = []
    fails = 0
    for n in sweep:
        p = point(args.work, tpl, n, episodes)
        points.append(p)
        print(
            f"[capacity] N={n}: {'sustained' if p['ok'] else 'NOT sustained (' + p['why'] + ')'}; ingest CPU "
            f"{p['cpu_ingest']:.0f} %, p99 {p['lat_p99'] or 0:.0f} ms, "
            f"end→Ack p99 {p['ack_p99'] or 0:.0f} ms, "
            f"RSS {p['rss_max_mb'] or 0:.0f} MB, lost {p['lost']}",
            flush=True,
        )
        fails = 0 if p["ok"] else fails + 1
        if not args.quick and fails >= 2:
            break
    sustained = [p["n"] for p in points if p["ok"]]
    best = max(sustained) if sustained else 0
    # The knee: the largest N such that it and every smaller N measured were sustained.
    knee = 0
    for p in points:
        if not p["ok"]:
            break
        knee = p["n"]
    tested = ", ".join(str(p["n"]) for p in points)
    report.add(
        Row(
            "stations sustained (zero loss, p99 < 200 ms, bounded RSS, offered in real time)",
            knee,
            f"stations (tested {tested})",
            target="≥ 32",
            met=knee >= 32,
        )
    )
    if best != knee:
        report.note(f"N={best} was sustained but a smaller N was not: the knee is taken as {knee}.")
    cols = [
        "stations",
        "offered msg/s while recording",
        "offered MB/s while recording",
        "ingest CPU %",
        "writer thread %",
        "router CPU %",
        "stations CPU %",
        "neighbours' CPU %",
        "load avg",
        "ingest µs/msg",
        "writer µs/msg",
        "shard I/O µs/msg",
        "p50 ms",
        "p99 ms",
        "end→Ack p99 ms",
        "RSS max MB",
        "largest batch MB",
        "lost",
        "dups",
        "gaps refetched",
        "publisher late p99 ms",
        "sustained",
    ]
    rows = [
        [
            p["n"],
            p["msgs_per_s"],
            p["mb_per_s"],
            p["cpu_ingest"],
            100 * p["writer_cpu"],
            p["cpu_router"],
            p["cpu_stations"],
            p["cpu_others"],
            p["load1"],
            p["us_total"],
            p["us_writer"],
            p["us_io"],
            p["lat_p50"],
            p["lat_p99"],
            p["ack_p99"],
            p["rss_max_mb"],
            p["queue_max_mb"],
            p["lost"],
            p["dups"],
            p["gaps"],
            p["late_p99"],
            "yes" if p["ok"] else f"no ({p['why']})",
        ]
        for p in points
    ]
    report.tables.append(Table("Sweep (each point: every station records whole episodes)", cols, rows))
    phases = list(dict.fromkeys(name for p in points for name in p["commit_ms"]))
    report.tables.append(
        Table(
            "Commits on the commit threads, p50 / p99 ms (the whole commit, then its parts: the last chunks "
            "are encoded, or waited for on the shard I/O threads, inside finish; the Ack follows the insert)",
            ["stations", *phases],
            [[p["n"], *(_p50_p99(p["commit_ms"].get(name)) for name in phases)] for p in points],
        )
    )
    first_bad = next((p for p in points if not p["ok"]), None)
    if first_bad is not None:
        fb = first_bad
        busy = fb["cpu_ingest"] + fb["cpu_router"] + fb["cpu_stations"] + fb["cpu_others"]
        report.note(
            f"At N={fb['n']} ({fb['why']}): the ingest used {fb['cpu_ingest']:.0f} % of a core (its writer "
            f"thread {100 * fb['writer_cpu']:.0f} %), the stations {fb['cpu_stations']:.0f} %, the router "
            f"{fb['cpu_router']:.0f} % and other users' processes {fb['cpu_others']:.0f} % (load average "
            f"{fb['load1']:.1f}): {busy:.0f} % of the machine's {100 * _cores()} %. "
            + (
                "The cores were full, so the ingest's queue and latency grew with what it was not given."
                if busy >= 90 * _cores()
                else "The cores were not full: the ingest's own processing rate is the bound."
            )
            + _commit_note(fb)
        )
    us = sorted(p["us_total"] for p in points)[len(points) // 2]
    usw = sorted(p["us_writer"] for p in points)[len(points) // 2]
    usi = sorted(p["us_io"] for p in points)[len(points) // 2]
    report.note(
        f"Paced in real time, a message costs the ingest {us:.0f} µs of CPU (median over the sweep; writer "
        f"thread {usw:.0f} µs, shard I/O threads {usi:.0f} µs, the rest Zenoh's rx threads and the commit "
        "threads)" + _burst_comparison(args.work)
    )
    per_station = [(p["cpu_ingest"] / p["n"], 100 * p["writer_cpu"] / p["n"]) for p in points if p["ok"]]
    if per_station:
        ing = sorted(x for x, _ in per_station)[len(per_station) // 2]
        wri = sorted(y for _, y in per_station)[len(per_station) // 2]
        report.note(
            f"Cost per station, measured at the sustained points: {ing:.1f} % of a core for the whole ingest "
            f"process, {wri:.1f} % for its writer thread. The writer thread is the ingest's one serial "
            f"stage, so with a free core for it the ingest saturates near {100 / wri:.0f} stations, and "
            f"near {100 / ing:.0f} on one core for the whole process, an extrapolation of the measured "
            f"per-station cost; on this shared {_cores()}-core machine the stations, the router and the "
            "neighbours take the rest."
        )
    try:
        from bench.plot import Panel, draw

        ns = [p["n"] for p in points]
        img = args.work / "bench_capacity.png"
        draw(
            [
                Panel(
                    "CPU vs stations",
                    "stations",
                    "% of one core",
                    {
                        "ingest": (ns, [p["cpu_ingest"] for p in points]),
                        "router": (ns, [p["cpu_router"] for p in points]),
                        "stations (all)": (ns, [p["cpu_stations"] for p in points]),
                        "neighbours": (ns, [p["cpu_others"] for p in points]),
                    },
                    logx=True,
                ),
                Panel(
                    "Latency p99 vs stations",
                    "stations",
                    "ms (log scale)",
                    {
                        "publish->stored": (ns, [p["lat_p99"] for p in points]),
                        "end->Ack": (ns, [p["ack_p99"] for p in points]),
                    },
                    hlines={"target 200 ms": LAT_P99_MS},
                    logx=True,
                    logy=True,
                ),
                Panel(
                    "Ingest memory vs stations",
                    "stations",
                    "MB",
                    {
                        "RSS max": (ns, [p["rss_max_mb"] for p in points]),
                        "largest batch": (ns, [p["queue_max_mb"] for p in points]),
                    },
                    logx=True,
                ),
            ],
            img,
            title=f"m2r station capacity: one ingest, {_cores()} cores shared with stations and router",
        )
        report.images.append(str(img))
    except Exception as e:  # a plot must not cost the numbers
        report.note(f"plot not drawn: {e}")
    finish(report, args)


def _burst_comparison(work: Path) -> str:
    """The same cost under burst load, from the transport benchmark's report in this run (if it ran)."""
    try:
        rep = Report.read(work / "transport.report.json")
    except (OSError, ValueError, KeyError, TypeError):
        return "."
    burst = next((r.value for r in rep.rows if r.figure.startswith("receiving-side CPU per message")), None)
    if not burst:
        return "."
    return (
        f", against {burst:.0f} µs when the same messages arrive in a burst (transport benchmark, this run): "
        "at real-time rates Zenoh's rx thread wakes for nearly every sample and each of the writer thread's "
        "drains (one per 2 ms at most: services/ingest/service.py POLL_MIN_S) finds only the samples that "
        "arrived since the last, where a burst fills whole batches."
    )


def _commit_note(p: dict) -> str:
    """What the commits of point `p` say of its end→Ack latency (the commit is most of an Ack's way)."""
    whole = p["commit_ms"].get("commit")
    if not whole or whole[1] is None or p["ack_p99"] is None:
        return ""
    parts = ", ".join(
        f"{k} {v[1]:.0f} ms" for k, v in p["commit_ms"].items() if k != "commit" and v[1] is not None
    )
    return (
        f" End→Ack p99 was {p['ack_p99']:.0f} ms; a commit on the commit threads took {whole[1]:.0f} ms at "
        f"p99 ({whole[0]:.0f} ms median)" + (f"; its parts at p99: {parts}." if parts else ".")
    )


def _p50_p99(pair: tuple[float | None, float | None] | None) -> str:
    if pair is None or pair[0] is None:
        return "—"
    return f"{pair[0]:.1f} / {pair[1]:.1f}"


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0))


if __name__ == "__main__":
    main()
