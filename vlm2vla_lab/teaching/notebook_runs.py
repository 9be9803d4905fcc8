"""The runs and tables the notebooks show, by the notebooks' own names: notebook 03's table of its
four variants (``variant_table``), notebook 05's policy runs (``policy_runs``), its summary of them
(``run_summary``), its names for the shipped policies (``SUITE_NAMES``) and its suite of policy
factories (``suite_policies``). The library below names runs and policies by their shipped names;
the display names are the notebooks'."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

from ..evaluation.closed_loop import make_policy
from ..policy.generation import GREEDY
from ..policy.verifiers import OracleVerifier
from ..training.config import PRESETS
from ..training.recipes import (
    POLICY_RECIPES,
    VARIANTS,
    compare_variants,
    shipped_policies,
    simulated_dlan,
    train_policy,
    train_reactive,
)
from ..training.runs import adapter_bytes, read_run_metrics, run_config

# --- notebook 03 ---------------------------------------------------------------------------------


def variant_table(runs: dict, best: dict):
    """Notebook 03's two tables of ``compare_variants``' runs: the training-loss curves (``variant``,
    ``step``, ``loss``) and one row per variant with its rate, steps, validation loss, the held-out
    chunks' quality at the end (format-valid share, displacement error in cm, gripper accuracy) and
    the LoRA adapter's size in MB (NaN for full fine-tuning)."""
    import pandas as pd

    curves, quality = [], []
    for (method, rep), run in runs.items():
        logs, actions = read_run_metrics(run)
        name = VARIANTS[method, rep]
        curves.append(logs.assign(variant=name)[["variant", "step", "loss"]])
        done, last = json.loads((Path(run) / "DONE").read_text()), actions.iloc[-1]
        quality.append(
            {
                "variant": name,
                "lr": best[method, rep],
                "steps": done["steps"],
                "val_loss": done["val_loss"],
                "format_valid": last["valid"],
                "displacement_mae_cm": 100 * last["mae"],
                "gripper_correct": last["gripper"],
                "adapter_MB": adapter_bytes(run) / 1e6 if method == "lora" else float("nan"),
            }
        )
    return pd.concat(curves, ignore_index=True), pd.DataFrame(quality)


# --- notebook 05 ---------------------------------------------------------------------------------


def policy_runs(
    preset: str,
    root: str | os.PathLike = "runs",
    seed: int = 0,
    n_demos: int = 4,
    retrain: bool = False,
    progress: bool = False,
) -> dict[str, Path]:
    """The run folder of each of ``POLICY_RECIPES``, as notebook 05 evaluates them: in the ``quick``
    preset a few optimiser steps of each recipe on ``n_demos`` demonstrations (the code path, not a
    policy; its runs under ``root/variants``, where notebooks 03 and 04 keep theirs, so that the CLI's
    ``runs/finetune`` is never one of them); otherwise the shipped policies (``shipped_policies``),
    trained here from nothing under ``root/policies`` when ``retrain`` or when one is not shipped
    (hours on a CPU, resumable)."""
    root = Path(root)
    shipped = shipped_policies()
    if preset == "quick":
        cfg = PRESETS["quick"]
        dlan = simulated_dlan(n_demos, seed, out_dir=root / "demos_quick")
        work = root / "variants"  # notebooks 03 and 04's folder, never the CLI's runs/finetune
        variants, _, _ = compare_variants(
            "micro",
            dlan,
            cfg,
            seed,
            root=work,
            variants=[("lora", "language"), ("lora", "tokens"), ("full", "tokens")],
            progress=progress,
        )
        return {
            "vlm2vla": variants["lora", "language"],
            "vlm2vla-at": variants["lora", "tokens"],
            "reactive": train_reactive("micro", dlan, cfg, seed, root=work, progress=progress),
            "openvla-style": train_reactive(
                "micro", dlan, cfg, seed, root=work, progress=progress, representation="tokens"
            ),
            "ecot-style": variants["full", "tokens"],
        }
    if retrain or any(name not in shipped for name in POLICY_RECIPES):
        return {name: train_policy(name, root / "policies", progress=progress) for name in POLICY_RECIPES}
    return {name: shipped[name] for name in POLICY_RECIPES}


def run_summary(runs: dict):
    """One row per run folder (name -> folder): its method, representation, learning rate, number of
    training demonstrations, and the held-out chunks' quality at the end of training."""
    import pandas as pd

    rows = []
    for name, run in runs.items():
        config = run_config(run)
        _, quality = read_run_metrics(run)
        last = quality.iloc[-1] if len(quality) else {}
        rows.append(
            {
                "policy": name,
                "method": config["method"],
                "representation": config["representation"],
                "lr": config["lr"],
                "demonstrations": len(config["train_trajectories"]),
                **{f"held-out {k}": float(last[k]) for k in ("valid", "mae", "gripper") if k in last},
                "run": str(run),
            }
        )
    return pd.DataFrame(rows)


#: Notebook 05's names for the shipped policies, in its tables and figures.
SUITE_NAMES = {
    "vlm2vla": "VLM2VLA (constrained)",
    "vlm2vla-at": "VLM2VLA-AT (constrained)",
    "openvla-style": "OpenVLA-style",
    "ecot-style": "ECoT-style",
    "reactive": "reactive (full FT, constrained)",
}


def suite_policies(runs: dict) -> tuple[dict, dict]:
    """Notebook 05's suite: ``(constrained, unconstrained)``, each ``table name -> make_policy factory``.

    ``runs`` maps each shipped name (``SUITE_NAMES``) to its run folder. The hierarchical policies ask the
    simulator's oracle whether a subtask is done (App. C.5's verifier, swapped for the ground truth);
    the OpenVLA- and ECoT-style baselines decode greedily (Sec. 4.2); every learned policy decodes under
    its grammar, and VLM2VLA once more without it (its latency and retries). The expert and a random
    policy bound the table from above and below.
    """
    oracle = OracleVerifier()

    def hierarchical(name, **kw):
        return functools.partial(make_policy, "hierarchical", run=str(runs[name]), verifier=oracle, **kw)

    def reactive(name, **kw):
        return functools.partial(make_policy, "reactive", run=str(runs[name]), constrained=True, **kw)

    constrained = {
        SUITE_NAMES["vlm2vla"]: hierarchical("vlm2vla", constrained=True),
        SUITE_NAMES["vlm2vla-at"]: hierarchical("vlm2vla-at", constrained=True),
        SUITE_NAMES["openvla-style"]: reactive("openvla-style", sampling=GREEDY),
        SUITE_NAMES["ecot-style"]: hierarchical("ecot-style", constrained=True, sampling=GREEDY),
        SUITE_NAMES["reactive"]: reactive("reactive"),
        "expert": functools.partial(make_policy, "expert"),
        "random": functools.partial(make_policy, "random"),
    }
    return constrained, {"VLM2VLA (unconstrained)": hierarchical("vlm2vla")}
