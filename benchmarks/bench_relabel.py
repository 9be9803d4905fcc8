"""Throughput of the relabeling pipeline on synthetic trajectories.

Measures, on one core (the process is pinned to CPU 0 where the OS allows it):
  1. RuleAnnotator + merge + SFT building (all five example kinds, TRL rows with PIL images),
     the in-memory pipeline from a Trajectory to its training rows: trajectories/s;
  2. the pure-Python merge alone over every annotated step of the same trajectories;
  3. relabel() to disk (parquet shards) for the same trajectories, for reference.

Usage: python benchmarks/bench_relabel.py [--n 1000] [--image-size 64] [--seed 0]
Goal: at least 500 trajectories/s for (1).
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time

from vlm2vla_lab.core.actions import merge_chunk
from vlm2vla_lab.data.annotators import RuleAnnotator
from vlm2vla_lab.data.relabel import annotate_trajectory, relabel
from vlm2vla_lab.data.sft import build_examples
from vlm2vla_lab.data.synthetic import SyntheticConfig, synthetic_trajectories


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="best of this many timed runs")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()

    t0 = time.perf_counter()
    trajs = synthetic_trajectories(args.n, seed=args.seed, cfg=SyntheticConfig(image_size=args.image_size))
    gen_s = time.perf_counter() - t0
    n_actions = sum(t.num_steps for t in trajs)
    print(
        f"{args.n} synthetic trajectories, {n_actions} actions ({n_actions / args.n:.1f} per trajectory), "
        f"{args.image_size} px frames, generated in {gen_s:.1f} s; timing on {cores} core(s)"
    )

    ann = RuleAnnotator()
    best, rows_count, steps = float("inf"), 0, []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        annotated = [annotate_trajectory(t, ann) for t in trajs]
        rows = build_examples(annotated)
        best = min(best, time.perf_counter() - t0)
        rows_count = len(rows)
        steps = [s.actions for a in annotated for s in a.steps]
    print(
        f"RuleAnnotator + merge + SFT building : {args.n / best:8.0f} trajectories/s "
        f"({best * 1e3 / args.n:.2f} ms each; {rows_count} SFT rows, {rows_count / best:.0f} rows/s)  goal >= 500/s"
    )

    best_m = float("inf")
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        merged = sum(len(merge_chunk(s)) for s in steps)
        best_m = min(best_m, time.perf_counter() - t0)
    print(
        f"merge_chunk alone (pure Python)       : {args.n / best_m:8.0f} trajectories/s "
        f"({len(steps) / best_m:.0f} steps/s, {n_actions / best_m:.0f} raw actions/s; {n_actions} -> {merged} actions)"
    )

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        report = relabel(trajs, ann, tmp, shard_size=256, progress=False)
        disk_s = time.perf_counter() - t0
        size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(tmp) for f in fs)
    print(
        f"relabel() to parquet shards           : {report.written / disk_s:8.0f} trajectories/s ({size / 2**20:.1f} MiB on disk)"
    )
    print(
        f"peak resident memory                  : {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB"
    )


if __name__ == "__main__":
    main()
