"""Which part of a convolutional-stem tower limits it end to end? A ladder of one-change variants on
the same probe states (approach states, probe set 7000, classic rendering, 64 px, 15 epochs, lr 3e-4):
the pixel CNN; the stem alone with an MLP head; the tower with the transformer reader; the tower with
an MLP head on its 16 tokens or on its 64 grid cells; each with the stride-2 or the max-pool stem, and
the projector left at Gemma-3's zeros or drawn from a normal. Prints one row per variant: held-out
error overall and near the goal, the near-goal share within the capture radius, and the error on 500
training states (a low training error beside a high held-out one is over-fitting; a high one is a
tower that did not learn).

Usage:
  python experiments/tower_ladder.py                          # every variant, model seed 0
  python experiments/tower_ladder.py --variants "max-pool stem, projector init, reader" --seeds 0 1

Rows go to ``--out`` (CSV) as they are measured (an interrupted ladder resumes). Run it on an
otherwise idle machine.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

#: variant -> (stem downsampling or None for the pixel CNN, projector init, head)
VARIANTS = {
    "pixel CNN": (None, None, None),
    "stride-2 stem alone, MLP head": ("stride", False, "stem mlp"),
    "max-pool stem alone, MLP head": ("maxpool", False, "stem mlp"),
    "stride-2 stem, reader": ("stride", False, "reader"),
    "stride-2 stem, MLP on 16 tokens": ("stride", False, "token mlp"),
    "stride-2 stem, MLP on 64 cells": ("stride", False, "grid mlp"),
    "max-pool stem, reader": ("maxpool", False, "reader"),
    "stride-2 stem, projector init, reader": ("stride", True, "reader"),
    "max-pool stem, projector init, reader": ("maxpool", True, "reader"),
}


def mlp(n_in: int, n_out: int):
    import torch

    return torch.nn.Sequential(
        torch.nn.Flatten(), torch.nn.Linear(n_in, 256), torch.nn.ReLU(), torch.nn.Linear(256, n_out)
    )


def fit_variant(name: str, states, test, y, seed: int, epochs: int, lr: float):
    """Held-out predictions, then predictions on the first 500 training states."""
    import torch

    from vlm2vla_lab.models.micro import PROJECTOR_INIT_STD
    from vlm2vla_lab.pretraining.pretrain import normalise_images
    from vlm2vla_lab.pretraining.tower_search import TowerCandidate, candidate_model
    from vlm2vla_lab.pretraining.vision_probe import cnn_predict, token_reader, train_regressor

    x_train, x_test = states.images[~test], np.concatenate([states.images[test], states.images[~test][:500]])
    downsample, init, head_kind = VARIANTS[name]
    if downsample is None:
        return cnn_predict(x_train, y[~test], x_test, epochs, seed)
    micro = {"stem_channels": (32, 64, 128), "stem_downsample": downsample, "vision_layers": 2}
    if init:
        micro["projector_init_std"] = PROJECTOR_INIT_STD
    model = candidate_model(TowerCandidate(name, micro), states.images.shape[1], seed)
    tower, projector = model.model.vision_tower, model.model.multi_modal_projector
    width, hidden = model.config.vision_config.hidden_size, model.config.text_config.hidden_size
    grid = (states.images.shape[1] // model.config.vision_config.patch_size) ** 2
    torch.manual_seed(seed)
    if head_kind == "reader":
        head = token_reader(model.config.mm_tokens_per_image, hidden, y.shape[1])
    elif head_kind == "token mlp":
        head = mlp(model.config.mm_tokens_per_image * hidden, y.shape[1])
    else:  # "grid mlp" and "stem mlp" both read the 8 x 8 grid of the tower's width
        head = mlp(grid * width, y.shape[1])

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.tower, self.projector, self.head = tower, projector, head

        def forward(self, pixels):
            if head_kind == "stem mlp":
                return self.head(self.tower.embeddings.patch_embedding(pixels))
            h = self.tower(pixel_values=pixels).last_hidden_state
            return self.head(h if head_kind == "grid mlp" else self.projector(h))

    return train_regressor(
        Net(), normalise_images(x_train), y[~test], normalise_images(x_test), epochs, seed, 64, name, False, lr=lr
    )


def main():
    import pandas as pd

    from vlm2vla_lab.pretraining.tower_search import keep_row
    from vlm2vla_lab.pretraining.vision_probe import QUANTITIES, held_out_split, near_goal_scores, random_walk_states

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), help=f"names from {list(VARIANTS)}")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--probe-seed", type=int, default=7000)
    ap.add_argument("--episodes", type=int, default=1500)
    ap.add_argument("--approach", type=float, default=0.5)
    ap.add_argument("--rendering", default="classic")
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--out", default="runs/tower_ladder.csv")
    args = ap.parse_args()
    unknown = sorted(set(args.variants) - set(VARIANTS))
    if unknown:
        ap.error(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    rows = pd.read_csv(args.out).to_dict("records") if os.path.exists(args.out) else []
    states = random_walk_states(
        args.episodes, args.probe_seed, rendering=args.rendering, approach=args.approach, progress=True
    )
    test = held_out_split(states.episode)
    y = states.quantity(QUANTITIES[0])
    n_test = int(test.sum())
    for seed in args.seeds:
        for name in args.variants:
            key = {"variant": name, "seed": seed, "probe_seed": args.probe_seed, "approach": args.approach}
            if any(all(r.get(k) == v for k, v in key.items()) for r in rows):
                continue
            t0 = time.perf_counter()
            pred = fit_variant(name, states, test, y, seed, args.epochs, args.lr)
            train_err = float(np.linalg.norm(pred[n_test:] - y[~test][:500], axis=1).mean())
            row = {
                **key,
                "rendering": args.rendering,
                "epochs": args.epochs,
                "lr": args.lr,
                **near_goal_scores(pred[:n_test], y[test]),
                "train_error_cm": train_err,
                "fit_s": round(time.perf_counter() - t0, 1),
            }
            line = (
                f"{name} (seed {seed}): {row['error_cm']:.2f} cm held out, {row['near_error_cm']:.2f} near the goal, "
                f"{row['near_within_capture']:.0%} within capture, {train_err:.2f} cm on training states"
            )
            keep_row(rows, row, args.out, line)
    table = pd.DataFrame(rows)
    table["lr"] = table["lr"].map("{:g}".format)
    print(table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))


if __name__ == "__main__":
    main()
