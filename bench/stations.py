"""Synthetic master stations in one process: the template episode replayed, pre-encoded, per station.

    python -m bench.stations --endpoint EP --fleet F --template T --stations a,b --episodes K
                             --mode paced|burst [--raw] --out OUT.json

Each station has its own Zenoh session and follows docs/delivery.md like a real master: demo publishers
(reliable, BLOCK, protobuf schema), its liveliness token, a spool queryable that answers resends with
the original bytes, the end event re-put every 2 s until the ingest's Ack. `--raw` keeps only the
publishers (the transport baseline: the same bytes, the same publishers, nobody acks).

paced: every message at its capture offset in real time (stations staggered over the first second,
       episodes back to back with 0.5 s between); `lateness` says how late the publisher was.
burst: every station publishes as fast as it can (round robin, 256 messages a turn).

Protocol on stdout: "ready" once every publisher matches a subscriber; then it waits for "go" on stdin,
runs, waits for the Acks (m2r mode), prints "done" and writes OUT.json.
"""

from __future__ import annotations

import argparse
import heapq
import json
import sys
import threading
import time
import uuid
from array import array
from pathlib import Path

import zenoh

from bench.template import Replayer, Template
from m2r.v1 import delivery_pb2
from services.common import wire
from services.common.config import ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import demo_publisher, open_session

END_REPEAT_S = 2.0
EPISODE_GAP_S = 0.5
BURST_TURN = 256
# paced: a wake-up puts every message due within EARLY_NS (at most that early), so the process wakes about
# once per EARLY_NS rather than once per message (a wake-up per message cost more CPU than the puts).
EARLY_NS = 1_000_000


class Episode:
    __slots__ = ("end_payload", "end_put_ns", "published", "uid", "walls")

    def __init__(self, n: int) -> None:
        self.uid = uuid.uuid4().hex
        self.walls = array("q", bytes(8 * n))  # capture_wall_ns of each template index as published
        self.published = 0
        self.end_payload = b""
        self.end_put_ns = 0


class Station:
    def __init__(self, name: str, endpoint: str, keys: FleetKeys, replayer: Replayer, raw: bool) -> None:
        self.name = name
        self.keys = keys
        self.replayer = replayer
        self.session = open_session(ZenohSettings(connect=[endpoint], shared_memory=False))
        self.publishers = {
            s: demo_publisher(self.session, keys.master_stream(name, s), wire.schema_name(m))
            for s, m in wire.STREAM_MESSAGES.items()
        }
        self.episodes: dict[str, Episode] = {}
        self.acks: dict[str, tuple[int, int]] = {}  # uid → (monotonic ns of the first Ack, status)
        self.resends_served = 0
        self.lock = threading.Lock()
        self._declared = []
        if not raw:
            self._declared.append(self.session.liveliness().declare_token(keys.alive("master", name)))
            self._declared.append(self.session.declare_queryable(keys.spool_queryable(name), self._on_query))
            self._declared.append(self.session.declare_subscriber(keys.ack(name), self._on_ack))

    def matched(self) -> bool:
        return all(p.matching_status.matching for p in self.publishers.values())

    def new_episode(self) -> Episode:
        ep = Episode(len(self.replayer))
        with self.lock:
            self.episodes[ep.uid] = ep
        return ep

    def put(self, ep: Episode, i: int) -> int:
        wall = time.time_ns()
        stream, payload = self.replayer.build(i, self.name, ep.uid, wall)
        ep.walls[i] = wall
        self.publishers[stream].put(payload)
        ep.published = i + 1
        if i == len(self.replayer) - 1:  # the end event
            ep.end_payload, ep.end_put_ns = payload, time.monotonic_ns()
        return len(payload)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        ack = delivery_pb2.Ack.FromString(sample.payload.to_bytes())
        with self.lock:
            self.acks.setdefault(ack.episode_uid, (time.monotonic_ns(), int(ack.status)))

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            if query.payload is None:
                return
            request = delivery_pb2.ResendRequest.FromString(query.payload.to_bytes())
            stream = wire.STREAM_NAME[request.stream]
            with self.lock:
                ep = self.episodes.get(request.episode_uid)
            if ep is None:
                return
            encoding = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(
                wire.schema_name(wire.STREAM_MESSAGES[stream])
            )
            for r in request.ranges:
                for seq in range(r.first, min(r.last, r.first + 100_000) + 1):
                    i = self.replayer.index.get((stream, seq))
                    if i is None or i >= ep.published:
                        continue
                    _, payload = self.replayer.build(i, self.name, ep.uid, ep.walls[i])
                    query.reply(query.key_expr, payload, encoding=encoding)
                    self.resends_served += 1

    def unacked_endings(self) -> list[bytes]:
        with self.lock:
            return [e.end_payload for u, e in self.episodes.items() if e.end_payload and u not in self.acks]

    def close(self) -> None:
        for d in reversed(self._declared):
            d.undeclare()
        self.session.close()


def run_paced(stations: list[Station], episodes: int, t0_ns: int, lateness: array) -> tuple[int, int]:
    """Every message at its capture offset; returns (messages, bytes)."""
    rep = stations[0].replayer
    n = len(rep)
    period_ns = int((rep.template.duration_s + EPISODE_GAP_S) * 1e9)
    stagger_ns = int(1e9 / max(len(stations), 1))
    heap = []
    state = []
    for k, st in enumerate(stations):
        start = t0_ns + k * stagger_ns
        state.append([st, st.new_episode(), 0, 0, start])  # station, episode, index, episode number, start
        heap.append((start + rep.offset_ns(0), k))
    heapq.heapify(heap)
    msgs = nbytes = 0
    while heap:
        due, k = heap[0]
        now = time.monotonic_ns()
        if due > now + EARLY_NS:
            time.sleep((due - now) / 1e9)
            continue
        s = state[k]
        st, ep, i = s[0], s[1], s[2]
        nbytes += st.put(ep, i)
        msgs += 1
        lateness.append(time.monotonic_ns() - due)
        i += 1
        if i == n:
            s[3] += 1
            if s[3] == episodes:
                heapq.heappop(heap)
                continue
            s[1], i = st.new_episode(), 0
            s[4] += period_ns
        s[2] = i
        heapq.heapreplace(heap, (s[4] + rep.offset_ns(i), k))
    return msgs, nbytes


def run_burst(stations: list[Station], episodes: int) -> tuple[int, int]:
    n = len(stations[0].replayer)
    msgs = nbytes = 0
    for _ in range(episodes):
        eps = [st.new_episode() for st in stations]
        for lo in range(0, n, BURST_TURN):
            for st, ep in zip(stations, eps, strict=True):
                for i in range(lo, min(n, lo + BURST_TURN)):
                    nbytes += st.put(ep, i)
                    msgs += 1
    return msgs, nbytes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--endpoint", required=True)
    p.add_argument("--fleet", default="bench")
    p.add_argument("--template", type=Path, required=True)
    p.add_argument("--stations", required=True, help="comma-separated station names")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--mode", choices=("paced", "burst"), default="paced")
    p.add_argument("--raw", action="store_true", help="publishers only (the transport baseline)")
    p.add_argument("--ack-timeout", type=float, default=120.0)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    replayer = Replayer(Template.load(args.template))
    keys = FleetKeys(args.fleet)
    stations = [Station(n, args.endpoint, keys, replayer, args.raw) for n in args.stations.split(",")]
    deadline = time.monotonic() + 30
    while not all(st.matched() for st in stations):
        if time.monotonic() > deadline:
            print("error: no subscriber matched", flush=True)
            sys.exit(1)
        time.sleep(0.02)
    time.sleep(0.2)  # matching is reported a few ms before puts reach the subscriber (tests/ingest)
    print("ready", flush=True)
    line = sys.stdin.readline().split()
    if not line or line[0] != "go":
        sys.exit(1)
    t0_ns = int(line[1]) if len(line) > 1 else time.monotonic_ns()
    while time.monotonic_ns() < t0_ns:
        time.sleep(max(0.0, (t0_ns - time.monotonic_ns()) / 1e9))

    stop = threading.Event()

    def repeat_endings() -> None:
        while not stop.wait(END_REPEAT_S):
            for st in stations:
                for payload in st.unacked_endings():
                    st.publishers["events"].put(payload)

    repeater = None
    if not args.raw:
        repeater = threading.Thread(target=repeat_endings, daemon=True)
        repeater.start()

    lateness = array("q")
    cpu0 = time.process_time()
    first_ns = time.monotonic_ns()
    if args.mode == "paced":
        msgs, nbytes = run_paced(stations, args.episodes, t0_ns, lateness)
    else:
        msgs, nbytes = run_burst(stations, args.episodes)
    last_ns = time.monotonic_ns()
    publish_cpu_s = time.process_time() - cpu0
    total = len(stations) * args.episodes
    if not args.raw:
        deadline = time.monotonic() + args.ack_timeout
        while sum(len(st.acks) for st in stations) < total and time.monotonic() < deadline:
            time.sleep(0.02)
    else:
        time.sleep(0.5)
    stop.set()
    if repeater is not None:
        repeater.join()
    ack_latency_ms, acked, statuses, last_ack_ns = [], 0, {}, 0
    uids = []
    for st in stations:
        with st.lock:
            for uid, ep in st.episodes.items():
                uids.append(uid)
                if uid in st.acks:
                    t_ack, status = st.acks[uid]
                    acked += 1
                    statuses[status] = statuses.get(status, 0) + 1
                    last_ack_ns = max(last_ack_ns, t_ack)
                    if ep.end_put_ns:
                        ack_latency_ms.append((t_ack - ep.end_put_ns) / 1e6)
    result = {
        "stations": len(stations),
        "episodes": total,
        "uids": uids,
        "messages": msgs,
        "bytes": nbytes,
        "first_put_ns": first_ns,
        "last_put_ns": last_ns,
        "last_ack_ns": last_ack_ns,
        "acked": acked,
        "ack_statuses": statuses,
        "ack_latency_ms": ack_latency_ms,
        "lateness_ms": sorted(x / 1e6 for x in lateness[:: max(1, len(lateness) // 20000)]),
        "lateness_p99_ms": _pct(lateness, 99) / 1e6,
        "lateness_max_ms": (max(lateness) / 1e6) if lateness else 0.0,
        "resends_served": sum(st.resends_served for st in stations),
        "publish_cpu_s": publish_cpu_s,
    }
    for st in stations:
        st.close()
    args.out.write_text(json.dumps(result))
    print("done", flush=True)


def _pct(values: array, q: float) -> float:
    if not values:
        return 0.0
    import numpy as np

    return float(np.percentile(np.frombuffer(values, dtype=np.int64), q))


if __name__ == "__main__":
    main()
