"""Rank vision towers end to end, before any re-pretraining (minutes a run): each candidate, built
fresh, trained with the perception probe's transformer reader on the gripper-to-carrot displacement,
over several model seeds and probe sets; the pixel CNN on the same states is the reference. Prints
every run, then the mean and spread per tower, the near-goal ratio to the CNN and the gate (<= 1.25).

Usage:
  python experiments/tower_search.py                                        # every candidate, 3 seeds x 2 probe sets
  python experiments/tower_search.py --candidates "stem 32-64-128, 2 layers" --model-seeds 0
  python experiments/tower_search.py --custom --stem-channels 32 64 128 --vision-layers 2 --lr 3e-4
  python experiments/tower_search.py --custom --patch-size 4 --position-init sincos2d --epochs 6

Rows go to ``--out`` as they are measured (an interrupted search resumes). Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from vlm2vla_lab.pretraining.tower_search import (  # noqa: E402
    CANDIDATES,
    PROBE_SEEDS,
    TowerCandidate,
    per_probe_set,
    search_summary,
    tower_search,
)


def custom_candidate(args) -> TowerCandidate:
    micro = {"vision_layers": args.vision_layers, "vision_hidden_size": args.vision_hidden}
    if args.stem_channels:
        micro["stem_channels"] = tuple(args.stem_channels)
        micro["patch_size"] = 2 ** len(args.stem_channels)
    else:
        micro["patch_size"] = args.patch_size
    if args.tokens:
        micro["mm_tokens_per_image"] = args.tokens
    stem = "stem " + "-".join(map(str, args.stem_channels)) if args.stem_channels else f"patchify {args.patch_size} px"
    name = (
        f"{stem}, width {args.vision_hidden}, {args.vision_layers} layers, {args.tokens or 16} tokens, "
        f"{args.position_init}, {args.schedule} lr {args.lr:g}, {args.epochs} epochs"
    )
    return TowerCandidate(name, micro, args.position_init, args.lr, args.epochs, args.schedule)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--candidates", nargs="+", default=list(CANDIDATES), help=f"names from {list(CANDIDATES)}")
    ap.add_argument("--custom", action="store_true", help="rank only the tower the flags below describe")
    ap.add_argument("--stem-channels", nargs="*", type=int, default=[], help="a convolutional stem (empty: patchify)")
    ap.add_argument("--patch-size", type=int, default=8)
    ap.add_argument("--vision-hidden", type=int, default=128, help="the tower's width (its MLP is twice as wide)")
    ap.add_argument("--vision-layers", type=int, default=3)
    ap.add_argument("--tokens", type=int, default=0, help="image tokens (0: the micro's 16)")
    ap.add_argument("--position-init", choices=("random", "sincos2d"), default="sincos2d")
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--schedule", choices=("constant", "cosine"), default="constant")
    ap.add_argument("--episodes", type=int, default=1500, help="probe episodes per probe set")
    ap.add_argument("--probe-seeds", nargs="+", type=int, default=list(PROBE_SEEDS))
    ap.add_argument(
        "--approach", type=float, default=0.5, help="share of episodes that end near the carrot (0: a plain walk)"
    )
    ap.add_argument("--model-seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--rendering", default="classic", help="a name in sim.scene.RENDERINGS")
    ap.add_argument("--cnn-epochs", type=int, default=15, help="the pixel CNN reference (0: none)")
    ap.add_argument("--cnn-seeds", nargs="+", type=int, default=None, help="its model seeds (default: --model-seeds)")
    ap.add_argument("--out", default="runs/tower_search.csv")
    args = ap.parse_args()

    candidates = [custom_candidate(args)] if args.custom else [CANDIDATES[n] for n in args.candidates]
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    table = tower_search(
        candidates,
        args.probe_seeds,
        args.model_seeds,
        args.episodes,
        args.image_size,
        args.rendering,
        args.cnn_epochs,
        out=args.out,
        cnn_seeds=args.cnn_seeds,
        approach=args.approach,
    )
    keep = {c.name for c in candidates} | {"pixel CNN"}
    table = table[
        table["tower"].isin(keep)
        & table["probe_seed"].isin(args.probe_seeds)
        & (table["episodes"] == args.episodes)
        & (table["image_size"] == args.image_size)
        & (table["rendering"] == args.rendering)
        & (table["approach"] == args.approach)
    ]
    fmt = {"float_format": lambda v: f"{v:.2f}"}
    print(table.drop(columns=["settings"]).to_string(index=False, **fmt))
    print()
    print(search_summary(table).to_string(index=False, **fmt))
    print()
    print(per_probe_set(table).to_string(**fmt))


if __name__ == "__main__":
    main()
