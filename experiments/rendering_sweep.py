"""The image's headroom under each rendering (minutes per option): the pixel CNN on the same probe
states rendered with today's frames, with shadows, at 96 and 128 px and with a camera framing where
the counter fills the frame. Prints the error overall and near the goal (true offset < 6 cm), and the
share of near-goal states within the carrot's 3.0 cm capture radius, per option (mean and spread over
model seeds), best near-goal error first.

Usage:
  python experiments/rendering_sweep.py                      # every option, 1,500 episodes, seeds 7000+
  python experiments/rendering_sweep.py --seed 200000 --model-seeds 0 1
  python experiments/rendering_sweep.py --options classic:64 shadows:64

Rows are appended to ``--out`` as they are measured (an interrupted sweep resumes where it stopped).
Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from vlm2vla_lab.pretraining.vision_probe import SWEEP_OPTIONS, VISION_PROBE_SEED, rendering_sweep, sweep_summary  # noqa: E402


def option(text: str) -> tuple[str, int]:
    name, _, size = text.partition(":")
    return name, int(size or 64)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--options", nargs="+", type=option, default=list(SWEEP_OPTIONS), help="RENDERING:SIZE pairs")
    ap.add_argument("--episodes", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=VISION_PROBE_SEED, help="first episode seed of the probe states")
    ap.add_argument("--cnn-epochs", type=int, default=15)
    ap.add_argument(
        "--approach", type=float, default=0.5, help="share of episodes that end near the carrot (0: a plain walk)"
    )
    ap.add_argument("--model-seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--out", default=None, help="the rows (CSV); default runs/rendering_sweep_<seed>.csv")
    args = ap.parse_args()
    args.out = args.out or f"runs/rendering_sweep_{args.seed}.csv"
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    table = rendering_sweep(
        args.options,
        args.episodes,
        args.seed,
        cnn_epochs=args.cnn_epochs,
        model_seeds=args.model_seeds,
        out=args.out,
        approach=args.approach,
    )
    table = table[(table["episodes"] == args.episodes) & (table["approach"].fillna(0.0) == args.approach)]
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print()
    print(sweep_summary(table).to_string(index=False, float_format=lambda v: f"{v:.2f}"))


if __name__ == "__main__":
    main()
