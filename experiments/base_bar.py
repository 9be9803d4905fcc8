"""The next base's bar (docs/vision.md): MiniBench with its pointing category, per category and per
family, for a pretrained model folder or name. The bar: >= 0.85 overall, >= 0.75 in every category,
>= 0.85 on 'nearest' (which object is nearest the gripper), pointing within 0.05 of the true point for
>= 80% of items ('point', 'point_gripper').

The benchmark with pointing is built once (``build_minibench(pointing=True)``; its first 1,423 items
are the shipped MiniBench's, byte for byte) into ``--bench``.

Usage:
  python experiments/base_bar.py micro --out runs/bar_old_base.json           # the shipped base
  python experiments/base_bar.py runs/pretrain/micro_base_reach_long_s0/final  # a finished run
"""

from __future__ import annotations

import argparse
import json
import os
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from vlm2vla_lab.core.storage import atomic_write_json  # noqa: E402
from vlm2vla_lab.models.loader import load  # noqa: E402
from vlm2vla_lab.pretraining.minibench import answer_minibench, build_minibench, load_benchmark  # noqa: E402

BAR = {"overall": 0.85, "category": 0.75, "nearest": 0.85, "pointing": 0.80}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="a model folder or name (micro: the shipped base)")
    ap.add_argument("--bench", type=Path, default=Path("runs/minibench_pointing/test.parquet"))
    ap.add_argument("--out", type=Path, default=None, help="write the scores here (JSON)")
    args = ap.parse_args()
    if not args.bench.exists():
        build_minibench(args.bench, pointing=True, progress=True)
    bench = load_benchmark(path=args.bench)
    model, processor = load(args.model)
    scores = answer_minibench(model, processor, bench)
    families = defaultdict(list)
    for row, family in zip(scores["predictions"], bench["family"]):
        families[family].append(row["correct"])
    out = {
        "model": args.model,
        "items": len(bench),
        "overall": scores["overall"]["accuracy"],
        "categories": {k: v["accuracy"] for k, v in scores["categories"].items()},
        "families": {k: sum(v) / len(v) for k, v in families.items()},
    }
    points = families["point"] + families["point_gripper"]
    checks = {
        f"overall >= {BAR['overall']}": out["overall"] >= BAR["overall"],
        f"every category >= {BAR['category']}": min(out["categories"].values()) >= BAR["category"],
        f"nearest >= {BAR['nearest']}": out["families"].get("nearest", 0.0) >= BAR["nearest"],
        f"pointing within 0.05 >= {BAR['pointing']}": bool(points) and sum(points) / len(points) >= BAR["pointing"],
    }
    out["bar"] = checks
    print(json.dumps(out, indent=1))
    print("passes the bar" if all(checks.values()) else "misses: " + ", ".join(k for k, ok in checks.items() if not ok))
    if args.out:
        atomic_write_json(args.out, out)


if __name__ == "__main__":
    main()
