"""What every benchmark shares: the result model, the printed result line, processes, sampling, stats.

A benchmark module `bench/<name>.py` has `main()` taking `--json OUT --work DIR [--quick] [--template F]`
and writes one `Report` as JSON; bench/run.py runs each as its own process (a process group it can stop)
and writes docs/benchmarks.md from the reports.

Every figure is measured next to its baseline in the same run, because these machines are shared and
absolute rates drift with the neighbours' load: the ratio is the result, the absolute numbers are context.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RERUN_ANALYTICS", "false")


# -- results -----------------------------------------------------------------------------------------------


@dataclass
class Row:
    """One measured figure against its target. `ratio` is m2r / baseline where there is a baseline."""

    figure: str
    value: float | None
    unit: str = ""
    baseline: float | None = None
    baseline_label: str = ""
    ratio: float | None = None
    target: str = ""  # e.g. "≥ 70 % of baseline", "p99 ≤ 50 ms"; empty: context only
    met: bool | None = None  # None: no target (context) or not measurable

    def line(self, bench: str) -> str:
        value = "n/a" if self.value is None else f"{fmt(self.value)} {self.unit}".strip()
        parts = [f"[{bench}] {self.figure}: {value}"]
        if self.baseline is not None:
            parts.append(f"vs {self.baseline_label} {fmt(self.baseline)} {self.unit}".rstrip())
        if self.ratio is not None:
            parts.append(f"= {100 * self.ratio:.1f} %")
        if self.target:
            parts.append(f"(target {self.target})")
        if self.met is not None:
            parts.append("MET" if self.met else "MISSED")
        return " ".join(parts)


@dataclass
class Table:
    title: str
    columns: list[str]
    rows: list[list]


@dataclass
class Report:
    name: str
    title: str
    rows: list[Row] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what bounds a missed target, measured; caveats
    images: list[str] = field(default_factory=list)  # repo-relative paths
    how: str = ""  # one paragraph: what is compared with what
    error: str = ""

    def add(self, row: Row) -> Row:
        self.rows.append(row)
        print(row.line(self.name), flush=True)
        return row

    def note(self, text: str) -> None:
        self.notes.append(text)
        print(f"[{self.name}] note: {text}", flush=True)

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=1, default=_jsonable))

    @classmethod
    def read(cls, path: Path) -> Report:
        d = json.loads(path.read_text())
        d["rows"] = [Row(**r) for r in d["rows"]]
        d["tables"] = [Table(**t) for t in d["tables"]]
        return cls(**d)


def _jsonable(x):
    if hasattr(x, "item"):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def ratio_row(
    figure: str,
    value: float,
    baseline: float,
    unit: str,
    baseline_label: str,
    min_ratio: float | None,
    *,
    target_text: str = "",
) -> Row:
    """A higher-is-better figure against a baseline; met when value/baseline ≥ min_ratio."""
    r = value / baseline if baseline else None
    met = None if min_ratio is None or r is None else r >= min_ratio
    target = target_text or (
        f"≥ {100 * min_ratio:.0f} % of {baseline_label}" if min_ratio is not None else ""
    )
    return Row(figure, value, unit, baseline, baseline_label, r, target, met)


def paired_row(
    figure: str, values: list[float], baselines: list[float], unit: str, baseline_label: str, min_ratio: float
) -> Row:
    """Runs taken in alternating pairs: medians of both sides, and the median of the per-pair ratios (each
    pair ran back to back, under about the same neighbours' load)."""
    import statistics

    ratio = statistics.median(v / b for v, b in zip(values, baselines, strict=True) if b)
    return Row(
        figure,
        statistics.median(values),
        unit,
        statistics.median(baselines),
        baseline_label,
        ratio,
        f"≥ {100 * min_ratio:.0f} % of {baseline_label}",
        ratio >= min_ratio,
    )


def short_func(filename: str, func: str) -> str:
    """A profiled function's readable name: 'TensorBase.div_', 'torch.stack', 'servo.py:apply'."""
    import re

    if filename != "~":
        return f"{Path(filename).name}:{func}"
    m = re.match(r"<method '(\w+)' of '([\w.]+)' objects>", func)
    if m:
        return f"{m.group(2).rsplit('.', 1)[-1]}.{m.group(1)}"
    m = re.match(r"<built-in method ([\w.]+)>", func)
    if m:
        return m.group(1).replace("._functions", "")
    return func.strip("<>")


def fmt(x: float) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, int) and not isinstance(x, bool):
        return f"{x:,}" if abs(x) >= 10_000 else str(x)
    ax = abs(x)
    if ax >= 1e6:
        return f"{x:,.0f}"
    if ax >= 100:
        return f"{x:,.0f}"
    if ax >= 10:
        return f"{x:.1f}"
    if ax >= 1:
        return f"{x:.2f}"
    return f"{x:.3g}"


def percentile(values: Sequence[float], q: float) -> float | None:
    if not len(values):
        return None
    import numpy as np

    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


# -- the command line every benchmark module takes ---------------------------------------------------------


def bench_args(description: str, extra=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--json", type=Path, help="write the Report here")
    p.add_argument("--work", type=Path, help="scratch directory (default: a new temp dir)")
    p.add_argument("--quick", action="store_true", help="the few-minutes mode")
    p.add_argument("--template", type=Path, help="a recorded template episode (bench/template.py)")
    if extra is not None:
        extra(p)
    args = p.parse_args()
    if args.work is None:
        import tempfile

        args.work = Path(tempfile.mkdtemp(prefix="m2r-bench-"))
    args.work.mkdir(parents=True, exist_ok=True)
    return args


def finish(report: Report, args: argparse.Namespace) -> None:
    if args.json:
        report.write(args.json)


# -- processes ---------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def m2r_command(*args: str) -> list[str]:
    return [PY, "-m", "services.cli.main", *args]


class Child:
    """A child process with line-oriented stdout (its protocol) and stderr to a log file."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict | None = None) -> None:
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            argv,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            cwd=REPO,
            env={**os.environ, **(env or {})},
        )
        self.pid = self.proc.pid

    def expect(self, word: str, timeout_s: float = 60.0) -> str:
        """Read stdout lines until one starts with `word`; raises on EOF or timeout."""
        deadline = time.monotonic() + timeout_s
        result: list[str] = []

        def reader() -> None:
            while True:
                line = self.proc.stdout.readline()
                if not line:
                    return
                if line.startswith(word):
                    result.append(line.strip())
                    return

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        t.join(max(0.0, deadline - time.monotonic()))
        if not result:
            raise RuntimeError(f"{self.name} did not say {word!r} within {timeout_s:.0f} s: {self.tail()}")
        return result[0]

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def wait(self, timeout_s: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 30.0, grace_s: float = 0.0) -> int:
        """Signal the process (after `grace_s` for it to exit by itself), then kill it if it lingers."""
        if grace_s > 0:
            self.wait(grace_s)
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)
            if self.wait(timeout_s) is None:
                self.proc.kill()
                self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            with contextlib.suppress(OSError, BrokenPipeError):
                f.close()
        self._log.close()
        return self.proc.returncode

    def tail(self, n: int = 2000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""


class Router:
    """A real `m2r router` on a free loopback port (shared memory off: the ZenohSettings default)."""

    def __init__(self, log_dir: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.child = Child("router", m2r_command("router", "--listen", self.endpoint), log_dir)
        self.child.expect("m2r router", 30)
        self.pid = self.child.pid

    def stop(self) -> None:
        self.child.stop(signal.SIGTERM)


@contextlib.contextmanager
def router(log_dir: Path) -> Iterator[Router]:
    r = Router(log_dir)
    try:
        yield r
    finally:
        r.stop()


# -- sampling CPU and memory of processes ------------------------------------------------------------------


class Sampler:
    """Samples CPU time and RSS of named pids every `period_s` (psutil) until stopped."""

    def __init__(self, pids: dict[str, list[int]], period_s: float = 0.5) -> None:
        import psutil

        self._procs = {name: [psutil.Process(p) for p in ps] for name, ps in pids.items()}
        self.period_s = period_s
        self.rss: dict[str, list[tuple[float, int]]] = {name: [] for name in pids}
        self._cpu0: dict[str, float] = {}
        self._cpu1: dict[str, float] = {}
        self._t0 = self._t1 = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _cpu(self, name: str) -> float:
        total = 0.0
        for p in self._procs[name]:
            with contextlib.suppress(Exception):
                t = p.cpu_times()
                total += t.user + t.system
        return total

    @staticmethod
    def _machine() -> tuple[float, float]:
        import psutil

        t = psutil.cpu_times()
        # Linux counts guest time inside user (and guest_nice inside nice), so they are not added again;
        # steal is the hypervisor running other machines, no process of this one.
        not_ours = sum(getattr(t, f, 0.0) for f in ("idle", "iowait", "steal", "guest", "guest_nice"))
        return sum(t) - not_ours, sum(t)

    def start(self) -> Sampler:
        self._t0 = time.monotonic()
        self._m0 = self._machine()
        self._load0 = os.getloadavg()[0]
        self._cpu0 = {n: self._cpu(n) for n in self._procs}
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            now = time.monotonic() - self._t0
            for name, procs in self._procs.items():
                rss = 0
                for p in procs:
                    with contextlib.suppress(Exception):
                        rss += p.memory_info().rss
                self.rss[name].append((now, rss))

    def stop(self) -> None:
        self._t1 = time.monotonic()
        self._cpu1 = {n: self._cpu(n) for n in self._procs}
        self._m1 = self._machine()
        self.load1 = os.getloadavg()[0]
        self._stop.set()
        self._thread.join()

    def machine_busy_percent(self) -> float:
        """Every process's CPU on this machine over the window, % of one core (ours and the neighbours')."""
        busy = self._m1[0] - self._m0[0]
        return 100.0 * busy / max(self._t1 - self._t0, 1e-9)

    def others_percent(self) -> float:
        """The machine's CPU not used by the sampled processes, % of one core."""
        return max(0.0, self.machine_busy_percent() - sum(self.cpu_percent(n) for n in self._procs))

    def cpu_percent(self, name: str) -> float:
        """CPU over the sampled window, % of one core."""
        return 100.0 * self.cpu_s(name) / max(self._t1 - self._t0, 1e-9)

    def cpu_s(self, name: str) -> float:
        """CPU seconds of `name`'s processes over the sampled window."""
        return self._cpu1[name] - self._cpu0[name]


def machine() -> dict:
    """What the numbers were measured on."""
    import platform

    model = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    load = os.getloadavg()
    return {
        "nproc": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)),
        "cpu": model,
        "load_avg": [round(x, 2) for x in load],
        "python": platform.python_version(),
        "kernel": platform.release(),
    }


def cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system
