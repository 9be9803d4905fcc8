"""The end-to-end test of a fresh vision tower, before any re-pretraining (minutes, not hours).

Builds a fresh micro VLM with the tower settings given, starts its patch positions as asked, and
trains a copy of its tower and projector, with the perception probe's transformer reader, on the
displacement from the gripper to the carrot (``vision_probe.tower_predict``). It prints the held-out
error in cm beside the mean predictor's. A tower that cannot get close to the small CNN here
(1.5-1.9 cm at 64 px) will not carry positions after stage 1 either: this is the architecture's ceiling.

Usage:
  python benchmarks/tower_search.py --patch-size 4 --position-init sincos2d --epochs 6
  python benchmarks/tower_search.py --patch-size 8 --position-init random --cnn-epochs 20

States: ``random_walk_states(--episodes, seed=--seed)`` (the training task's scenes with a carrot); the
last 13% of the episodes are held out, as in the docs' table. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from vlm2vla_lab.models.loader import load
from vlm2vla_lab.models.micro import MicroConfig, build_micro
from vlm2vla_lab.models.pretrain import init_vision_positions  # noqa: E402
from vlm2vla_lab.models.vision_probe import QUANTITIES, cnn_predict, random_walk_states, tower_predict  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patch-size", type=int, default=4)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--vision-hidden", type=int, default=128, help="the tower's width (its MLP is twice as wide)")
    ap.add_argument("--vision-layers", type=int, default=3)
    ap.add_argument("--position-init", choices=("random", "sincos2d"), default="sincos2d")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument(
        "--schedule",
        choices=("constant", "cosine"),
        default="constant",
        help="the learning rate over the steps: constant, or warm-up then cosine decay to zero",
    )
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=200_000, help="first episode seed of the states")
    ap.add_argument(
        "--model-seed", type=int, default=0, help="seed of the fresh tower's initialisation and of its training order"
    )
    ap.add_argument("--cnn-epochs", type=int, default=0, help="also train the pixel CNN for this many epochs (0: no)")
    args = ap.parse_args()

    t0 = time.perf_counter()
    states = random_walk_states(args.episodes, seed=args.seed, image_size=args.image_size)
    y = states.quantity(QUANTITIES[0])
    test = states.episode >= int(args.episodes * 0.867)
    print(
        f"{len(states)} states ({test.sum()} held out) in {time.perf_counter() - t0:.0f} s; "
        f"mean predictor {np.linalg.norm(y[test] - y[~test].mean(0), axis=1).mean():.2f} cm",
        flush=True,
    )

    _, proc = load("micro-untrained")
    cfg = MicroConfig(
        patch_size=args.patch_size,
        image_size=args.image_size,
        vision_hidden_size=args.vision_hidden,
        vision_intermediate_size=2 * args.vision_hidden,
        vision_layers=args.vision_layers,
    )
    model, _ = build_micro(proc.tokenizer, cfg, seed=args.model_seed)
    init_vision_positions(model, args.position_init)
    t0 = time.perf_counter()
    # the held-out rows and as many training rows, predicted by the same net: a training error far below
    # the held-out one says more scenes (free: they are rendered) would help; about equal, that the tower is stuck
    seen = np.flatnonzero(~test)[: int(test.sum())]
    both = np.concatenate([states.images[test], states.images[seen]])
    pred = tower_predict(
        model,
        states.images[~test],
        y[~test],
        both,
        epochs=args.epochs,
        lr=args.lr,
        seed=args.model_seed,
        progress=True,
        schedule=args.schedule,
    )
    held, fit = pred[: int(test.sum())], pred[int(test.sum()) :]
    print(
        f"fresh tower ({args.image_size} px, {args.patch_size} px patches, width {args.vision_hidden}, {args.vision_layers} layers, "
        f"{args.position_init} positions, {args.epochs} epochs ({args.schedule} lr {args.lr:g}), model seed {args.model_seed}, states from {args.seed}): "
        f"{np.linalg.norm(held - y[test], axis=1).mean():.2f} cm held out, {np.linalg.norm(fit - y[seen], axis=1).mean():.2f} cm on "
        f"{len(seen)} training rows, in {time.perf_counter() - t0:.0f} s",
        flush=True,
    )
    if args.cnn_epochs:
        t0 = time.perf_counter()
        pred = cnn_predict(states.images[~test], y[~test], both, epochs=args.cnn_epochs)
        held, fit = pred[: int(test.sum())], pred[int(test.sum()) :]
        print(
            f"pixel CNN ({args.cnn_epochs} epochs): {np.linalg.norm(held - y[test], axis=1).mean():.2f} cm held out, "
            f"{np.linalg.norm(fit - y[seen], axis=1).mean():.2f} cm on training rows, in {time.perf_counter() - t0:.0f} s"
        )


if __name__ == "__main__":
    main()
