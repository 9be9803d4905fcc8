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

from ..models.micro import PROJECTOR_INIT_STD  # the candidates' projector spread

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
    # Gemma-3 initialises the projector's weight to zero (made for loading checkpoints): from scratch
    # nothing below it gets a gradient at first; these draw it from a normal of spread 1 / sqrt(width).
    "stem 32-64-128, 2 layers, projector init": TowerCandidate(
        "stem 32-64-128, 2 layers, projector init",
        {"stem_channels": (32, 64, 128), "vision_layers": 2, "projector_init_std": PROJECTOR_INIT_STD},
    ),
    "max-pool stem 32-64-128, 2 layers, projector init": TowerCandidate(
        "max-pool stem 32-64-128, 2 layers, projector init",
        {
            "stem_channels": (32, 64, 128),
            "stem_downsample": "maxpool",
            "vision_layers": 2,
            "projector_init_std": PROJECTOR_INIT_STD,
        },
    ),
    # the same, its stem starting where nn.Conv2d starts (the pixel CNN's, and the ladder's first version)
    "max-pool stem 32-64-128, 2 layers, projector init, pytorch stem init": TowerCandidate(
        "max-pool stem 32-64-128, 2 layers, projector init, pytorch stem init",
        {
            "stem_channels": (32, 64, 128),
            "stem_downsample": "maxpool",
            "stem_init": "pytorch",
            "vision_layers": 2,
            "projector_init_std": PROJECTOR_INIT_STD,
        },
    ),
}


def candidate_model(candidate: TowerCandidate, image_size: int, seed: int):
    """A fresh micro VLM with the candidate's tower (the micro tokenizer; the language side is unused)."""
    from ..models.loader import load
    from ..models.micro import MicroConfig, build_micro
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
    approach: float = 0.5,
    cnn_seeds=None,
):
    """Each candidate (``TowerCandidate``) trained end to end on each probe set
    (``random_walk_states(n_episodes, seed, approach=approach)``: ``approach`` of the episodes end near
    the carrot; the last 20% of episodes held out) with each model seed,
    and the pixel CNN (``cnn_epochs``; 0: none) as the reference, with ``cnn_seeds`` (None: the same seeds). One row per
    (tower, probe set, model seed), with ``near_goal_scores``' columns. With ``out`` (CSV) rows are
    appended as they are measured and rows already there are skipped: an interrupted search resumes.
    Returns a ``pandas.DataFrame``."""
    import pandas as pd

    from ..sim.scene import get_rendering
    from .vision_probe import (
        QUANTITIES,
        cnn_predict,
        held_out_split,
        near_goal_scores,
        random_walk_states,
        row_approach,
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
            and row_approach(r) == approach
            for r in rows
        )

    cnn_seeds = model_seeds if cnn_seeds is None else cnn_seeds
    jobs = [(c.name, c, m) for c in candidates for m in model_seeds]
    jobs += [("pixel CNN", None, m) for m in cnn_seeds] * bool(cnn_epochs)
    for probe_seed in probe_seeds:
        todo = [(name, c, m) for name, c, m in jobs if not done(name, probe_seed, m)]
        if not todo:
            continue
        states = random_walk_states(
            n_episodes, probe_seed, image_size=image_size, rendering=rendering, progress=progress, approach=approach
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
            row = {
                "tower": name,
                "probe_seed": probe_seed,
                "model_seed": m,
                "episodes": n_episodes,
                "image_size": image_size,
                "rendering": rendering_name,
                "approach": approach,
                "train_states": int((~test).sum()),
                **near_goal_scores(pred, y[test]),
                "fit_s": round(time.perf_counter() - t0, 1),
                "settings": str(settings),
            }
            line = (
                f"{name} (probe {probe_seed}, seed {m}): {row['error_cm']:.2f} cm overall, {row['near_error_cm']:.2f} cm "
                f"near the goal, {row['near_within_capture']:.0%} within capture, {row['fit_s']:.0f} s"
            )
            keep_row(rows, row, out, line if progress else None)
    return pd.DataFrame(rows)


def keep_row(rows: list, row: dict, out, line: str | None) -> None:
    """Append ``row``, print ``line`` (None: quiet) and rewrite ``out`` (CSV) with every row so far."""
    import pandas as pd

    from ..core.storage import atomic_write_text

    rows.append(row)
    if line is not None:
        print(line, flush=True)
    if out is not None:
        atomic_write_text(out, pd.DataFrame(rows).to_csv(index=False))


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


# --- gate 4: what the frozen tokens say after stage 1 ----------------------------------------------

#: A stage 1 passes when, read by the transformer reader from its frozen tokens, the carrot is within
#: this many cm of the truth on average near the goal ...
STAGE1_NEAR_CM = 2.0
#: ... and within the carrot's capture radius for at least this share of near-goal states.
STAGE1_WITHIN_SHARE = 0.8


def frozen_token_scores(
    model, states, reader_epochs: int = 30, seed: int = 0, progress: bool = False, fit_states=None
) -> dict:
    """``near_goal_scores`` of the perception probe's transformer reader trained on ``model``'s frozen
    image tokens of ``states`` (the last 20% of episodes held out). ``fit_states``: more ``ProbeStates``
    (other episodes, e.g. from ``vision_probe.READER_FIT_SEED``) added to the reader's training rows
    after the probe's own; the held-out states are the same either way. ``n_fit`` says how many rows
    the reader was fitted on."""
    from .vision_probe import QUANTITIES, held_out_split, image_tokens, near_goal_scores, token_reader_predict

    test = held_out_split(states.episode)
    y = states.quantity(QUANTITIES[0])
    tokens = image_tokens(model, states.images)
    fit_x, fit_y = tokens[~test], y[~test]
    if fit_states is not None and len(fit_states):
        fit_x = np.concatenate([fit_x, image_tokens(model, fit_states.images)])
        fit_y = np.concatenate([fit_y, fit_states.quantity(QUANTITIES[0])])
    pred = token_reader_predict(fit_x, fit_y, tokens[test], epochs=reader_epochs, seed=seed, progress=progress)
    return {**near_goal_scores(pred, y[test]), "n_fit": len(fit_x)}


def stage1_model(config, seed: int, root="runs/stage1", progress: bool = True):
    """The model after stage 1 of pretraining ``config`` (a ``PretrainConfig`` with its own stage-1 scenes)
    from ``seed``: run once into ``<root>/<name>_s<seed>/vision_stage.pt`` and loaded from there after."""
    from pathlib import Path

    import torch

    from ..core.storage import check_settings
    from .pretrain import initial_model, pretrain_config, vision_stage

    cfg = pretrain_config(config)
    if not cfg.vision_steps or not cfg.vision_scenes:
        raise ValueError("stage1_model needs a config with vision_steps and its own vision_scenes")
    out = Path(root) / f"{cfg.name}_s{seed}"
    out.mkdir(parents=True, exist_ok=True)
    # a folder holds one stage 1: another config under the same name is refused, not reused
    check_settings(out, {**asdict(cfg), "seed": seed}, name="config.json", what="a stage-1 run")
    torch.manual_seed(seed)
    model, _ = initial_model(cfg, seed)
    if (out / "vision_stage.pt").exists():
        model.load_state_dict(torch.load(out / "vision_stage.pt", weights_only=False)["model"])
    else:
        vision_stage(cfg, model, None, seed, out, progress)
    model.eval()
    return model, out


def position_head_scores(model, head, states) -> dict:
    """``near_goal_scores`` of stage 1's own position head as the reader: the gripper-to-carrot offset
    taken from where the head places the carrot and the gripper on the held-out states (the last 20%
    of episodes, as ``frozen_token_scores`` holds out), with nothing trained on the probe. Beside
    ``frozen_token_scores`` it says whether the frozen tokens hold the offset (the head finds it) and
    a reader fitted on a few thousand probe states does not get it out, or the tokens do not hold it."""
    from ..models.world import POSITION_TARGETS
    from .pretrain import head_positions
    from .vision_probe import QUANTITIES, held_out_split, near_goal_scores

    test = held_out_split(states.episode)
    was_training = model.training
    model.eval()
    head.eval()
    pred = head_positions(model, head, states.images[test])
    model.train(was_training)
    c, g = POSITION_TARGETS.index("carrot"), len(POSITION_TARGETS) - 1
    offset = pred[:, c, :2] - pred[:, g, :2]
    return near_goal_scores(offset, states.quantity(QUANTITIES[0])[test])


def stage1_position_head(run_dir, model):
    """The position head a stage-1 run saved (``<run_dir>/vision_stage.pt``), loaded for ``model``."""
    from pathlib import Path

    import torch

    from ..models.world import POSITION_TARGETS
    from .pretrain import position_head

    saved = torch.load(Path(run_dir) / "vision_stage.pt", weights_only=False)
    if "position_head" not in saved:
        raise ValueError(f"{run_dir}: this stage 1 had no position targets (vision_position_weight 0)")
    head = position_head(model, len(POSITION_TARGETS))
    head.load_state_dict(saved["position_head"])
    return head


def _stage1_measured(rows, tower: str, seed: int, probe_seed: int, approach: float, fit_episodes: int = 0) -> bool:
    """Whether ``rows`` hold the measurement of ``tower`` from ``seed`` on that probe set already (with
    the reader fitted on ``fit_episodes`` extra episodes; rows from before the option: 0)."""
    from .vision_probe import row_approach, row_value

    return any(
        r["tower"] == tower
        and r["seed"] == seed
        and r["probe_seed"] == probe_seed
        and row_approach(r) == approach
        and row_value(r, "fit_episodes") == fit_episodes
        for r in rows
    )


def stage1_head_reader(
    configs,
    seeds=(0, 1),
    probe_seeds=(PROBE_SEEDS[0],),
    n_episodes: int = 1500,
    approach: float = 0.5,
    root="runs/stage1",
    out=None,
    progress: bool = True,
):
    """``position_head_scores`` for each finished stage-1 run of ``configs`` x ``seeds`` (run or reused by
    ``stage1_model``) on each probe set: one row per (tower, seed, probe set), with ``reader`` 'stage 1's
    position head'; rows appended to ``out`` (CSV) as measured and reused. A ``pandas.DataFrame``."""
    import pandas as pd

    from .pretrain import pretrain_config
    from .vision_probe import random_walk_states

    rows = pd.read_csv(out).to_dict("records") if out is not None and os.path.exists(out) else []
    states = {}
    for config in configs:
        cfg = pretrain_config(config)
        for seed in seeds:
            model = head = None
            for ps in probe_seeds:
                if _stage1_measured(rows, cfg.name, seed, ps, approach):
                    continue
                key = (ps, cfg.rendering)
                if key not in states:
                    states[key] = random_walk_states(
                        n_episodes, ps, rendering=cfg.rendering, progress=progress, approach=approach
                    )
                if model is None:
                    model, run_dir = stage1_model(cfg, seed, root, progress)
                    head = stage1_position_head(run_dir, model)
                row = {
                    "tower": cfg.name,
                    "reader": "stage 1's position head",
                    "seed": seed,
                    "probe_seed": ps,
                    "rendering": cfg.rendering,
                    "approach": approach,
                    **position_head_scores(model, head, states[key]),
                }
                line = (
                    f"{cfg.name} (seed {seed}, probe {ps}), its position head: {row['error_cm']:.2f} cm overall, "
                    f"{row['near_error_cm']:.2f} cm near the goal, {row['near_within_capture']:.0%} within capture"
                )
                keep_row(rows, row, out, line if progress else None)
    return pd.DataFrame(rows)


def stage1_heads(root="runs/stage1"):
    """Stage 1's own position head over its steps, for every stage-1 run under ``root``: one row per
    (run, step) of its held-out evaluations (``token_f1``, ``carrot_cm``, ``gripper_cm``: the head's
    errors on stage 1's 200 held-out scenes). A ``pandas.DataFrame`` (empty when no run has evaluated)."""
    from pathlib import Path

    import pandas as pd

    from ..core.storage import read_jsonl

    rows = []
    for metrics in sorted(Path(root).glob("*/metrics.jsonl")):
        for r in read_jsonl(metrics):
            if r.get("event") == "vision_eval":
                rows.append({"run": metrics.parent.name, **{k: v for k, v in r.items() if k != "event"}})
    return pd.DataFrame(rows)


def stage1_gate(
    configs,
    seeds=(0, 1),
    probe_seeds=(PROBE_SEEDS[0],),
    n_episodes: int = 1500,
    reader_epochs: int = 30,
    approach: float = 0.5,
    include_shipped: bool = True,
    root="runs/stage1",
    out=None,
    progress: bool = True,
    fit_episodes: int = 0,
):
    """Gate 4 for each stage-1 config (``PretrainConfig`` or preset name) over ``seeds``: stage 1 run (or
    reused, ``stage1_model``), then ``frozen_token_scores`` on each probe set (rendered as the config
    says); with ``include_shipped`` the shipped base's tokens beside them. One row per (tower, seed,
    probe set), ``passes`` by ``STAGE1_NEAR_CM`` and ``STAGE1_WITHIN_SHARE``; rows are appended to ``out``
    (CSV) as measured and reused. ``fit_episodes``: the reader is also fitted on the states of that many
    more episodes (seeds from ``vision_probe.READER_FIT_SEED``, the same ``approach`` share and rendering),
    scored on the same held-out states: the reader's data, not the tokens, changes. Returns a
    ``pandas.DataFrame``."""
    import pandas as pd

    from .pretrain import pretrain_config
    from .vision_probe import READER_FIT_SEED, random_walk_states

    rows = pd.read_csv(out).to_dict("records") if out is not None and os.path.exists(out) else []
    jobs = [(pretrain_config(c), s) for c in configs for s in seeds]
    if include_shipped:
        jobs = [(None, 0)] + jobs
    states = {}
    for cfg, seed in jobs:
        name = "shipped base" if cfg is None else cfg.name
        rendering = "classic" if cfg is None else cfg.rendering
        model = None
        for ps in probe_seeds:
            if _stage1_measured(rows, name, seed, ps, approach, fit_episodes):
                continue
            key = (ps, rendering)
            if key not in states:
                states[key] = random_walk_states(
                    n_episodes, ps, rendering=rendering, progress=progress, approach=approach
                )
            fit_key = (READER_FIT_SEED, rendering)
            if fit_episodes and fit_key not in states:
                states[fit_key] = random_walk_states(
                    fit_episodes, READER_FIT_SEED, rendering=rendering, progress=progress, approach=approach
                )
            if model is None:
                if cfg is None:
                    from ..models.loader import load

                    model, _ = load("micro")
                else:
                    model, _ = stage1_model(cfg, seed, root, progress)
            t0 = time.perf_counter()
            scores = frozen_token_scores(
                model,
                states[key],
                reader_epochs,
                seed=seed,
                progress=progress,
                fit_states=states.get(fit_key) if fit_episodes else None,
            )
            row = {
                "tower": name,
                "seed": seed,
                "probe_seed": ps,
                "rendering": rendering,
                "approach": approach,
                "fit_episodes": fit_episodes,
                **scores,
                "passes": scores["near_error_cm"] <= STAGE1_NEAR_CM
                and scores["near_within_capture"] >= STAGE1_WITHIN_SHARE,
                "read_s": round(time.perf_counter() - t0, 1),
            }
            line = (
                f"{name} (seed {seed}, probe {ps}, reader on {row['n_fit']} states): {row['error_cm']:.2f} cm overall, {row['near_error_cm']:.2f} cm near "
                f"the goal, {row['near_within_capture']:.0%} within capture: {'passes' if row['passes'] else 'misses'}"
            )
            keep_row(rows, row, out, line if progress else None)
    return pd.DataFrame(rows)
