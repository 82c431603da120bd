"""Run m2r's benchmarks, each beside its baseline, and write docs/benchmarks.md.

    .venv/bin/python -m bench.run [--quick] [--only NAME[,NAME]] [--out FILE.md] [--keep]

Benchmarks, in order (each runs as its own process group, stopped on timeout):

    transport      raw zenoh pub/sub vs the ingest's committed goodput (+ where the ingest's time goes)
    capacity       default-profile stations in real time: how many one ingest sustains
    disk           the ingest's MCAP shard writer vs a plain sequential write + fsync of the same bytes
    train_input    the cpu profile's training step fed from the shard cache vs from in-memory tensors
    policy_step    one control step of the policy (cpu and paper profiles) + FLOP/s vs torch.matmul
    twin           physics steps/s vs bare mujoco.mj_step; the twin's real-time factor
    image          JPEG encode (master) and decode (dataset) vs simplejpeg directly
    learning_loop  commit → the robot running a version trained on it (the whole fleet)

Every result line prints the figure, its baseline and ratio, its target and MET/MISSED. --quick takes a
few minutes; the full run sweeps further and repeats more. The full run writes docs/benchmarks.md (the
committed results); --quick writes var/bench/benchmarks-quick.md, so a quick look never replaces them;
with --only, nothing is written unless --out is given. The markdown is commit-ready: tables, the exact
command, the machine and its load.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import PY, REPO, Report, Row, fmt, machine

BENCHMARKS: list[tuple[str, str, bool, int, int]] = [
    # name, title, needs the template, quick timeout s, full timeout s
    ("transport", "1. Transport ceiling vs ingest goodput", True, 240, 900),
    ("capacity", "2. Station capacity", True, 420, 3600),
    ("disk", "3. Shard writing vs the disk", True, 180, 900),
    ("train_input", "4. Training input pipeline", True, 300, 1200),
    ("policy_step", "5. Policy step", False, 240, 900),
    ("twin", "6. Twin", False, 240, 900),
    ("image", "7. Image path", False, 120, 600),
    ("learning_loop", "8. Learning-loop latency", True, 600, 2400),
]
NAMES = [b[0] for b in BENCHMARKS]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a few minutes instead of the full sweep")
    p.add_argument("--only", help=f"comma-separated subset of: {', '.join(NAMES)}")
    p.add_argument(
        "--out",
        type=Path,
        help="markdown to write (default: docs/benchmarks.md; with --quick var/bench/benchmarks-quick.md; "
        "with --only none)",
    )
    p.add_argument("--keep", action="store_true", help="keep the scratch directory (logs, shards)")
    args = p.parse_args()
    selected = NAMES if not args.only else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in selected if n not in NAMES]
    if unknown:
        p.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(NAMES)}")
    out = args.out
    if out is None and not args.only:
        out = REPO / ("var/bench/benchmarks-quick.md" if args.quick else "docs/benchmarks.md")
    command = (
        "python -m bench.run"
        + (" --quick" if args.quick else "")
        + (f" --only {args.only}" if args.only else "")
    )
    host = machine()
    started = datetime.datetime.now().astimezone()
    print(f"m2r benchmarks ({'quick' if args.quick else 'full'}): {', '.join(selected)}", flush=True)
    print(
        f"machine: {host['nproc']} CPUs ({host['affinity']} usable), {host['cpu']}, load average "
        f"{' / '.join(str(x) for x in host['load_avg'])} at start",
        flush=True,
    )
    work = Path(tempfile.mkdtemp(prefix="m2r-bench-"))
    reports: list[tuple[str, str, Report, float]] = []
    t_all = time.monotonic()
    try:
        template = None
        if any(b[2] for b in BENCHMARKS if b[0] in selected):
            template = work / "template.pkl"
            print("recording the template episode (sim rig → the master's recorder) ...", flush=True)
            try:
                r = subprocess.run(
                    [PY, "-m", "bench.template", str(template)],
                    cwd=REPO,
                    capture_output=True,
                    text=True,
                    timeout=600,
                )
                print(r.stdout.strip() or r.stderr[-2000:], flush=True)
                ok = r.returncode == 0
            except subprocess.TimeoutExpired:  # the benchmarks that need it say so; the others still run
                print("recording the template timed out after 600 s", flush=True)
                ok = False
            if not ok:
                template = None
        for name, title, needs_template, quick_to, full_to in BENCHMARKS:
            if name not in selected:
                continue
            print(f"\n== {title} ==", flush=True)
            t0 = time.monotonic()
            report = _run_one(
                name, title, work, template, args.quick, quick_to if args.quick else full_to, needs_template
            )
            reports.append((name, title, report, time.monotonic() - t0))
            print(f"== {name}: {time.monotonic() - t0:.0f} s", flush=True)
        elapsed = time.monotonic() - t_all
        print(f"\nall done in {elapsed / 60:.1f} min\n", flush=True)
        _print_summary(reports)
        if out is not None:  # before the scratch directory goes: the images are copied from it
            text = render(reports, command, host, started, elapsed, args.quick, out)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(text)
            print(f"wrote {out}")
    finally:
        if args.keep:
            print(f"scratch kept in {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


def _run_one(name, title, work, template, quick, timeout_s, needs_template) -> Report:
    report_path = work / f"{name}.report.json"
    argv = [PY, "-m", f"bench.{name}", "--json", str(report_path), "--work", str(work)]
    if quick:
        argv.append("--quick")
    if template is not None:
        argv += ["--template", str(template)]
    elif needs_template:
        return Report(name, title, error="the template episode could not be recorded")
    proc = subprocess.Popen(argv, cwd=REPO, start_new_session=True, stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            _, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            _, err = proc.communicate()
        partial = Report.read(report_path) if report_path.exists() else Report(name, title)
        partial.error = f"timed out after {timeout_s} s"
        return partial
    finally:
        _reap_group(proc.pid)
    if proc.returncode != 0 or not report_path.exists():
        tail = (err or "").strip().splitlines()[-8:]
        print("\n".join(tail), file=sys.stderr)
        return Report(name, title, error=f"exit status {proc.returncode}: " + " | ".join(tail)[-600:])
    report = Report.read(report_path)
    report.title = title
    return report


def _reap_group(pgid: int) -> None:
    """Anything the benchmark left running in its own process group is stopped."""
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):
        return
    os.killpg(pgid, signal.SIGTERM)
    time.sleep(1.0)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, signal.SIGKILL)


def _print_summary(reports) -> None:
    for name, _title, report, _secs in reports:
        if report.error:
            print(f"[{name}] ERROR: {report.error}")
        for row in report.rows:
            if row.target:
                print(row.line(name))


# -- markdown ------------------------------------------------------------------------------------------------


def _md(text: str) -> str:
    """Escape < and > outside `code` spans (markdown would take them for HTML tags)."""
    parts = str(text).split("`")
    for i in range(0, len(parts), 2):
        parts[i] = parts[i].replace("<", "&lt;").replace(">", "&gt;")
    return "`".join(parts)


def _cell(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return fmt(v)
    return _md(str(v)).replace("|", "\\|")


def _met(row: Row) -> str:
    return "—" if row.met is None else ("**MET**" if row.met else "**MISSED**")


def _value(row: Row) -> str:
    if row.value is None:
        return row.unit or "n/a"
    return f"{fmt(row.value)} {row.unit}".strip()


def render(reports, command, host, started, elapsed, quick, out: Path) -> str:
    commit = _git(["rev-parse", "--short", "HEAD"]) or "?"
    dirty = " (with uncommitted changes)" if _git(["status", "--porcelain"]) else ""
    lines = [
        "# Benchmarks",
        "",
        "Written by `bench/run.py`; do not edit by hand (`make bench` for the full run, `make bench-quick` "
        "for the few-minutes one). Every figure is measured next to its baseline in the same run on the same "
        "machine, because the machines are shared and absolute rates drift with the neighbours' load: the "
        "ratio is the result, the absolute numbers are context.",
        "",
        f"- command: `.venv/bin/{command}` ({'quick' if quick else 'full'} mode, {elapsed / 60:.1f} min)",
        f"- when: {started:%Y-%m-%d %H:%M %Z}, commit {commit}{dirty}",
        f"- machine: {host['nproc']} CPUs ({host['affinity']} usable), {host['cpu'] or 'unknown CPU'}, "
        f"Linux {host['kernel']}, Python {host['python']}; load average at start "
        f"{' / '.join(str(x) for x in host['load_avg'])} (1 / 5 / 15 min), shared with other users",
        "- network: loopback only (tcp/127.0.0.1), Zenoh shared memory off, reliable + BLOCK",
        "",
        "## Summary",
        "",
        "| benchmark | figure | value | baseline | ratio | target | met? |",
        "|---|---|---|---|---|---|---|",
    ]
    for _name, title, report, _secs in reports:
        if report.error and not report.rows:
            lines.append(f"| {title} | error | {_cell(report.error)} | | | | — |")
        for row in report.rows:
            if not row.target:
                continue
            base = (
                f"{fmt(row.baseline)} {row.unit} ({row.baseline_label})" if row.baseline is not None else ""
            )
            ratio = f"{100 * row.ratio:.1f} %" if row.ratio is not None else ""
            lines.append(
                f"| {title} | {_cell(row.figure)} | {_cell(_value(row))} | {_cell(base)} | {ratio} | "
                f"{_cell(row.target)} | {_met(row)} |"
            )
    for name, title, report, secs in reports:
        lines += ["", f"## {title}", ""]
        if report.how:
            lines += [report.how, ""]
        if report.error:
            lines += [f"**Error:** {report.error}", ""]
        if report.rows:
            lines += ["| figure | m2r | baseline | ratio | target | met? |", "|---|---|---|---|---|---|"]
            for row in report.rows:
                base = (
                    f"{fmt(row.baseline)} {row.unit} ({row.baseline_label})"
                    if row.baseline is not None
                    else "—"
                )
                ratio = f"{100 * row.ratio:.1f} %" if row.ratio is not None else "—"
                lines.append(
                    f"| {_cell(row.figure)} | {_cell(_value(row))} | {_cell(base)} | {ratio} | "
                    f"{_cell(row.target or '—')} | {_met(row)} |"
                )
            lines.append("")
        for table in report.tables:
            lines += [
                f"{table.title}:",
                "",
                "| " + " | ".join(table.columns) + " |",
                "|" + "---|" * len(table.columns),
            ]
            lines += ["| " + " | ".join(_cell(v) for v in r) + " |" for r in table.rows]
            lines.append("")
        for image in report.images:
            src = Path(image)
            if src.exists():
                dest = out.parent / "img" / src.name
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src, dest)
                lines += [f"![{name}](img/{src.name})", ""]
        if report.notes:
            missed = any(r.met is False for r in report.rows)
            lines += ["**What bounds it (measured):**" if missed else "**Notes:**", ""]
            lines += [f"- {_md(n)}" for n in report.notes]
            lines.append("")
        lines += [
            f"Alone: `.venv/bin/python -m bench.run --only {name}{' --quick' if quick else ''}` "
            f"({secs:.0f} s in this run)."
        ]
    return "\n".join(lines).rstrip() + "\n"


def _git(args: list[str]) -> str:
    try:
        return subprocess.run(
            ["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10
        ).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return ""


if __name__ == "__main__":
    main()
