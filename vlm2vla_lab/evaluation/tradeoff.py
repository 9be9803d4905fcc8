"""Retention against success: how much of MiniBench a policy keeps beside how often it acts.

``tradeoff_point`` trains one setting of a recipe (resumably), scores it on MiniBench and in closed
loop; ``choose_setting`` picks a setting by a stated rule (``RETENTION_BAR``);
``retention_success_points`` pairs notebook 05's suite with the deployed policies' retention.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..sim.tasks import ID_TASKS, OOD_TASKS
from .closed_loop import resolve_policy, run_suite
from .tables import wilson_interval

#: The tasks of Fig. 6 that need no language or knowledge beyond the robot data (the long-horizon
#: eggplant task is marked borderline in sim.tasks).
#: What a deployed policy must keep of its base on MiniBench: overall, and in every category.
RETENTION_BAR = {"overall": 0.85, "category": 0.70}


def tradeoff_point(
    name: str,
    run: str | os.PathLike,
    tasks=ID_TASKS,
    trials: int = 30,
    seed: int = 1000,
    out_dir: str | os.PathLike | None = None,
    benchmark=None,
    progress: bool = True,
) -> dict:
    """One point of the retention-success trade-off for the run of one setting: its MiniBench
    retention (overall and the lowest category) and its pooled closed-loop full success on
    ``tasks`` (``trials`` episodes each from seed ``seed``, with a 95% Wilson interval), per task too.
    With ``out_dir`` the episode rows are cached there (``<name>.jsonl``) and resumed."""
    from .vqa import policy_retention

    table, _ = policy_retention({name: run}, benchmark=benchmark)
    factory = resolve_policy(str(run))[1]
    out = Path(out_dir) / f"{name}.jsonl" if out_dir is not None else None
    rows = run_suite({name: factory}, list(tasks), trials=trials, seed=seed, out=out, progress=progress)
    k, n = int(rows["success"].sum()), len(rows)
    lo, hi = wilson_interval(k, n)
    point = {
        "setting": name,
        "retention": float(table.retention.loc[name, "overall"]),
        "min_category_retention": float(table.retention.loc[name].drop("overall").min()),
        "success": k / n,
        "ci_low": lo,
        "ci_high": hi,
        "n": n,
    }
    for task, g in rows.groupby("task", sort=False):
        point[f"success: {task}"] = float(g["success"].mean())
    return point


def merge_points(earlier, new):
    """The trade-off table after new points: ``earlier``'s rows for other learning rates, then
    ``new``, highest rate first (a rerun of one rate replaces its row)."""
    import pandas as pd

    if "lr" not in earlier.columns or "lr" not in new.columns:
        raise ValueError(f"both tables need an 'lr' column, got {list(earlier.columns)} and {list(new.columns)}")
    kept = earlier[~earlier["lr"].isin(new["lr"])]
    return pd.concat([kept, new], ignore_index=True).sort_values("lr", ascending=False, ignore_index=True)


def choose_setting(points, bar: dict = RETENTION_BAR) -> str:
    """The stated rule for picking a fine-tuning setting (learning rate, rank): among the settings
    that keep the base (``bar``: overall and every category), the one with the highest closed-loop
    success; if none keeps it, the one that keeps the most (retention is the paper's claim; success
    alone, like robot loss alone, would pick the setting that forgets). Ties go to the first row."""
    kept = points[(points["retention"] >= bar["overall"]) & (points["min_category_retention"] >= bar["category"])]
    if len(kept):
        return str(kept.loc[kept["success"].idxmax(), "setting"])
    return str(points.loc[points["retention"].idxmax(), "setting"])


def retention_success_points(retention_long, episodes, names: dict) -> "pd.DataFrame":  # noqa: F821
    """One row per policy: its MiniBench retention (overall accuracy over the base's, from
    ``vqa.policy_retention``'s long scores, the base named 'base') and its closed-loop full success pooled
    over the in-distribution tasks and over the out-of-distribution ones (``episodes``: the suite's
    rows), each with its 95% Wilson interval.

    Args:
        names: the policy's name in ``retention_long`` -> its name in ``episodes``.
    Returns:
        columns policy, retention, split ('in distribution' / 'out of distribution'), n, successes,
        success, ci_low, ci_high.
    """
    import pandas as pd

    overall = retention_long[retention_long.category == "overall"].set_index("model")["accuracy"]
    if "base" not in overall:
        raise ValueError("retention_long needs the base's rows, named 'base' (vqa.policy_retention's long scores)")
    rows = []
    for model, pol in names.items():
        if model not in overall or pol not in set(episodes.policy):
            continue
        mine = episodes[episodes.policy == pol]
        for split, tasks in (("in distribution", ID_TASKS), ("out of distribution", OOD_TASKS)):
            ok = mine[mine.task.isin(tasks)]["success"]
            k, n = int(ok.sum()), len(ok)
            lo, hi = wilson_interval(k, n)
            rows.append(
                {
                    "policy": pol,
                    "retention": float(overall[model] / overall["base"]),
                    "split": split,
                    "n": n,
                    "successes": k,
                    "success": k / n if n else float("nan"),
                    "ci_low": lo,
                    "ci_high": hi,
                }
            )
    return pd.DataFrame(rows)
