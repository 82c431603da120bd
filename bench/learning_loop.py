"""8. Learning-loop latency: an episode's commit → the robot running a version whose provenance includes it.

The real commands, each its own process on loopback, sharing one M2R_HOME (a one-box fleet):

    m2r router · m2r ingest · m2r trainer --watch (cpu profile, fine-tuning, polls every 1 s, retrains
    on 1 new episode) · m2r robot (the MuJoCo twin at real-time pace, following `latest`; its registry
    points at an empty directory so every version is fetched over Zenoh, verified and loaded as on a
    separate robot machine)

Seed episodes come from synthetic stations (the recorded master episode replayed, as in the other
benchmarks); once the robot runs the first version, one more episode is committed and timed:

    wait     commit (catalog committed_wall_ns) → the trainer's pass starts training on it
    train    training + evaluation + regression gate + signing and publishing the version
    publish  publish → the announcement reaches a listener on the network
    fetch    announcement → the robot holds the fetched files (the last file written into its cache)
    swap     verify + load + waiting for the robot's running episode to end → its status says the version

Stamps: wall clock, from the catalog, the services' own log lines (ms), file times and a Zenoh tap here.
No baseline: no system compared does this at all; the target is ≤ 10 minutes on this machine.
"""

from __future__ import annotations

import datetime
import json
import re
import threading
import time
from pathlib import Path

from bench.common import PY, Child, Report, Row, Table, bench_args, finish, m2r_command, router
from bench.fleet import FLEET
from bench.template import ensure

POLICY = "bottle-cap"
ROBOT_ID = "robot-1"
TARGET_S = 600.0
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})")


def missing_capabilities() -> list[str]:
    """What is not built yet of what this benchmark runs (empty: measurable)."""
    import importlib

    from services.cli.main import COMMANDS

    missing = []
    by_name = {c.name: c for c in COMMANDS}
    for name, flag in (("trainer", "--watch"), ("robot", "")):
        cmd = by_name.get(name)
        if cmd is None or cmd.module is None:
            missing.append(f"`m2r {name}` ({cmd.missing if cmd else 'no such command'})")
            continue
        try:
            module = importlib.import_module(cmd.module)
        except Exception as e:
            missing.append(f"`m2r {name}` does not import ({type(e).__name__}: {e})")
            continue
        if flag and flag not in Path(module.__file__).read_text():
            missing.append(f"`m2r {name} {flag}`")
    return missing


def log_times(path: Path, pattern: str) -> list[float]:
    """Wall times (s) of the log lines matching `pattern` (local-time asctime stamps)."""
    out = []
    rx = re.compile(pattern)
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return out
    for line in lines:
        m = _STAMP.match(line)
        if m and rx.search(line):
            out.append(datetime.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp())
    return out


class Tap:
    """Listens to the policy's announcements and the robot's status; wall-clock receive times."""

    def __init__(self, endpoint: str) -> None:
        from m2r.v1 import robot_pb2
        from services.common.config import ZenohSettings
        from services.common.keys import FleetKeys
        from services.common.session import open_session
        from trainer.registry.announce import decode_announcement

        keys = FleetKeys(FLEET)
        self.lock = threading.Lock()
        self.announced: dict[str, float] = {}
        self.running: dict[str, float] = {}  # version → first status saying it runs
        self.session = open_session(ZenohSettings(connect=[endpoint], shared_memory=False))

        def on_announce(sample) -> None:
            try:
                ann = decode_announcement(sample.payload.to_bytes())
            except Exception:
                return
            with self.lock:
                self.announced.setdefault(ann.version, time.time())

        def on_status(sample) -> None:
            st = robot_pb2.RobotStatus.FromString(sample.payload.to_bytes())
            if st.policy_version:
                with self.lock:
                    self.running.setdefault(st.policy_version, time.time())

        self.subs = [
            self.session.declare_subscriber(keys.model_announce(POLICY), on_announce),
            self.session.declare_subscriber(keys.robot_status(ROBOT_ID), on_status),
        ]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


LOOP_WAIT_S = 1500  # how long the run waits for the loop to close; past the target it is a miss


class _TooSlow(Exception):
    """No version trained on the new episode was running within LOOP_WAIT_S of its commit."""


def _wait(pred, timeout_s: float, what: str, procs: list[Child]) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        for c in procs:
            if c.proc.poll() is not None:
                raise RuntimeError(
                    f"{c.name} exited ({c.proc.returncode}) while waiting for {what}: {c.tail(600)}"
                )
        time.sleep(0.2)
    raise TimeoutError(f"no {what} within {timeout_s:.0f} s")


def _stations(work: Path, endpoint: str, template: Path, names: str, episodes: int, tag: str) -> dict:
    out = work / f"{tag}.json"
    c = Child(
        tag,
        [
            PY,
            "-m",
            "bench.stations",
            "--endpoint",
            endpoint,
            "--fleet",
            FLEET,
            "--template",
            str(template),
            "--stations",
            names,
            "--episodes",
            str(episodes),
            "--mode",
            "burst",
            "--out",
            str(out),
        ],
        work / "logs",
    )
    try:
        c.expect("ready", 120)
        c.send("go")
        c.expect("done", 300)
    finally:
        c.stop(grace_s=5.0)
    return json.loads(out.read_text())


def main() -> None:
    args = bench_args(__doc__.splitlines()[0])
    report = Report("learning_loop", "Learning-loop latency")
    report.how = (
        "router, ingest, `m2r trainer --watch` (cpu profile, fine-tuning) and `m2r robot` (twin, real-time "
        "pace, fetching versions over Zenoh) as separate processes; after the robot runs a first version, "
        "one new episode is committed and followed until the robot runs a version trained on it."
    )
    missing = missing_capabilities()
    if missing:
        report.add(
            Row(
                "commit → robot running a version trained on it",
                None,
                "not measurable yet: " + "; ".join(missing) + " missing",
                target="≤ 10 min",
            )
        )
        finish(report, args)
        return
    from trainer.profiles import get_profile

    template = ensure(args.template, args.work)
    root = args.work / "loop"
    home, logs = root / "home", args.work / "logs"
    for d in (home, logs, root / "robot-registry", root / "robot-cache"):
        d.mkdir(parents=True, exist_ok=True)
    epochs = get_profile("cpu").epochs
    first_epochs = 2  # the first version only has to exist: it is not the one timed
    finetune_epochs = 5 if args.quick else epochs
    cfg = root / "fleet.toml"
    env = {"M2R_HOME": str(home)}
    # Provisioning, as a deployment does before the fleet starts: the trainer's signing key, whose public
    # half the robot trusts (it reads its trusted keys once, at start).
    from trainer.registry import signing

    signing.load_or_create_signer(home / "keys")
    children: list[Child] = []
    try:
        with router(logs) as r:
            cfg.write_text(
                f'fleet = "{FLEET}"\n[zenoh]\nconnect = ["{r.endpoint}"]\nshared_memory = false\n'
                f'[trainer]\nprofile = "cpu"\nmin_new_episodes = 1\npoll_s = 1.0\nthreads = 1\n'
                f"epochs = {first_epochs}\nfinetune_epochs = {finetune_epochs}\n"
                f'[robot]\nbackend = "twin"\npolicy = "latest"\npace = 1.0\ntorch_threads = 1\n'
                f'registry = "{root / "robot-registry"}"\ncache = "{root / "robot-cache"}"\n'
            )
            tap = Tap(r.endpoint)
            try:
                ingest = Child("loop-ingest", m2r_command("ingest", "--config", str(cfg)), logs, env)
                children.append(ingest)
                ingest.expect("m2r ingest", 60)
                seed = _stations(
                    args.work, r.endpoint, template, "st-000,st-001,st-002,st-003", 2, "loop-seed"
                )
                if seed["acked"] != seed["episodes"]:
                    raise RuntimeError(f"seed episodes not all committed: {seed['acked']}/{seed['episodes']}")
                trainer = Child(
                    "loop-trainer", m2r_command("trainer", "--config", str(cfg), "--watch"), logs, env
                )
                robot = Child("loop-robot", m2r_command("robot", "--config", str(cfg)), logs, env)
                children += [trainer, robot]
                _wait(lambda: tap.running, 600, "first version running on the robot", children)
                with tap.lock:
                    v1 = next(iter(tap.running))
                new = _stations(args.work, r.endpoint, template, "st-new", 1, "loop-new")
                uid = new["uids"][0]
                commit_s = _committed_wall_s(home, uid)

                def trained_on_it() -> str | None:
                    with tap.lock:
                        versions = [v for v in tap.running if v != v1]
                    for v in versions:
                        if uid in _provenance_uids(home, v):
                            return v
                    return None

                try:
                    _wait(
                        lambda: trained_on_it() is not None,
                        LOOP_WAIT_S,
                        "version trained on the new episode running",
                        children,
                    )
                except TimeoutError as e:
                    raise _TooSlow(str(e)) from e
                v2 = trained_on_it()
                with tap.lock:
                    t_running, t_announced = tap.running[v2], tap.announced.get(v2)
            finally:
                tap.close()
                for c in reversed(children):
                    c.stop()
    except (_TooSlow, RuntimeError, TimeoutError, OSError) as e:
        slow = isinstance(e, _TooSlow)  # a measured miss: the loop took longer than the whole wait
        report.add(
            Row(
                "commit → robot running a version trained on it",
                None,
                (f"over {LOOP_WAIT_S} s: {e}" if slow else f"not measurable in this run: {e}")[:600]
                + _last_error(logs),
                target="≤ 600 s",
                met=False if slow else None,
            )
        )
        finish(report, args)
        return
    tlog, rlog = logs / "loop-trainer.log", logs / "loop-robot.log"
    starts = [t for t in log_times(tlog, r"new episodes: training") if t >= commit_s - 1]
    published = [t for t in log_times(tlog, rf"published {POLICY}/{v2}")]
    t_train = starts[0] if starts else None
    t_pub = published[0] if published else None
    fetched = [f.stat().st_mtime for f in (root / "robot-cache" / POLICY / v2).rglob("*") if f.is_file()]
    t_fetched = max(fetched) if fetched else None  # the last file of the version written
    swaps = log_times(rlog, rf"policy {POLICY}/{v2} for the next episode")
    total = t_running - commit_s
    report.add(
        Row(
            "commit → robot running a version trained on it",
            total,
            "s",
            target="≤ 600 s",
            met=total <= TARGET_S,
        )
    )
    steps = [
        ("wait (commit → training starts)", commit_s, t_train),
        ("train (+ evaluate, gate, sign, publish)", t_train, t_pub),
        ("publish → announcement heard", t_pub, t_announced),
        ("fetch (announcement → files in the robot's cache)", t_announced, t_fetched),
        ("verify + load + wait for the episode to end → swap", t_fetched, swaps[0] if swaps else None),
        ("swap → status says it runs", swaps[0] if swaps else None, t_running),
    ]
    rows = [[name, (b - a) if a is not None and b is not None else None] for name, a, b in steps]
    report.tables.append(
        Table(
            f"Breakdown ({v1} → {v2}; fine-tuning {finetune_epochs} epochs at the cpu profile on "
            f"{seed['episodes'] + 1} episodes, 1 torch thread; robot at real-time pace)",
            ["step", "s"],
            rows,
        )
    )
    if args.quick and finetune_epochs != epochs:
        report.note(
            f"Quick mode fine-tunes {finetune_epochs} epochs instead of the cpu profile's {epochs}; the "
            "full run uses the profile's."
        )
    finish(report, args)


def _last_error(logs: Path) -> str:
    """The last exception line of the fleet's logs (what stopped the loop), if any."""
    for name in ("loop-trainer.log", "loop-robot.log", "loop-ingest.log"):
        try:
            lines = (logs / name).read_text(errors="replace").splitlines()
        except OSError:
            continue
        errors = [ln for ln in lines if re.match(r"^\w+(\.\w+)*(Error|Exception): ", ln)]
        if errors:
            return f" ({name}: {errors[-1][:300]})"
    return ""


def _committed_wall_s(home: Path, uid: str) -> float:
    from services.ingest.catalog import Catalog

    with Catalog.open_readonly(home) as catalog:
        rec = catalog.get(uid)
    if rec is None:
        raise RuntimeError(f"episode {uid} is not in the catalog")
    return rec.committed_wall_ns / 1e9


def _provenance_uids(home: Path, version: str) -> set[str]:
    from trainer.registry import store

    path = store.policy_dir(store.models_root(home), POLICY) / version
    summary = store.read_summary(path)
    return {s.get("episode_uid") for s in summary.get("provenance", {}).get("shards", [])}


if __name__ == "__main__":
    main()
