"""Gate before the long re-pretraining: after stage 1 alone (the tower and projector on their dense
and position targets), can the transformer reader find the carrot from the frozen image tokens near
the goal? Runs stage 1 of each pretraining preset over the seeds (once; kept in runs/stage1/), reads
the frozen tokens on the probe set, and prints one row per (tower, seed) beside the shipped base's
tokens. Passes: near-goal error <= 2.0 cm and >= 80% of near-goal states within 3.0 cm.

Usage:
  python experiments/stage1_gate.py                       # the 'pool' preset, seeds 0 and 1
  python experiments/stage1_gate.py --presets stem --seeds 0 --vision-steps 1500
  python experiments/stage1_gate.py --presets pool --seeds 0 --micro stem_init=pytorch   # a tower setting changed
  python experiments/stage1_gate.py --presets reach --fit-episodes 4500   # the reader fitted on more states
Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import ast
import os
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from vlm2vla_lab.models.micro import MicroConfig  # noqa: E402
from vlm2vla_lab.pretraining.pretrain import pretrain_config  # noqa: E402
from vlm2vla_lab.pretraining.tower_search import PROBE_SEEDS, stage1_gate, stage1_head_reader, stage1_heads  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["pool"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--probe-seeds", nargs="+", type=int, default=[PROBE_SEEDS[0]])
    ap.add_argument("--vision-steps", type=int, default=0, help="override the presets' stage-1 steps (0: keep)")
    ap.add_argument("--vision-scenes", type=int, default=0, help="override the presets' stage-1 scenes (0: keep)")
    ap.add_argument("--episodes", type=int, default=1500)
    ap.add_argument("--reader-epochs", type=int, default=30)
    ap.add_argument(
        "--fit-episodes",
        type=int,
        default=0,
        help="also fit the reader on this many more episodes (seeds 300,000+), scored on the same held-out states",
    )
    ap.add_argument(
        "--approach", type=float, default=0.5, help="share of episodes that end near the carrot (0: a plain walk)"
    )
    ap.add_argument(
        "--micro",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="MicroConfig settings over the presets' (e.g. stem_init=pytorch); the run's name says them",
    )
    ap.add_argument(
        "--head-reader",
        action="store_true",
        help="read the offset with stage 1's own position head instead of a reader fitted on the probe "
        "(a diagnostic: do the tokens hold it?); rows go to --out",
    )
    ap.add_argument(
        "--no-shipped", action="store_true", help="leave out the shipped base's row (e.g. when it is measured already)"
    )
    ap.add_argument("--out", default="runs/stage1_gate.csv")
    ap.add_argument(
        "--heads-out", default="runs/stage1_heads.csv", help="stage 1's position-head errors per run and step (CSV)"
    )
    args = ap.parse_args()
    overrides = {}
    for item in args.micro:
        key, sep, value = item.partition("=")
        if not sep or key not in MicroConfig.__dataclass_fields__:
            ap.error(f"--micro {item!r}: write KEY=VALUE with KEY a MicroConfig field")
        try:
            overrides[key] = ast.literal_eval(value)  # numbers and tuples as such, names as text
        except (ValueError, SyntaxError):
            overrides[key] = value
    configs = []
    for name in args.presets:
        cfg = pretrain_config(name)
        if overrides:
            suffix = "_".join(f"{k}-{v}" for k, v in overrides.items())
            cfg = replace(cfg, name=f"{cfg.name}_{suffix}", micro={**cfg.micro, **overrides})
        if args.vision_steps or args.vision_scenes:
            cfg = replace(
                cfg,
                name=f"{cfg.name}_v{args.vision_steps or cfg.vision_steps}x{args.vision_scenes or cfg.vision_scenes}",
                vision_steps=args.vision_steps or cfg.vision_steps,
                vision_scenes=args.vision_scenes or cfg.vision_scenes,
            )
        configs.append(cfg)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    if args.head_reader:
        table = stage1_head_reader(
            configs, args.seeds, args.probe_seeds, args.episodes, approach=args.approach, out=args.out
        )
        print(table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
        return
    table = stage1_gate(
        configs,
        args.seeds,
        args.probe_seeds,
        args.episodes,
        args.reader_epochs,
        approach=args.approach,
        out=args.out,
        fit_episodes=args.fit_episodes,
        include_shipped=not args.no_shipped,
    )
    print(table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    heads = stage1_heads()
    if len(heads):
        heads.to_csv(args.heads_out, index=False)
        print(f"\nstage 1's position head (held-out scenes), per run and step -> {args.heads_out}")
        print(
            heads[["run", "step", "carrot_cm", "gripper_cm"]].to_string(index=False, float_format=lambda v: f"{v:.2f}")
        )
    print()
    print(
        table.groupby("tower")[["error_cm", "near_error_cm", "near_within_capture", "passes"]]
        .agg(["mean", "std"])
        .to_string(float_format=lambda v: f"{v:.2f}")
    )


if __name__ == "__main__":
    main()
