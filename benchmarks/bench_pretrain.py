"""Pretraining throughput: pretrain()'s loop vs a bare forward/backward/step loop, memory, MFU.

In one process, on the same batches (the same seeded indices):
  1. the bare loop: forward, backward, AdamW step on pre-built batches;
  2. pretrain()'s loop (batch building, clipping, schedule, logging, checkpoint), timed by wall clock;
then the overhead of (2) over (1) (goal: at most 15%), peak resident memory, this CPU's measured
fp32 matmul GFLOP/s and the model FLOPs utilisation (6 x parameters x tokens per second).

Usage: python benchmarks/bench_pretrain.py [--steps 60] [--batch-size 32] [--threads 2]
Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import tempfile
import time

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from vlm2vla_lab.models.loader import load  # noqa: E402
from vlm2vla_lab.models.world import corpus_items  # noqa: E402
from vlm2vla_lab.pretraining.pretrain import PRESETS, QADataset, pretrain  # noqa: E402


def matmul_gflops(n=1024, reps=20):
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    t0 = time.perf_counter()
    for _ in range(reps):
        torch.mm(a, b)
    return 2 * n**3 * reps / (time.perf_counter() - t0) / 1e9


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--scenes", type=int, default=300)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = dataclasses.replace(
        PRESETS["teach"],
        name="bench",
        n_scenes=args.scenes,
        steps=args.steps,
        batch_size=args.batch_size,
        eval_every=10**9,
        checkpoint_every=10**9,
        log_every=args.steps,
        warmup_steps=5,
        threads=args.threads,
        vision_steps=0,
        phases=(),
        family_weights={},
    )  # the language stage's loop (stage 1 is timed below)

    model, processor = load("micro-untrained")
    items = corpus_items(cfg.n_scenes, seed=0, image_size=model.config.vision_config.image_size)
    data = QADataset(items, processor)
    rng = np.random.default_rng(0)
    batches = [data.batch(rng.integers(len(data), size=cfg.batch_size)) for _ in range(args.steps)]
    tokens = sum(int(b["attention_mask"].sum()) for b in batches)
    params = sum(p.numel() for p in model.parameters())

    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    model.train()
    model(**batches[0]).loss.backward()  # warm-up
    opt.zero_grad()
    t0 = time.perf_counter()
    for b in batches:
        loss = model(**b).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    bare = tokens / (time.perf_counter() - t0)

    with tempfile.TemporaryDirectory() as tmp:
        model, processor = load("micro-untrained")
        # pretrain() evaluates once at step 0 and saves at the end; time only its training steps
        import vlm2vla_lab.pretraining.pretrain as pt

        real_eval = pt.eval_subset
        pt.eval_subset = lambda n: real_eval(7)
        t0 = time.perf_counter()
        run = pretrain(cfg, seed=0, out_dir=tmp, model=model, processor=processor, progress=False)
        wall = time.perf_counter() - t0
        pt.eval_subset = real_eval
        train, _ = pt.read_metrics(run)
        loop = float(train.tokens_per_s.iloc[-1])
    # stage 1 (vision tower + projector on dense targets): images per second
    from vlm2vla_lab.models.world import render_scenes
    from vlm2vla_lab.pretraining.pretrain import VisionTargets, pretrain_vision

    model, _ = load("micro-untrained")
    vt = VisionTargets(render_scenes(range(200), model.config.vision_config.image_size, labels=True), 4)
    pretrain_vision(model, vt, 3, batch_size=64, progress=False)  # warm-up
    t0 = time.perf_counter()
    pretrain_vision(model, vt, args.steps, batch_size=64, progress=False)
    vision_ips = args.steps * 64 / (time.perf_counter() - t0)
    gflops = matmul_gflops()
    print(
        f"micro: {params / 1e6:.2f} M parameters; {args.steps} steps of {cfg.batch_size} examples, {tokens / args.steps:.0f} tokens per step; "
        f"{args.threads} thread(s)"
    )
    print(f"bare forward/backward/step loop : {bare:8.0f} tokens/s")
    print(
        f"pretrain() training loop        : {loop:8.0f} tokens/s   overhead {100 * (1 - loop / bare):5.1f}%   goal <= 15%"
    )
    print(f"(pretrain() call end to end, with data building, one 7-item evaluation and saving: {wall:.1f} s)")
    print(f"stage 1 (vision, batch 64)      : {vision_ips:8.0f} images/s")
    print(f"peak resident memory            : {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    achieved = 6 * params * bare / 1e9
    print(
        f"fp32 matmul (1024^3)            : {gflops:8.1f} GFLOP/s;  model FLOPs 6*N*tokens/s = {achieved:.2f} GFLOP/s -> MFU {100 * achieved / gflops:.1f}%"
    )


if __name__ == "__main__":
    main()
