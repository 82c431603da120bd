"""Where one thread's CPU goes at the machine level: `perf record` sampling it, summed by shared object.

cProfile sees Python calls and inflates them (it hooks every one); a sampling profiler at the C level
does not, and it splits the time of one Python line between the interpreter, the C extensions it calls
and the kernel. Used by bench/ingest_proc.py (`--native-profile`) on the ingest's writer thread.

    with ThreadSampler(tid, out_path):   # perf record -t TID, stopped like Ctrl-C
        ...
    summary(out_path)                    # {"samples": N, "groups": {...: share}, "top": [...]}
                                         # or {"error": why} when perf recorded nothing readable

Needs the `perf` tool and the right to sample (root, or kernel.perf_event_paranoid ≤ 1); `unavailable()`
says why not, and the benchmark leaves the table out with that reason.
"""

from __future__ import annotations

import collections
import shutil
import signal
import subprocess
import time
from pathlib import Path

FREQUENCY_HZ = 999  # not a multiple of the kernel's tick, so samples do not lock onto periodic work

# Shared object (its file name) → the component it stands for, by substring, first match wins.
GROUPS = (
    ("batch_compiled", "the compiled drain and batch loop (services/ingest/batch_compiled.pyx)"),
    ("mcap_records_compiled", "the compiled chunk framing (services/ingest/mcap_records_compiled.pyx)"),
    ("libpython", "Python interpreter and objects (libpython)"),
    ("_message", "protobuf decode and fields (upb, C)"),
    ("zenoh", "Zenoh bindings (try_recv, to_bytes, key, encoding)"),
    ("libc.so", "libc (copies, malloc)"),
    ("kernel", "kernel (page faults, scheduling, syscalls)"),
    ("_struct", "struct (record headers)"),
)


def unavailable() -> str | None:
    """Why this machine cannot sample a thread with perf, or None when it can."""
    if shutil.which("perf") is None:
        return "the perf tool is not installed"
    try:
        probe = subprocess.run(
            ["perf", "record", "-q", "-o", "/dev/null", "--", "true"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"perf record failed: {e}"
    if probe.returncode != 0:
        said = probe.stderr.strip().splitlines()
        return f"perf record is not allowed here: {said[-1] if said else f'exit {probe.returncode}'}"
    return None


class ThreadSampler:
    """`perf record` of one thread from enter to exit."""

    def __init__(self, tid: int, out: Path) -> None:
        self.tid, self.out = tid, out
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> ThreadSampler:
        # perf's messages go to a file beside its data (a pipe nobody reads could fill and stall it)
        with open(log_path(self.out), "w") as log:
            self._proc = subprocess.Popen(
                ["perf", "record", "-q", "-F", str(FREQUENCY_HZ), "-t", str(self.tid), "-o", str(self.out)],
                stdout=subprocess.DEVNULL,
                stderr=log,
            )
        time.sleep(0.3)  # perf attaches before the caller says it is ready
        return self

    def __exit__(self, *_exc) -> None:
        if self._proc is None:
            return
        self._proc.send_signal(signal.SIGINT)  # perf writes its file and exits
        try:
            self._proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def log_path(data: Path) -> Path:
    return data.with_name(data.name + ".log")


def group_of(dso: str) -> str:
    for needle, name in GROUPS:
        if needle in dso:
            return name
    return f"other ({dso})"


def summary(data: Path, top: int = 12) -> dict:
    """Shares of the samples by component and the top symbols, from `perf report` on `data`; {"error": why}
    when there is nothing to report (a failed recording must not cost the benchmark its other figures)."""
    try:
        report = subprocess.run(
            ["perf", "report", "-i", str(data), "--stdio", "--no-children", "-g", "none", "-s", "dso,sym"],
            capture_output=True,
            text=True,
            timeout=120,
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return {"error": f"perf report failed: {e}"}
    if report.returncode != 0:
        said = [*_lines(log_path(data)), *report.stderr.strip().splitlines()]
        why = said[-1] if said else f"exit {report.returncode}"
        return {"error": f"perf recorded nothing readable: {why}"}
    out = report.stdout
    groups: collections.Counter[str] = collections.Counter()
    symbols: list[tuple[float, str, str]] = []
    samples = 0
    for line in out.splitlines():
        if line.startswith("# Samples:"):
            samples = _count(line.split(":", 1)[1].split()[0])
        if not line.strip() or line.startswith("#"):
            continue
        # "    12.34%  libpython3.11.so.1.0   [.] _PyEval_EvalFrameDefault"
        share, rest = line.split("%", 1)
        dso, _, sym = rest.strip().partition(" ")
        pct = float(share)
        groups[group_of(dso)] += pct
        symbols.append((pct, dso, sym.strip().removeprefix("[.] ").removeprefix("[k] ")))
    symbols.sort(reverse=True)
    return {
        "samples": samples,
        "frequency_hz": FREQUENCY_HZ,
        "groups": {k: round(v, 2) for k, v in groups.most_common()},
        "top": [{"share": p, "dso": d, "symbol": s[:90]} for p, d, s in symbols[:top]],
    }


def _lines(path: Path) -> list[str]:
    try:
        return path.read_text().strip().splitlines()
    except OSError:
        return []


def _count(text: str) -> int:
    """perf prints '24K' for large counts."""
    scale = {"K": 1_000, "M": 1_000_000}.get(text[-1:], 1)
    return int(float(text.rstrip("KM")) * scale)
