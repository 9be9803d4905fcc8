"""Mini-kitchen throughput, expert success, and the rule annotator against ground truth.

Prints, on one core (the process is pinned to CPU 0 where the OS allows it):
  1. physics steps/s (one mj_step) and env steps/s without and with rendering at 128 px,
     rendered frames/s alone, and the cost of a 30-trial x 5-task evaluation implied by them;
  2. the scripted expert's full success rate per task over --seeds seeds (goal: >= 95% each);
  3. RuleAnnotator vs the expert's ground-truth segmentation on --annotate expert trajectories of
     the training family: boundary F1 (tolerance 1 step) and per-action step-name accuracy.

Usage: python benchmarks/bench_sim.py [--seeds 50] [--annotate 200] [--image-size 128]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from vlm2vla_lab.data.annotators import RuleAnnotator, boundary_f1, name_accuracy
from vlm2vla_lab.sim import TASKS, KitchenEnv, run_expert  # noqa: E402
from vlm2vla_lab.sim.env import CONTROL_SUBSTEPS  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--annotate", type=int, default=200)
    ap.add_argument("--image-size", type=int, default=128)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import mujoco

    env = KitchenEnv("carrot_on_plate", image_size=args.image_size)
    env.reset(seed=0)
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(env.model, env.data)
    phys = n / (time.perf_counter() - t0)
    env.reset(seed=0)
    env.render()  # warm up the GL context
    t0 = time.perf_counter()
    for _ in range(500):
        env.render()
    fps = 500 / (time.perf_counter() - t0)

    def env_rate(render: bool, steps=400):
        e = KitchenEnv("carrot_on_plate", image_size=args.image_size, render=render)
        e.reset(seed=0)
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        for i in range(steps):
            a = [*rng.uniform(-0.01, 0.01, 3), float(i % 20 < 10)]
            *_, trunc, _ = e.step(a)
            if trunc:
                e.reset(seed=i)
        return steps / (time.perf_counter() - t0)

    bare, rendered = env_rate(False), env_rate(True)
    print(f"physics: {phys:,.0f} mj_step/s ({CONTROL_SUBSTEPS} per env step)")
    print(f"render only: {fps:,.0f} frames/s at {args.image_size} px")
    print(f"env steps/s: {bare:,.0f} without rendering, {rendered:,.0f} rendered at {args.image_size} px   goal >= 50")
    budget = sum(TASKS[t].max_steps for t in TASKS) * 30
    print(
        f"a 30-trial x 5-task evaluation at the full step budget ({budget:,} steps) costs {budget / rendered:.0f} s of simulation "
        f"(policy inference not included)"
    )

    print(f"\nexpert full success over {args.seeds} seeds per task (goal >= 95%):")
    for task in [*TASKS, "training"]:
        e = KitchenEnv(task, image_size=32, render=False)
        t0 = time.perf_counter()
        results = [run_expert(e, seed=s) for s in range(args.seeds)]
        ok = sum(r.metadata["success"] for r in results)
        steps = np.mean([r.num_steps for r in results])
        print(
            f"  {task:30s} {ok:3d}/{args.seeds} = {100 * ok / args.seeds:5.1f}%   {steps:5.1f} steps/episode   "
            f"{(time.perf_counter() - t0) / args.seeds * 1e3:5.0f} ms/episode (no rendering)"
        )

    e = KitchenEnv("training", image_size=32, render=False)
    ann = RuleAnnotator()
    f1, acc = [], []
    for s in range(args.annotate):
        t = run_expert(e, seed=10_000 + s)
        steps = ann.annotate(t)
        f1.append(boundary_f1([x.start for x in steps], [g[1] for g in t.metadata["segments"]]))
        acc.append(name_accuracy(steps, t.metadata["segments"]))
    print(
        f"\nRuleAnnotator vs ground truth on {args.annotate} training-family expert trajectories: "
        f"boundary F1 {np.mean(f1):.3f} (min {np.min(f1):.3f}), step-name accuracy {np.mean(acc):.3f} (min {np.min(acc):.3f})"
    )


if __name__ == "__main__":
    main()
