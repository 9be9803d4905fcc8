"""Policy inference: cycle latency with and without prefix-cache reuse and constrained decoding, and
``run_suite`` throughput with 1 and 2 workers.

- Cycle latency (one motion plan + one action chunk, App. C.6's cycle), median over ``--cycles``
  cycles on kitchen frames, for (a) the model given (default: the notebook-03 LoRA run if it exists,
  else the ``micro`` base), with 16 image tokens, and (b) a randomly initialised micro VLM with 256
  image tokens, Gemma-3's count, where the image prefix dominates the prompt. Each with
  ``reuse_prefix`` on and off, greedy, the same prompts.
- Format retries per cycle, unconstrained and constrained, with the paper's sampling.
- ``run_suite`` episodes/s of the hierarchical policy (constrained, oracle verifier) on
  ``pick_up_carrot`` with 1 and 2 worker processes.

Run: ``python benchmarks/bench_policy.py [--run runs/finetune/...] [--cycles 12] [--episodes 12]``.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import numpy as np
import torch


def _frames(n, image_size=64):
    from vlm2vla_lab.sim.env import KitchenEnv

    env = KitchenEnv("training", image_size=image_size)
    out = []
    for s in range(n):
        obs, _ = env.reset(seed=10_000 + s)
        out.append(obs["image"])
    env.close()
    return out


def _latency(policy, frames, subtask="Move to the Carrot"):
    times, retries = [], []
    for i, f in enumerate(frames):
        c = policy.cycle(f, subtask, seed=i)
        times.append(c.cycle_s)
        retries.append(c.retries)
    return float(np.median(times)), float(np.mean(retries)), float(np.mean([r > 0 for r in retries]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", default="runs/finetune/micro_lora_language_teach_s0")
    ap.add_argument("--cycles", type=int, default=12)
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from vlm2vla_lab.evaluation.closed_loop import make_policy, run_suite
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.models.micro import MicroConfig, build_micro
    from vlm2vla_lab.policy.generation import GREEDY, PAPER_SAMPLING
    from vlm2vla_lab.policy.policies import HierarchicalPolicy
    from vlm2vla_lab.policy.verifiers import OracleVerifier
    from vlm2vla_lab.training.runs import load_run

    if (Path(a.run) / "DONE").exists():
        model, processor, codec = load_run(a.run)
        label = a.run
    else:
        model, processor = load("micro")
        label = "micro base (no fine-tuning run found)"
    frames = _frames(a.cycles)
    print(f"model: {label}; {a.cycles} cycles per setting; {a.threads} threads")
    _, base_proc = load("micro-untrained")
    big, big_proc = build_micro(
        base_proc.tokenizer, MicroConfig(image_size=64, patch_size=4, mm_tokens_per_image=256), seed=0
    )
    big.eval()
    cap = {"motion": 48, "actions": 64}
    short = {"motion": 8, "actions": 8}  # the prefix dominates: long prompt, short answers
    settings = {
        "16 image tokens, 48 + 64 new tokens": (model, processor, cap),
        "256 image tokens, 48 + 64 new tokens": (big, big_proc, cap),
        "256 image tokens, 8 + 8 new tokens": (big, big_proc, short),
    }
    for tag, (m, p, c) in settings.items():
        res = {}
        for reuse in (False, True):
            pol = HierarchicalPolicy(m, p, sampling=GREEDY, reuse_prefix=reuse, max_new_tokens=c)
            pol.cycle(frames[0], "Move to the Carrot", seed=0)  # warm-up
            res[reuse] = _latency(pol, frames)[0]
        print(
            f"cycle latency, {tag}: no reuse {res[False]:.3f} s, prefix reuse {res[True]:.3f} s ({res[False] / res[True]:.2f}x)"
        )
    for constrained in (False, True):
        pol = HierarchicalPolicy(model, processor, sampling=PAPER_SAMPLING, constrained=constrained, max_retries=2)
        med, mean_retries, share = _latency(pol, frames)
        print(
            f"{'constrained' if constrained else 'unconstrained'}: median cycle {med:.3f} s, {mean_retries:.2f} format retries per cycle, "
            f"{share:.0%} of cycles retried"
        )
    if (Path(a.run) / "DONE").exists():
        spec = functools.partial(
            make_policy, "hierarchical", run=a.run, constrained=True, verifier=OracleVerifier(), max_new_tokens=cap
        )
        for workers in (1, 2):
            t0 = time.perf_counter()
            run_suite(
                {"VLM2VLA": spec},
                ["pick_up_carrot"],
                trials=a.episodes,
                seed=500 + 10 * workers,
                workers=workers,
                progress=False,
            )
            dt = time.perf_counter() - t0
            print(
                f"run_suite, {workers} worker(s): {a.episodes} episodes in {dt:.1f} s = {a.episodes / dt:.3f} episodes/s "
                "(with the workers' start-up: loading torch and the model)"
            )


if __name__ == "__main__":
    main()
