"""4. Training input pipeline: the `cpu` profile's training step fed from the shard cache vs from memory.

Shards: episodes committed by the real ingest (the transport benchmark's, or made here the same way:
synthetic stations replaying the recorded master episode). The dataset path is trainer.dataset:
build_corpus decodes every shard once into its cache (M2R_HOME/cache/*.safetensors), a second build reads
the cache, and the training loop (trainer.loop.train) draws batches from the StepDataset through its
DataLoader (one gather per tensor per batch: StepDataset.__getitems__; uint8 → float of the images the
network reads: trainer.batch.to_model). The baseline is
the same loop, the same network and initial weights and the same samples, fed from batches already
collated as float tensors in memory.
Data wait = the time the DataLoader alone takes to produce the epoch's batches, over the epoch's time.
Rates are per CPU-second of the training thread (torch at 1 intra-op thread, no loader workers: all the
work is on that thread), so the neighbours' load does not skew the pair; wall-clock rates are shown too.
The two paths alternate every quarter of an epoch, each first in turn; a ratio is the median of the
pairs' ratios (a pair: one epoch on each path).
"""

from __future__ import annotations

import shutil
import statistics
import time
from pathlib import Path

from bench.common import Report, Row, Table, bench_args, finish, paired_row, ratio_row, short_func
from bench.template import ensure

SUBTASKS = ("GraspBottle", "GraspCap", "Rotate")
SLICES = 4  # parts of an epoch, the paths alternating part by part


def corpus_home(work: Path, template: Path) -> Path:
    """A home with committed episodes: the transport benchmark's if it ran in this work dir, else new."""
    for name in ("home-m2r0", "home-train"):
        if (work / name / "catalog.sqlite").exists():
            return work / name
    from bench.fleet import run_ingest

    r = run_ingest(work, template, 4, 2, mode="burst", tag="train")
    return Path(r["home"])


def main() -> None:
    args = bench_args(__doc__.splitlines()[0])
    report = Report("train_input", "Training input pipeline (cpu profile)")
    report.how = (
        "trainer.loop.train on one network of the `cpu` profile, one epoch over the same samples: fed by "
        "the trainer.dataset StepDataset built from the shard cache (DataLoader, one gather per batch, "
        "uint8→float of the images the network reads) vs fed by the same batches pre-collated in memory; "
        "same initial weights, alternated."
    )
    import torch
    from torch.utils.data import DataLoader
    from torch.utils.data._utils.collate import default_collate

    from trainer import batch as K
    from trainer.dataset.build import build_corpus
    from trainer.loop import LoopConfig, collate, train
    from trainer.policy_spec import subtask_spec
    from trainer.profiles import get_profile

    # One intra-op thread: the cpu profile's rates are one-thread rates, and on a shared, loaded 2-core
    # machine OpenMP threads that spin-wait for a busy core make two-thread timings erratic (measured: 10-50×
    # swings between paired runs).
    torch.set_num_threads(1)
    profile = get_profile("cpu")
    home = corpus_home(args.work, ensure(args.template, args.work))
    shutil.rmtree(home / "cache", ignore_errors=True)  # the first build decodes every shard
    t0 = time.perf_counter()
    build_corpus(home, profile, SUBTASKS, use_cache=True)  # decodes the shards, writes the cache
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    corpus = build_corpus(home, profile, SUBTASKS, use_cache=True)  # from the cache
    t_cached = time.perf_counter() - t0
    n_eps = len(corpus.episodes)
    report.add(Row("corpus build from shards (decode + cache write)", t_build, f"s for {n_eps} episodes"))
    report.add(
        ratio_row(
            "corpus build from the cache",
            n_eps / t_cached,
            n_eps / t_build,
            "episodes/s",
            "from shards",
            None,
        )
    )
    samples = 1536 if args.quick else 4096
    reps = 2 if args.quick else 6
    rows, summary = [], []
    cases = [("GraspBottle", "gaze"), ("GraspBottle", "global"), ("Rotate", "force")]
    if args.quick:
        cases = cases[:2]
    for subtask, role in cases:
        ds = corpus.train[subtask]
        n = samples
        # the steps repeated up to n; a Subset hands the loader's batches to StepDataset.__getitems__
        data = torch.utils.data.Subset(ds, [i % len(ds) for i in range(n)])
        g = torch.Generator().manual_seed(0)
        order = torch.randperm(n, generator=g).tolist()
        batches = [  # float images already, as trainer.batch.to_model makes them
            K.to_model(default_collate([data[j] for j in order[i : i + profile.batch_size]]), "cpu")
            for i in range(0, n, profile.batch_size)
        ]
        spec = subtask_spec(subtask)
        cfg = LoopConfig(
            epochs=1,
            lr=profile.lr,
            weight_decay=profile.weight_decay,
            batch_size=profile.batch_size,
            progress=False,
            name=f"{subtask}.{role}",
        )
        torch.manual_seed(0)
        init = {k: v.clone() for k, v in spec.build(profile)[role].state_dict().items()}

        def fresh(spec=spec, role=role, init=init):
            net = spec.build(profile)[role]
            net.load_state_dict(init)
            return net

        cache_sps, mem_sps, data_s, wall = [], [], [], {"cache": [], "memory": []}
        train(fresh(), batches[:4], None, cfg)  # warm-up: the first call pays one-time kernel set-up
        # Each epoch in SLICES parts, the two paths alternating part by part (each first in turn), so
        # both sides of a pair run within a second of each other: the shared machine's speed shifts by
        # more than the difference measured over a whole epoch's few seconds (one run: 89-97 % for the
        # same code with whole epochs back to back).
        per_slice = len(batches) // SLICES * profile.batch_size
        for rep in range(reps):
            cpu, seen = {"cache": 0.0, "memory": 0.0}, {"cache": 0.0, "memory": 0.0}
            nets = {"cache": fresh(), "memory": fresh()}
            for k in range(SLICES):
                lo = k * per_slice
                hi = n if k == SLICES - 1 else lo + per_slice
                feeds = {
                    "cache": torch.utils.data.Subset(data, order[lo:hi]),  # the same samples as:
                    "memory": batches[lo // profile.batch_size : -(-hi // profile.batch_size)],
                }
                for path in ("cache", "memory") if (rep + k) % 2 == 0 else ("memory", "cache"):
                    t0, w0 = time.thread_time(), time.perf_counter()
                    train(nets[path], feeds[path], None, cfg)
                    cpu[path] += time.thread_time() - t0
                    seen[path] += time.perf_counter() - w0
            cache_sps.append(n / cpu["cache"])
            mem_sps.append(n / cpu["memory"])
            for path in wall:
                wall[path].append(n / seen[path])
            t0 = time.thread_time()
            for _batch in DataLoader(data, batch_size=profile.batch_size, shuffle=True, collate_fn=collate):
                pass
            data_s.append(time.thread_time() - t0)
        med = lambda x: sorted(x)[len(x) // 2]  # noqa: E731
        c, m, d = med(cache_sps), med(mem_sps), med(data_s)
        wait = d / (n / c)
        name = f"{subtask}.{role} ({spec.kind(role)})"
        # The median of the pairs' ratios: each pair ran back to back, and the shared machine's speed
        # drifts by half over the minutes the repeats take.
        ratio = paired_row(
            f"{name} samples/s from the cache", cache_sps, mem_sps, "samples/CPU-s", "in-memory tensors", 0.90
        )
        report.add(ratio)
        report.add(Row(f"{name} data wait", 100 * wait, "% of step time", target="< 10 %", met=wait < 0.10))
        wc, wm = med(wall["cache"]), med(wall["memory"])
        ratio_wall = statistics.median(a / b for a, b in zip(wall["cache"], wall["memory"], strict=True))
        rows.append(
            [name, n, c, m, ratio.ratio, wc, wm, ratio_wall, 1e3 * d / (n / profile.batch_size), 100 * wait]
        )
        summary.append((name, ratio.ratio, wait))
    report.tables.append(
        Table(
            f"One epoch per run, batch {profile.batch_size}, torch threads {torch.get_num_threads()}, "
            f"{n_eps} episodes (the same recorded episode under different ids)",
            [
                "network",
                "samples",
                "cache samples/CPU-s",
                "memory samples/CPU-s",
                "ratio (median of the pairs)",
                "cache samples/s (wall)",
                "memory samples/s (wall)",
                "ratio (wall, median of the pairs)",
                "data CPU ms/batch",
                "data wait %",
            ],
            rows,
        )
    )
    for name, r, wait in summary:
        if r < 0.90 or wait >= 0.10:
            report.note(
                f"{name}: producing a batch from the StepDataset (one gather per tensor) "
                f"takes {100 * wait:.0f} % of the step; the network's forward/backward is the rest."
            )
    for name, r, wait in summary:
        if r < 0.90 and (1 - r) > wait:
            report.note(
                f"{name}: the ratio's shortfall ({100 * (1 - r):.0f} %) exceeds the loader's own time "
                f"({100 * wait:.0f} %): the rest is what fresh per-step batches cost the step itself (new "
                "allocations, cold caches), measured as the difference between the two."
            )
    if any(r < 0.90 or wait >= 0.10 for _, r, wait in summary):
        report.note(
            "DataLoader pass over the StepDataset, cProfile own time: " + _loader_profile(data, profile)
        )
    finish(report, args)


def _loader_profile(data, profile) -> str:
    import cProfile
    import pstats

    from torch.utils.data import DataLoader

    from trainer.loop import collate

    prof = cProfile.Profile()
    prof.enable()
    for _batch in DataLoader(data, batch_size=profile.batch_size, shuffle=True, collate_fn=collate):
        pass
    prof.disable()
    st = pstats.Stats(prof)
    total = st.total_tt
    rows = sorted(((tt, f) for f, (_cc, _nc, tt, _ct, _c) in st.stats.items()), reverse=True)[:5]
    return ", ".join(f"{short_func(f[0], f[2])} {100 * tt / total:.0f} %" for tt, f in rows) + "."


if __name__ == "__main__":
    main()
