"""When does a policy's fine-tuning wear away MiniBench's `text` category? Its 40 items, per family,
scored at the run's trainer checkpoints (the base at step 0).

A sharp fall in the first steps points at the start of training (new embedding rows, a high loss);
a steady fall points at the rows themselves, seen again and again. The run's base is loaded as its
config names it, so for a run on a continued base set ``VLM2VLA_MICRO`` to that base first.

Usage (a minute or two here):
  VLM2VLA_MICRO=runs/cov/cont_web_s0/final python experiments/text_retention_curve.py runs/cov/web/policy
  python experiments/text_retention_curve.py runs/cov/web/policy --steps 0 100 1000 2830
"""

from __future__ import annotations

import argparse
import collections
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a LoRA fine-tuning run folder (with trainer/checkpoint-*)")
    ap.add_argument(
        "--steps",
        type=int,
        nargs="+",
        default=(0, 50, 100, 200, 400, 700, 1000, 1500, 2000, 2500),
        help="checkpoint steps to score (0: the base; the run's last checkpoint is always added)",
    )
    args = ap.parse_args()

    from vlm2vla_lab.evaluation.vqa import evaluate_vqa
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.pretraining.minibench import load_benchmark
    from vlm2vla_lab.training.runs import checkpoints, load_checkpoint

    bench = load_benchmark()
    items = bench.select([i for i, c in enumerate(bench["category"]) if c == "text"])
    found = dict(checkpoints(args.run))
    if not found:
        raise SystemExit(f"{args.run} has no trainer checkpoints")
    steps = sorted({s for s in args.steps if s == 0 or s in found} | {max(found)})
    missing = sorted(set(args.steps) - set(steps) - {0})
    if missing:
        print(f"no checkpoint at steps {missing}; skipped")
    print("step  text  " + "  ".join(sorted(set(items["family"]))))
    for step in steps:
        model, proc = load("micro") if step == 0 else load_checkpoint(args.run, found[step], merge=True)
        res = evaluate_vqa(model, proc, items, progress=False)
        right, n = collections.Counter(), collections.Counter()
        for pred, fam in zip(res["predictions"], items["family"]):
            right[fam] += pred["correct"]
            n[fam] += 1
        print(
            f"{step:5d} {res['overall']['accuracy']:.3f} " + "  ".join(f"{right[f]}/{n[f]}" for f in sorted(n)),
            flush=True,
        )


if __name__ == "__main__":
    main()
