"""Recipes: notebook 03's four variants (LoRA or full, language or token actions) and every shipped
policy, each trained from nothing by one call.

``compare_variants`` trains the paper's comparison on one D_lan, each variant at the rate its own
sweep picks; ``train_policy(name)`` trains one of ``POLICY_RECIPES`` (VLM2VLA, VLM2VLA-AT, the
OpenVLA- and ECoT-style baselines, the reactive ablation) and ``ship_run`` copies it to
``data_samples/policies`` with the command that remakes it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path

from ..core.errors import UserInputError, lookup
from ..core.storage import atomic_dir
from ..sim.scene import IMAGE_SIZE
from .config import PRESETS, TrainConfig, train_config
from .finetune import finetune, sweep_lr
from .runs import run_config, run_dir

#: The four variants of the paper's comparison and their names in tables and plots.
VARIANTS = {
    ("lora", "language"): "VLM2VLA (LoRA + language)",
    ("lora", "tokens"): "VLM2VLA-AT (LoRA + tokens)",
    ("full", "language"): "full + language",
    ("full", "tokens"): "full + tokens (OpenVLA-style)",
}


def simulated_dlan(
    n_demos: int, seed: int = 0, out_dir: str | os.PathLike | None = None, image_size: int = IMAGE_SIZE, annotator=None
):
    """D_lan from ``n_demos`` expert demonstrations of the training tasks (episode seeds from
    100,000 + ``seed``, never an evaluation seed), relabeled by ``annotator`` (default: rules).
    With ``out_dir`` the demonstrations are cached as parquet shards and reused."""
    from ..data.annotators import RuleAnnotator
    from ..data.relabel import annotate_trajectory
    from ..data.trajectories import load_trajectories
    from ..sim import generate_demonstrations

    got = generate_demonstrations(
        ["training"], n=n_demos, seed=100_000 + seed, out_dir=out_dir, image_size=image_size, progress=False
    )
    trajectories = [t for p in got for t in load_trajectories(p)] if out_dir is not None else got
    annotator = annotator or RuleAnnotator()
    return [annotate_trajectory(t, annotator) for t in trajectories]


def _variant(
    base, dlan, method: str, rep: str, preset, seed: int, root: Path, progress: bool, threads: int | None = None
):
    """One variant of ``compare_variants``: its sweep, then its run at the best rate."""
    if threads:
        import torch

        torch.set_num_threads(threads)
    cfg = train_config(preset)
    lr, table = sweep_lr(base, dlan, method, rep, preset, seed, out_root=root / "sweep")
    run = finetune(
        base,
        dlan,
        method,
        rep,
        cfg,
        seed,
        lr=lr,
        progress=progress,
        out_dir=run_dir(base, method, rep, cfg, seed, root=root / "finetune"),
    )
    return lr, table, run


def compare_variants(
    base,
    dlan,
    preset: str = "teach",
    seed: int = 0,
    root: str | os.PathLike = "runs",
    variants=tuple(VARIANTS),
    progress: bool = True,
    workers: int = 1,
):
    """Sweep, then train, each variant on the same D_lan (finished sweeps and runs are reused).

    ``workers > 1`` trains that many variants at once in spawned processes, the cores shared among
    them (``os.cpu_count() // workers`` threads each): a micro model's small matrices keep two
    threads only partly busy, so on 2 cores two one-thread runs finish about 1.2 times sooner than
    one after the other. A run's numbers depend on its thread count only through float rounding.
    Returns ``(runs {(method, representation): run folder}, best learning rates, sweep table)``."""
    import pandas as pd

    root = Path(root)
    variants = list(variants)
    results = {}
    if workers <= 1 or len(variants) <= 1:
        for method, rep in variants:
            results[method, rep] = _variant(base, dlan, method, rep, preset, seed, root, progress)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from tqdm.auto import tqdm

        threads = max(1, (os.cpu_count() or 1) // workers)
        with ProcessPoolExecutor(min(workers, len(variants)), mp_context=mp.get_context("spawn")) as pool:
            futures = {
                pool.submit(_variant, base, dlan, *key, preset, seed, root, False, threads): key for key in variants
            }
            with tqdm(total=len(futures), desc=f"variants ({workers} at once)", disable=not progress) as bar:
                for future in as_completed(futures):
                    results[futures[future]] = future.result()
                    bar.update(1)
    runs, best, sweeps = {}, {}, []
    for method, rep in variants:
        lr, table, run = results[method, rep]
        best[method, rep], runs[method, rep] = lr, run
        sweeps.append(table.assign(method=method, representation=rep, variant=VARIANTS[method, rep]))
    return runs, best, pd.concat(sweeps, ignore_index=True)


def train_reactive(
    base,
    dlan,
    preset: str | TrainConfig = "teach",
    seed: int = 0,
    lr: float | None = None,
    root: str | os.PathLike = "runs",
    progress: bool = True,
    representation: str = "language",
) -> Path:
    """The reactive baseline (``policies.ReactivePolicy``): full fine-tuning on the ``reactive`` rows of
    the same D_lan (o_i and the instruction -> the step's action chunk, no subtasks or plans), one
    epoch as the preset says, at ``lr`` or, if None, the rate the same small sweep picks on these
    rows (``sweep_lr``). ``representation='tokens'`` writes the actions as least-likely tokens: the
    OpenVLA-style baseline. Returns the run folder (reused when finished)."""
    cfg = train_config(preset)
    cfg = replace(cfg, kinds=("reactive",), name=f"{cfg.name}-reactive")
    if lr is None:
        lr, _ = sweep_lr(base, dlan, "full", representation, cfg, seed, out_root=Path(root) / "sweep")
    return finetune(
        base,
        dlan,
        "full",
        representation,
        cfg,
        seed,
        lr=lr,
        progress=progress,
        out_dir=run_dir(base, "full", representation, cfg, seed, root=Path(root) / "finetune"),
    )


#: The rows a policy's own stages are trained on (the rest of ``sft.KINDS`` are augmentations).
STAGE_KINDS = ("subtask", "motion", "action", "reactive")


@dataclass(frozen=True)
class PolicyRecipe:
    """How one shipped policy is trained from nothing (``train_policy``): robot data, then fine-tuning."""

    method: str
    representation: str
    n_demos: int = 512  # training-family demonstrations (continuous layouts, teleoperation style)
    epochs: float = 1.0
    # picked by evaluation.tradeoff.choose_setting over 3e-3 and 3e-4 (figures/data/04_tradeoff.csv); with 1e-4
    # added the rule picks 1e-4 (no rate keeps the text category), not reshipped yet
    lr: float = 3e-4
    seed: int = 0
    image_size: int = IMAGE_SIZE
    kinds: tuple = ("subtask", "motion", "action", "completion", "direction")
    new_token_rows: bool = True  # train the rows of the tokens the micro base never saw (``new_token_ids``)
    # the policy's own stages (subtask, motion and action rows; the reactive rows) this many times per
    # epoch, App. A.2's augmentations (completion, direction) once (``TrainConfig.kind_repeats``)
    stage_repeats: int = 1
    # the shipped policies were trained on shuffled batches; True trains faster and differently
    # (TrainConfig.group_by_length; a new recipe: its run folder's name says so)
    group_by_length: bool = False

    def config(self) -> TrainConfig:
        repeats = {k: self.stage_repeats for k in STAGE_KINDS if k in self.kinds} if self.stage_repeats != 1 else {}
        return replace(
            PRESETS["teach"],
            name=f"policy-n{self.n_demos}-e{self.epochs:g}",
            epochs=self.epochs,
            eval_actions=20,
            kinds=self.kinds,
            new_token_rows=self.new_token_rows,
            kind_repeats=repeats,
            group_by_length=self.group_by_length,
        )


#: The policies notebook 05 evaluates, as ``make policies`` trains them (names as in its tables).
POLICY_RECIPES = {
    "vlm2vla": PolicyRecipe("lora", "language"),
    "vlm2vla-at": PolicyRecipe("lora", "tokens"),
    # the reactive baseline (policy.ReactivePolicy): full fine-tuning on the same demonstrations'
    # reactive rows (o_i, instruction -> chunk); it trains every embedding row anyway
    "reactive": PolicyRecipe("full", "language", lr=3e-4, kinds=("reactive",), new_token_rows=False),
    # the paper's baselines (Sec. 4.2), on the same demonstrations: OpenVLA (full fine-tuning, actions
    # as least-likely tokens, reactive) and ECoT (full fine-tuning, the reasoning in language, then
    # token actions); both decode greedily (``closed_loop.POLICY_SAMPLING``)
    "openvla-style": PolicyRecipe("full", "tokens", lr=3e-4, kinds=("reactive",), new_token_rows=False),
    "ecot-style": PolicyRecipe("full", "tokens", lr=3e-4, new_token_rows=False),
}


#: The command that retrains every shipped policy from nothing.
POLICIES_COMMAND = "make policies"


def train_policy(name: str, root: str | os.PathLike = "runs/policies", progress: bool = True, **changes) -> Path:
    """Train the shipped policy ``name`` (``POLICY_RECIPES``) from nothing, resumably: its
    demonstrations are recorded under ``root/demos_n<N>`` and its run folder is
    ``root/<name>``. ``changes`` override recipe fields (e.g. ``lr=1e-3``; then the run folder is
    ``root/<name>-lr0.001``). Returns the run folder."""
    recipe = lookup(POLICY_RECIPES, name, "policy")
    changes = {k: v for k, v in changes.items() if getattr(recipe, k) != v}  # the recipe's own values name no variant
    if changes:
        recipe = replace(recipe, **changes)
        name = name + "".join(f"-{k}{v:g}" if isinstance(v, float) else f"-{k}{v}" for k, v in sorted(changes.items()))
    root = Path(root)
    dlan = simulated_dlan(
        recipe.n_demos,
        recipe.seed,
        out_dir=root / f"demos_n{recipe.n_demos}_s{recipe.seed}",
        image_size=recipe.image_size,
    )
    return finetune(
        "micro",
        dlan,
        recipe.method,
        recipe.representation,
        recipe.config(),
        recipe.seed,
        out_dir=root / name,
        lr=recipe.lr,
        progress=progress,
    )


def ship_run(run: str | os.PathLike, out: str | os.PathLike, command: str = POLICIES_COMMAND) -> Path:
    """Copy a finished run's config, metrics, codec and adapter (or model) to ``out`` (written whole
    or not at all), with no machine-specific path left in it and the command that remakes it."""
    import shutil

    run, out = Path(run), Path(out)
    if not (run / "DONE").exists():
        raise UserInputError(f"{run} has not finished training (no DONE); run it to the end first")
    with atomic_dir(out) as tmp:
        for name in ("config.json", "metrics.jsonl", "codec.json", "DONE"):
            if (run / name).exists():
                shutil.copy2(run / name, tmp / name)
        for sub in ("adapter", "model"):
            if (run / sub).is_dir():
                shutil.copytree(run / sub, tmp / sub, ignore=shutil.ignore_patterns("README.md"))
        conf = tmp / "adapter" / "adapter_config.json"
        if conf.exists():  # PEFT records the base's absolute path; the run's config names it ('micro')
            data = json.loads(conf.read_text())
            data["base_model_name_or_path"] = run_config(run, needs_base=True)["base"]
            conf.write_text(json.dumps(data, indent=2))
        (tmp / "COMMAND").write_text(f"{command}\n")
    return out


#: Where the shipped, evaluated policies live (one fine-tuning run folder each).
SHIPPED_POLICIES = Path(__file__).resolve().parents[2] / "data_samples" / "policies"


def shipped_policies(root: str | os.PathLike | None = None) -> dict[str, Path]:
    """name -> run folder of every shipped policy under ``root`` (default ``SHIPPED_POLICIES``)."""
    root = Path(root) if root is not None else SHIPPED_POLICIES
    if not root.is_dir():
        return {}
    return {p.name: p for p in sorted(root.iterdir()) if is_run_folder(p)}


def is_run_folder(path: Path) -> bool:
    """Whether ``path`` is a finished fine-tuning run folder: its config and an adapter or a model."""
    return (path / "config.json").is_file() and ((path / "adapter").is_dir() or (path / "model").is_dir())
