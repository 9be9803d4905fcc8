"""Ranking vision towers by what they can learn to carry, before any re-pretraining (minutes a run).

A candidate tower (a ``MicroConfig`` of the vision side: patchify or convolutional stem, width,
depth, image tokens, position start, learning rate) is built fresh and trained end to end, with the
perception probe's transformer reader on top (``vision_probe.tower_predict``), on the displacement
from the gripper to the carrot; it is scored on held-out episodes by ``vision_probe.near_goal_scores``
(overall, near the goal, share within the carrot's capture radius), beside the pixel CNN on the same
states. One run ranks nothing: ``tower_search`` repeats each candidate over model seeds and probe sets
and ``search_summary`` gives the mean and spread, and the ratio to the CNN near the goal (the gate:
at most 1.25).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

#: The two probe sets of a search: the perception probe's own seeds and a sibling set.
PROBE_SEEDS = (7000, 200_000)
#: A candidate passes when its near-goal error is at most this many times the pixel CNN's.
GATE_RATIO = 1.25


@dataclass(frozen=True)
class TowerCandidate:
    """One tower to rank: the ``MicroConfig`` fields of its vision side, how its positions start and
    how it is trained end to end."""

    name: str
    micro: dict = field(default_factory=dict)  # MicroConfig overrides (patch_size, stem_channels, ...)
    position_init: str = "sincos2d"  # "sincos2d" or "random" (pretrain.init_vision_positions)
    lr: float = 3e-4
    epochs: int = 15
    schedule: str = "constant"  # or "cosine" (vision_probe.train_regressor)


#: The candidates of the search. 'patchify' is the shipped tower's architecture, fresh.
CANDIDATES = {
    "patchify 8 px": TowerCandidate("patchify 8 px", {}),
    "stem 32-64-128, 2 layers": TowerCandidate(
        "stem 32-64-128, 2 layers", {"stem_channels": (32, 64, 128), "vision_layers": 2}
    ),
    "stem 32-64-128, 3 layers": TowerCandidate(
        "stem 32-64-128, 3 layers", {"stem_channels": (32, 64, 128), "vision_layers": 3}
    ),
    "stem 32-64-128, 2 layers, cosine": TowerCandidate(
        "stem 32-64-128, 2 layers, cosine",
        {"stem_channels": (32, 64, 128), "vision_layers": 2},
        lr=1e-3,
        schedule="cosine",
    ),
    "stem 32-64-128, 2 layers, 64 tokens": TowerCandidate(
        "stem 32-64-128, 2 layers, 64 tokens",
        {"stem_channels": (32, 64, 128), "vision_layers": 2, "mm_tokens_per_image": 64},
    ),
}


def candidate_model(candidate: TowerCandidate, image_size: int, seed: int):
    """A fresh micro VLM with the candidate's tower (the micro tokenizer; the language side is unused)."""
    from .loader import load
    from .micro import MicroConfig, build_micro
    from .pretrain import init_vision_positions

    _, proc = load("micro-untrained")
    micro = {"image_size": image_size, **candidate.micro}
    if "vision_hidden_size" in micro and "vision_intermediate_size" not in micro:
        micro["vision_intermediate_size"] = 2 * micro["vision_hidden_size"]
    model, _ = build_micro(proc.tokenizer, MicroConfig(**micro), seed=seed)
    init_vision_positions(model, candidate.position_init)
    return model


def tower_search(
    candidates=tuple(CANDIDATES.values()),
    probe_seeds=PROBE_SEEDS,
    model_seeds=(0, 1, 2),
    n_episodes: int = 1500,
    image_size: int = 64,
    rendering=None,
    cnn_epochs: int = 15,
    out=None,
    progress: bool = True,
):
    """Each candidate (``TowerCandidate``) trained end to end on each probe set
    (``random_walk_states(n_episodes, seed)``, the last 20% of episodes held out) with each model seed,
    and the pixel CNN (``cnn_epochs``; 0: none) with the same seeds as the reference. One row per
    (tower, probe set, model seed), with ``near_goal_scores``' columns. With ``out`` (CSV) rows are
    appended as they are measured and rows already there are skipped: an interrupted search resumes.
    Returns a ``pandas.DataFrame``."""
    import pandas as pd

    from ..core.storage import atomic_write_text
    from ..sim.scene import get_rendering
    from .vision_probe import (
        QUANTITIES,
        cnn_predict,
        held_out_split,
        near_goal_scores,
        random_walk_states,
        tower_predict,
    )

    rendering_name = get_rendering(rendering).name
    rows = pd.read_csv(out).to_dict("records") if out is not None and os.path.exists(out) else []

    def done(tower, probe_seed, m):
        return any(
            r["tower"] == tower
            and r["probe_seed"] == probe_seed
            and r["model_seed"] == m
            and r["episodes"] == n_episodes
            and r["image_size"] == image_size
            and r["rendering"] == rendering_name
            for r in rows
        )

    jobs = [("pixel CNN", None)] * bool(cnn_epochs) + [(c.name, c) for c in candidates]
    for probe_seed in probe_seeds:
        todo = [(name, c, m) for name, c in jobs for m in model_seeds if not done(name, probe_seed, m)]
        if not todo:
            continue
        states = random_walk_states(
            n_episodes, probe_seed, image_size=image_size, rendering=rendering, progress=progress
        )
        test = held_out_split(states.episode)
        y = states.quantity(QUANTITIES[0])
        for name, c, m in todo:
            t0 = time.perf_counter()
            if c is None:
                pred = cnn_predict(
                    states.images[~test], y[~test], states.images[test], cnn_epochs, m, progress=progress
                )
                settings = {"epochs": cnn_epochs}
            else:
                model = candidate_model(c, image_size, m)
                pred = tower_predict(
                    model,
                    states.images[~test],
                    y[~test],
                    states.images[test],
                    epochs=c.epochs,
                    seed=m,
                    lr=c.lr,
                    progress=progress,
                    schedule=c.schedule,
                )
                settings = {k: v for k, v in asdict(c).items() if k != "name"}
                settings["parameters"] = sum(p.numel() for p in model.model.vision_tower.parameters())
            rows.append(
                {
                    "tower": name,
                    "probe_seed": probe_seed,
                    "model_seed": m,
                    "episodes": n_episodes,
                    "image_size": image_size,
                    "rendering": rendering_name,
                    "train_states": int((~test).sum()),
                    **near_goal_scores(pred, y[test]),
                    "fit_s": round(time.perf_counter() - t0, 1),
                    "settings": str(settings),
                }
            )
            if progress:
                r = rows[-1]
                print(
                    f"{name} (probe {probe_seed}, seed {m}): {r['error_cm']:.2f} cm overall, {r['near_error_cm']:.2f} cm "
                    f"near the goal, {r['near_within_capture']:.0%} within capture, {r['fit_s']:.0f} s",
                    flush=True,
                )
            if out is not None:
                atomic_write_text(out, pd.DataFrame(rows).to_csv(index=False))
    return pd.DataFrame(rows)


def search_summary(table, gate_ratio: float = GATE_RATIO):
    """One row per tower: runs, mean and standard deviation of the overall and near-goal errors over
    every (probe set, model seed), the near-goal share within capture, and the near-goal error's ratio to
    the pixel CNN's (mean over the same probe sets) with ``passes`` = ratio <= ``gate_ratio``. Best first."""
    g = table.groupby("tower")
    out = g.agg(
        runs=("error_cm", "count"),
        error_cm=("error_cm", "mean"),
        error_sd=("error_cm", "std"),
        near_error_cm=("near_error_cm", "mean"),
        near_error_sd=("near_error_cm", "std"),
        near_within_capture=("near_within_capture", "mean"),
    )
    if "pixel CNN" in out.index:
        out["ratio_to_cnn"] = out["near_error_cm"] / out.loc["pixel CNN", "near_error_cm"]
        out["passes"] = out["ratio_to_cnn"] <= gate_ratio
    return out.sort_values("near_error_cm").reset_index()


def per_probe_set(table):
    """Mean near-goal error per tower and probe set (a ranking that holds on both sets is the one to trust)."""
    return table.pivot_table(index="tower", columns="probe_seed", values="near_error_cm", aggfunc=np.mean)
