"""The tables of closed-loop episode rows (paper Fig. 6-7, App. C.3, C.6): success with 95% Wilson
intervals, per start layout, per language, task decomposition by App. C.3's rules, one-sided Fisher
exact tests between policies, the latency table, and the verifier's agreement with the oracle.

Each function reads the rows ``closed_loop.run_suite`` returns (a DataFrame, one row per episode).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..sim.tasks import OOD_TASKS, get_task, mentions


def decomposition_success(task, text: str | None, target: str | None = None) -> bool:
    """App. C.3: whether a planning text holds the task's required keywords (case-insensitive, with
    the paper's synonyms: eggplant = purple / aubergine, carrot = orange / gajar).

    - eggplant_in_pan_then_fish: 'eggplant', 'pan' and 'fish' all present;
    - pick_up_carrot_multilingual: 'carrot' present;
    - item_above_picture: the trial's target ('carrot' or 'eggplant', ``target``) present;
    - pick_up_carrot, carrot_on_plate (not scored in the paper's Fig. 7): 'carrot' present.
    """
    name = get_task(task).name
    if name == "eggplant_in_pan_then_fish":
        return all(mentions(text, k) for k in ("eggplant", "pan", "fish"))
    if name == "item_above_picture":
        if target not in ("carrot", "eggplant"):
            raise ValueError(f"item_above_picture needs the trial's target ('carrot' or 'eggplant'), got {target!r}")
        return mentions(text, target)
    return mentions(text, "carrot")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% for z = 1.96)."""
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def success_table(df):
    """Per task and policy: n, successes, success rate with its 95% Wilson interval, mean partial credit."""
    import pandas as pd

    out = []
    for (task, pol), g in df.groupby(["task", "policy"], sort=False):
        k, n = int(g["success"].sum()), len(g)
        lo, hi = wilson_interval(k, n)
        out.append(
            {
                "task": task,
                "policy": pol,
                "n": n,
                "successes": k,
                "success_rate": k / n,
                "ci_low": lo,
                "ci_high": hi,
                "mean_score": float(g["score"].mean()),
            }
        )
    return pd.DataFrame(out)


def layout_table(df):
    """Per task, policy and start layout (App. C.1's variant; 'language/variant' for the multilingual
    task): n, successes, success rate with its 95% Wilson interval."""
    import pandas as pd

    out = []
    for (task, pol, var), g in df.groupby(["task", "policy", "variant"], sort=False):
        k, n = int(g["success"].sum()), len(g)
        lo, hi = wilson_interval(k, n)
        out.append(
            {
                "task": task,
                "policy": pol,
                "variant": var,
                "n": n,
                "successes": k,
                "success_rate": k / n,
                "ci_low": lo,
                "ci_high": hi,
            }
        )
    return pd.DataFrame(out)


def decomposition_rows(df):
    """Fig. 7's data: one row per planning episode, with ``decomposed`` by App. C.3's rules."""
    import pandas as pd

    rows = [
        {
            "task": r.task,
            "policy": r.policy,
            "seed": r.seed,
            "target": r.target,
            "variant": r.variant,
            "language": r.variant.split("/")[0] if r.task == "pick_up_carrot_multilingual" else "en",
            "decomposed": decomposition_success(r.task, r.plan_text, r.target),
            "plan_text": r.plan_text,
        }
        for r in df.itertuples()
        if r.planning
    ]
    return pd.DataFrame(
        rows, columns=["task", "policy", "seed", "target", "variant", "language", "decomposed", "plan_text"]
    )


def decomposition_table(df):
    """Per task and planning policy: the share of episodes whose plan passes App. C.3, with a Wilson interval."""
    import pandas as pd

    rows = decomposition_rows(df)
    out = []
    for (task, pol), g in rows.groupby(["task", "policy"], sort=False):
        k, n = int(g["decomposed"].sum()), len(g)
        lo, hi = wilson_interval(k, n)
        out.append({"task": task, "policy": pol, "n": n, "decomposed": k, "rate": k / n, "ci_low": lo, "ci_high": hi})
    return pd.DataFrame(out)


def counts_pivot(table, count: str = "successes", index: str = "policy", columns: str = "task"):
    """A rate table (``success_table``, ``decomposition_table``, ``language_table``) as 'k/n' per
    ``index`` and ``columns``, in the table's order: what a summary prints, so that no number in it is
    typed by hand."""
    cells = table.assign(_cell=table[count].astype(int).astype(str) + "/" + table["n"].astype(int).astype(str))
    return cells.pivot_table(index=index, columns=columns, values="_cell", aggfunc="first", sort=False).fillna("")


def language_table(df):
    """The multilingual task's full success per policy and instruction language (es, zh, hi), with
    95% Wilson intervals: the paper's claim needs every language above zero, not only the pool."""
    import pandas as pd

    ml = df[df.task == "pick_up_carrot_multilingual"]
    out = []
    for (pol, lang), g in ml.groupby([ml.policy, ml.variant.str.split("/").str[0]], sort=False):
        k, n = int(g["success"].sum()), len(g)
        lo, hi = wilson_interval(k, n)
        out.append(
            {
                "policy": pol,
                "language": lang,
                "n": n,
                "successes": k,
                "success_rate": k / n,
                "ci_low": lo,
                "ci_high": hi,
            }
        )
    return pd.DataFrame(out, columns=["policy", "language", "n", "successes", "success_rate", "ci_low", "ci_high"])


def fisher_comparisons(
    df,
    reference: str,
    others: Iterable[str],
    tasks: Iterable[str] | None = None,
    measure: str = "success",
    alpha: float = 0.05,
):
    """Does ``reference`` beat each of ``others`` on each task? A one-sided Fisher exact test per
    (task, other) on the 2x2 table of successes and failures (H1: the reference's rate is higher).

    Args:
        df: the suite's rows (``run_suite``).
        tasks: default: the out-of-distribution tasks (Sec. 4.2's claim).
        measure: 'success' (full success, Fig. 6) or 'decomposed' (App. C.3's rule on the subtask
            list, Fig. 7; planning policies only).
    Returns:
        one row per (task, other): the counts of both, the one-sided p and ``beats`` (p < alpha).
        A policy with no rows for a task is left out.
    """
    import pandas as pd
    from scipy.stats import fisher_exact

    if measure not in ("success", "decomposed"):
        raise ValueError(f"measure must be 'success' or 'decomposed', got {measure!r}")
    rows = decomposition_rows(df) if measure == "decomposed" else df
    if reference not in set(rows.policy):
        raise ValueError(f"no {measure} rows for the reference {reference!r}; have {sorted(set(rows.policy))}")
    out = []
    for task in OOD_TASKS if tasks is None else tasks:
        mine = rows[(rows.task == task) & (rows.policy == reference)][measure]
        for other in others:
            theirs = rows[(rows.task == task) & (rows.policy == other)][measure]
            if not len(mine) or not len(theirs):
                continue
            k, n, j, m = int(mine.sum()), len(mine), int(theirs.sum()), len(theirs)
            _, p = fisher_exact([[k, n - k], [j, m - j]], alternative="greater")
            out.append(
                {
                    "task": task,
                    "measure": measure,
                    "reference": reference,
                    "other": other,
                    "successes": k,
                    "n": n,
                    "other_successes": j,
                    "other_n": m,
                    "rate": k / n,
                    "other_rate": j / m,
                    "p_one_sided": float(p),
                    "beats": bool(p < alpha),
                }
            )
    return pd.DataFrame(
        out,
        columns=[
            "task",
            "measure",
            "reference",
            "other",
            "successes",
            "n",
            "other_successes",
            "other_n",
            "rate",
            "other_rate",
            "p_one_sided",
            "beats",
        ],
    )


def latency_rows(df):
    """One row per inference cycle of the model policies: policy, task, seed, cycle, cycle_s, motion_s, action_s, retries, constrained.
    Episodes stepped in lockstep (``batch_size > 1``) are left out: their cycle times include the
    other episodes' share of each batched call, not what one robot waits."""
    import pandas as pd

    rows = []
    for r in df.itertuples():
        batch = getattr(r, "batch_size", 1)
        if batch == batch and batch is not None and batch > 1:  # NaN or None: a row from before lockstep, one at a time
            continue
        for i, c in enumerate(r.cycle_log):
            rows.append(
                {
                    "policy": r.policy,
                    "task": r.task,
                    "seed": r.seed,
                    "cycle": i,
                    "cycle_s": c["cycle_s"],
                    "motion_s": c["motion_s"],
                    "action_s": c["action_s"],
                    "retries": c["retries"],
                    "fallback": c["fallback"],
                    "constrained": r.constrained,
                }
            )
    return pd.DataFrame(
        rows,
        columns=[
            "policy",
            "task",
            "seed",
            "cycle",
            "cycle_s",
            "motion_s",
            "action_s",
            "retries",
            "fallback",
            "constrained",
        ],
    )


def latency_stats(lat):
    """App. C.6's table per policy (and decoding): N, median, mean, standard deviation, IQR, min, max
    of the cycle time in seconds, and the share of cycles that needed a retry."""
    import pandas as pd

    out = []
    for (pol, con), g in lat.groupby(["policy", "constrained"], sort=False):
        s = g["cycle_s"].to_numpy(float)
        out.append(
            {
                "policy": pol,
                "constrained": bool(con),
                "N": len(s),
                "median_s": np.median(s),
                "mean_s": s.mean(),
                "std_s": s.std(ddof=1) if len(s) > 1 else 0.0,
                "iqr_low_s": np.percentile(s, 25),
                "iqr_high_s": np.percentile(s, 75),
                "min_s": s.min(),
                "max_s": s.max(),
                "retry_share": float((g["retries"] > 0).mean()),
                "fallback_share": float(g["fallback"].mean()),
            }
        )
    return pd.DataFrame(out)


def verifier_agreement(df) -> dict:
    """How often a policy's verifier agreed with the oracle (cycles where both gave a verdict)."""
    out = {}
    for pol, g in df.groupby("policy"):
        pairs = [
            (c["verified"], c["oracle"])
            for log in g["cycle_log"]
            for c in log
            if c.get("verified") is not None and c.get("oracle") is not None
        ]
        if pairs:
            out[pol] = {
                "cycles": len(pairs),
                "agreement": float(np.mean([a == b for a, b in pairs])),
                "said_yes": float(np.mean([a for a, _ in pairs])),
                "oracle_yes": float(np.mean([b for _, b in pairs])),
            }
    return out


def headline_table(success, points, policies=None):
    """The README's results: per policy, the share of MiniBench it keeps and its full successes in and
    out of distribution (``ID_TASKS``, ``OOD_TASKS``), as text ('86.0%', '0/90').

    Args:
        success: ``success_table``'s rows (``task``, ``policy``, ``n``, ``successes``), e.g. notebook 05's
            ``figures/data/fig6_success_rates.csv``.
        points: ``tradeoff.retention_success_points``' rows (``policy``, ``retention``), e.g.
            ``figures/data/05_retention_vs_success.csv``; a policy without one (the expert) reads 'n/a'.
        policies: the rows to show, in this order (default: every policy of ``success``).
    """
    import pandas as pd

    from ..sim.tasks import ID_TASKS, OOD_TASKS

    kept = points.drop_duplicates("policy").set_index("policy")["retention"]
    rows = []
    groups = dict(tuple(success.groupby("policy", sort=False)))
    for policy in groups if policies is None else policies:
        d = groups[policy]
        row = {"policy": policy, "MiniBench kept": f"{kept[policy]:.1%}" if policy in kept.index else "n/a"}
        for split, tasks in (("in distribution", ID_TASKS), ("out of distribution", OOD_TASKS)):
            part = d[d.task.isin(tasks)]
            row[split] = f"{int(part.successes.sum())}/{int(part.n.sum())}"
        rows.append(row)
    return pd.DataFrame(rows)
