"""Running synthetic stations against the real ingest (or the bare subscriber) through a real router.

Every process is its own OS process on loopback (tcp/127.0.0.1, shared memory off), as in production:

    m2r router  ◀── bench.stations (1..P processes, a Zenoh session per station) ──▶  bench.ingest_proc
                                                                                 or bench.raw_sub

Both functions start, measure and stop everything they start (also on errors) and return plain dicts.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from bench.common import PY, Child, Sampler, router
from bench.template import Template
from services.common.keys import FleetKeys

FLEET = "bench"


def station_names(n: int) -> list[str]:
    return [f"st-{i:03d}" for i in range(n)]


def _split(names: list[str], procs: int) -> list[list[str]]:
    procs = max(1, min(procs, len(names)))
    return [names[i::procs] for i in range(procs)]


def _station_child(name: str, endpoint: str, template: Path, names, episodes, mode, raw, out, logs) -> Child:
    argv = [PY, "-m", "bench.stations", "--endpoint", endpoint, "--fleet", FLEET, "--template", str(template)]
    argv += ["--stations", ",".join(names), "--episodes", str(episodes), "--mode", mode, "--out", str(out)]
    if raw:
        argv.append("--raw")
    return Child(name, argv, logs)


def _go(children: list[Child], lead_s: float = 0.3) -> int:
    t0 = time.monotonic_ns() + int(lead_s * 1e9)
    for c in children:
        c.send(f"go {t0}")
    return t0


def run_raw(
    work: Path,
    template: Path,
    stations: int,
    episodes: int,
    procs: int = 1,
    tag: str = "raw",
    nice: int | None = None,
) -> dict:
    """Burst the stations' bytes to a bare subscriber (at `nice`, if given); rate from the first put to
    the last receipt."""
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    n_msgs = len(Template.load(template).messages) * stations * episodes
    children: list[Child] = []
    with router(logs) as r:
        try:
            sub_out = work / f"{tag}-sub.json"
            sub = Child(
                f"{tag}-sub",
                [
                    PY,
                    "-m",
                    "bench.raw_sub",
                    "--endpoint",
                    r.endpoint,
                    "--key",
                    FleetKeys(FLEET).all_master_streams(),
                    "--expect",
                    str(n_msgs),
                    "--out",
                    str(sub_out),
                    "--timeout",
                    "300",
                    *(["--nice", str(nice)] if nice is not None else []),
                ],
                logs,
            )
            children.append(sub)
            sub.expect("ready", 60)
            outs = []
            for k, names in enumerate(_split(station_names(stations), procs)):
                out = work / f"{tag}-stations-{k}.json"
                outs.append(out)
                children.append(
                    _station_child(
                        f"{tag}-st{k}", r.endpoint, template, names, episodes, "burst", True, out, logs
                    )
                )
            for c in children[1:]:
                c.expect("ready", 90)
            sampler = Sampler(
                {"sub": [sub.pid], "router": [r.pid], "stations": [c.pid for c in children[1:]]}
            )
            sampler.start()
            _go(children[1:])
            sub.expect("done", 600)
            sampler.stop()
            for c in children[1:]:
                c.expect("done", 60)
            st = [json.loads(o.read_text()) for o in outs]
            res = json.loads(sub_out.read_text())
        finally:
            for c in children:
                c.stop(grace_s=3.0)
    first = min(s["first_put_ns"] for s in st)
    dt = (res["last_ns"] - first) / 1e9
    return {
        "messages": res["messages"],
        "expected": n_msgs,
        "bytes": res["bytes"],
        "seconds": dt,
        "msgs_per_s": res["messages"] / dt,
        "bytes_per_s": res["bytes"] / dt,
        "cpu": {
            **{k: sampler.cpu_percent(k) for k in ("sub", "router", "stations")},
            "others": sampler.others_percent(),
            "load1": sampler.load1,
        },
        "cpu_s": {k: sampler.cpu_s(k) for k in ("sub", "router", "stations")},  # over the sampled window
        "publish_s": max(s["last_put_ns"] for s in st) / 1e9 - first / 1e9,
        "sub_cpu_s": res["cpu_s"],  # the subscriber's own CPU (all its threads) while it received
        "nice": res.get("nice", 0),  # what the subscriber ran at (a refused --nice leaves it)
    }


def run_ingest(
    work: Path,
    template: Path,
    stations: int,
    episodes: int,
    *,
    mode: str,
    procs: int = 1,
    probe: bool = False,
    profile: bool = False,
    native_profile: bool = False,
    python_loop: bool = False,
    tag: str = "m2r",
    ack_timeout_s: float = 120.0,
) -> dict:
    """Stations (m2r protocol) → the real ingest; the stations', the ingest's and the catalog's view."""
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    tpl = Template.load(template)
    home = work / f"home-{tag}"
    children: list[Child] = []
    with router(logs) as r:
        try:
            ingest_out = work / f"{tag}-ingest.json"
            argv = [PY, "-m", "bench.ingest_proc", "--endpoint", r.endpoint, "--fleet", FLEET]
            argv += ["--home", str(home), "--out", str(ingest_out)]
            argv += ["--probe"] * probe + ["--profile"] * profile + ["--python-loop"] * python_loop
            if native_profile:  # perf record of the writer thread (bench/native_profile.py)
                argv += ["--native-profile", str(work / f"{tag}-writer.perf")]
            ingest = Child(f"{tag}-ingest", argv, logs)
            children.append(ingest)
            ingest.expect("ready", 90)
            outs = []
            for k, names in enumerate(_split(station_names(stations), procs)):
                out = work / f"{tag}-stations-{k}.json"
                outs.append(out)
                children.append(
                    _station_child(
                        f"{tag}-st{k}", r.endpoint, template, names, episodes, mode, False, out, logs
                    )
                )
            for c in children[1:]:
                c.expect("ready", 120)
            sampler = Sampler(
                {"ingest": [ingest.pid], "router": [r.pid], "stations": [c.pid for c in children[1:]]}
            )
            sampler.start()
            t0 = _go(children[1:])
            run_s = episodes * (tpl.duration_s + 0.5) + 1.0 if mode == "paced" else 0.0
            for c in children[1:]:
                c.expect("done", run_s + ack_timeout_s + 120)
            sampler.stop()
            ingest.send("stop")
            ingest.expect("stopped", 120)
            st = [json.loads(o.read_text()) for o in outs]
            ing = json.loads(ingest_out.read_text())
        finally:
            for c in children:
                c.stop(grace_s=3.0)
    uids = [u for s in st for u in s["uids"]]
    catalog = check_catalog(home, uids, len(tpl.messages))
    first = min(s["first_put_ns"] for s in st)
    last_ack = max(s["last_ack_ns"] for s in st)
    payload = sum(s["bytes"] for s in st)
    msgs = sum(s["messages"] for s in st)
    dt = (last_ack - first) / 1e9 if last_ack else float("nan")
    rss = sampler.rss["ingest"]
    return {
        "home": str(home),
        "stations": st,
        "ingest": ing,
        "catalog": catalog,
        "messages": msgs,
        "bytes": payload,
        "seconds": dt,
        "msgs_per_s": catalog["messages"] / dt if last_ack else 0.0,
        # complete committed episodes only: each is exactly the template's payload bytes
        "bytes_per_s": tpl.payload_bytes * catalog["complete"] / dt if last_ack else 0.0,
        "cpu": {
            **{k: sampler.cpu_percent(k) for k in ("ingest", "router", "stations")},
            "others": sampler.others_percent(),
            "load1": sampler.load1,
        },
        "cpu_s": {k: sampler.cpu_s(k) for k in ("ingest", "router", "stations")},  # over the sampled window
        "rss": rss,
        "t0_ns": t0,
        "acked": sum(s["acked"] for s in st),
        "episodes": stations * episodes,
        "ack_latency_ms": [x for s in st for x in s["ack_latency_ms"]],
        "lateness_p99_ms": max(s["lateness_p99_ms"] for s in st),
        "lateness_max_ms": max(s["lateness_max_ms"] for s in st),
        "resends_served": sum(s["resends_served"] for s in st),
    }


def check_catalog(home: Path, uids: list[str], messages_each: int) -> dict:
    """Loss and duplicates as the catalog records them, for every episode the stations published."""
    from services.ingest.catalog import Catalog

    found = committed = complete = lost = dups = gaps = msgs = 0
    bad: list[str] = []
    with Catalog.open_readonly(home) as catalog:
        for uid in uids:
            rec = catalog.get(uid)
            if rec is None:
                bad.append(f"{uid}: not in the catalog")
                continue
            found += 1
            committed += rec.status == "committed"
            complete += rec.status == "committed" and rec.messages == messages_each and not rec.lost
            lost += rec.lost
            dups += rec.duplicates_dropped
            gaps += rec.gaps_requested
            msgs += rec.messages
            if rec.status != "committed" or rec.messages != messages_each or rec.lost:
                bad.append(f"{uid}: {rec.status}, {rec.messages}/{messages_each} messages, lost {rec.lost}")
    return {
        "episodes": len(uids),
        "catalogued": found,
        "committed": committed,
        "complete": complete,
        "messages": msgs,
        "expected_messages": messages_each * len(uids),
        "lost": lost,
        "duplicates": dups,
        "gaps_requested": gaps,
        "bad": bad[:10],
        "ok": not bad and found == len(uids) and dups == 0,
    }
