"""Figures, each written from a data file that sits beside it in ``figures/``.

Every ``plot_*`` function takes plain data (a trajectory, action rows) and returns a matplotlib
figure; ``save_figure`` writes the image and its data (CSV or JSON) together, so a figure can be
regenerated from its data without rerunning the experiment.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

AXIS_LABELS = ("dx (forward +)", "dy (left +)", "dz (up +)", "gripper (1 open)")
_SHORT_LABELS = ("dx [cm]", "dy [cm]", "dz [cm]", "gripper")
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#7f7f7f")


def figures_dir(default: str | os.PathLike = "figures", preset: str | None = None) -> Path:
    """Where figures go: ``$VLM2VLA_FIGURES_DIR`` if set (tests point it at a temporary folder), else ``default``.

    A ``default`` named ``figures`` is the gallery's folder, which holds the ``teach`` preset's
    figures: in any other preset they go to ``build/figures-<preset>`` beside it instead, as ``make
    figures`` does. The preset is ``preset`` (a notebook passes its ``PRESET``, which papermill's
    ``-p PRESET`` may have set), else ``$VLM2VLA_PRESET`` (as in a notebook opened with ``make lab
    PRESET=quick``), else ``teach``.
    """
    env = os.environ.get("VLM2VLA_FIGURES_DIR")
    if env:
        path = Path(env)
    elif Path(default).name == "figures":
        from .notebooks import check_preset, figures_dir_for
        from .notebooks import preset as preset_from_env

        path = figures_dir_for(check_preset(preset) if preset is not None else preset_from_env(), Path(default).parent)
    else:
        path = Path(default)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _style():
    import matplotlib

    matplotlib.rcParams.update(
        {
            "figure.dpi": 110,
            "axes.spines.top": False,
            "axes.spines.right": False,
            "axes.grid": True,
            "grid.alpha": 0.3,
            "font.size": 9,
        }
    )


def save_figure(fig, name: str, data, out_dir: str | os.PathLike | None = None) -> Path:
    """Write ``<figures>/<name>.png`` and the data behind it to ``<figures>/data/``: ``<name>.csv``
    for a DataFrame (``save_data``), else ``<name>.json``. Returns the image path."""
    out = Path(out_dir) if out_dir is not None else figures_dir()
    out.mkdir(parents=True, exist_ok=True)
    image = out / f"{name}.png"
    fig.savefig(image, bbox_inches="tight")
    if hasattr(data, "to_csv"):
        save_data(data, name, out)
    else:
        (out / "data").mkdir(exist_ok=True)
        (out / "data" / f"{name}.json").write_text(
            json.dumps(data, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
        )
    return image


def save_data(df, name: str, out_dir: str | os.PathLike | None = None) -> Path:
    """Write a table behind a figure or a paper table to ``<figures>/data/<name>.csv`` (list cells as JSON)."""
    out = (Path(out_dir) if out_dir is not None else figures_dir()) / "data"
    out.mkdir(parents=True, exist_ok=True)
    df = df.copy()
    for col in df.columns:
        if df[col].map(lambda v: isinstance(v, (list, tuple))).any():
            df[col] = df[col].map(lambda v: json.dumps(list(v)) if isinstance(v, (list, tuple)) else v)
    path = out / f"{name}.csv"
    df.to_csv(path, index=False)
    return path


def plot_actions(actions, boundaries=(), labels=(), title: str = ""):
    """The logged actions per axis over time, with step boundaries as vertical lines.

    Args:
        actions: (T, 4) rows [dx, dy, dz, gripper] (metres; +x forward, +y left, +z up; 1 open).
        boundaries: start indices of the steps; each step's number is written above it.
        labels: one step description per boundary, listed beside the plot.
    """
    import matplotlib.pyplot as plt

    _style()
    a = np.asarray(actions, dtype=float)
    fig, axes = plt.subplots(4, 1, figsize=(8.5, 5.0), sharex=True)
    t = np.arange(len(a))
    ends = list(boundaries[1:]) + [len(a)]
    for k, ax in enumerate(axes):
        scale = 100.0 if k < 3 else 1.0  # centimetres read better than metres
        ax.step(t, a[:, k] * scale, where="post", color=PALETTE[k])
        ax.set_ylabel(_SHORT_LABELS[k], fontsize=8)
        for i, b in enumerate(boundaries):
            ax.axvline(b, color="k", lw=0.7, alpha=0.5, ls="--")
            if k == 0:
                ax.annotate(
                    str(i),
                    ((b + ends[i]) / 2, 1.03),
                    xycoords=("data", "axes fraction"),
                    fontsize=8,
                    ha="center",
                    weight="bold",
                )
    if labels:
        legend = "\n".join(f"{i}: {lab}" for i, lab in enumerate(labels))
        fig.text(1.0, 0.5, legend, fontsize=8, va="center", ha="left", family="monospace")
    axes[-1].set_xlabel("timestep t  (+x forward, +y left, +z up; gripper 1 open, 0 closed)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_merge(raw, cap: float | None = None, title: str = "Merging raw actions into chunks (App. A.2)"):
    """Cumulative xyz displacement of raw actions and of their merged chunk (same end point, fewer, larger steps).

    Each merged action is drawn at the raw index where its span ends.
    """
    import matplotlib.pyplot as plt

    from ..core.actions import MERGE_CAP, merge_chunk, merge_spans

    _style()
    cap = MERGE_CAP if cap is None else cap
    raw = np.asarray(raw, float)
    spans = merge_spans(raw, cap)
    merged = np.asarray(merge_chunk(raw, cap), float)
    fig, axes = plt.subplots(1, 3, figsize=(9, 2.8))
    xs = [0] + [e for _, e in spans]
    for k, ax in enumerate(axes):
        ax.plot(
            np.arange(len(raw) + 1),
            np.r_[0, np.cumsum(raw[:, k])] * 100,
            "o-",
            ms=3,
            color=PALETTE[k],
            alpha=0.5,
            label=f"raw ({len(raw)})",
        )
        ax.plot(xs, np.r_[0, np.cumsum(merged[:, k])] * 100, "s--", ms=5, color="k", label=f"merged ({len(merged)})")
        ax.set_title(AXIS_LABELS[k], fontsize=9)
        ax.set_xlabel("raw action index")
        if k == 0:
            ax.set_ylabel("cumulative [cm]")
            ax.legend(fontsize=7)
    fig.suptitle(title + f", cap {cap * 100:g} cm")
    fig.tight_layout()
    return fig


def plot_frames(frames, titles=(), ncols: int | None = None, size: float = 1.6):
    """A strip of observations with optional titles (e.g. o_i with its subtask)."""
    import matplotlib.pyplot as plt

    _style()
    n = len(frames)
    ncols = ncols or n
    nrows = int(np.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(size * ncols, size * nrows + 0.4), squeeze=False)
    for i, ax in enumerate(axes.flat):
        ax.axis("off")
        if i < n:
            ax.imshow(frames[i])
            if i < len(titles):
                ax.set_title(titles[i], fontsize=7)
    fig.tight_layout()
    return fig


def plot_success_rates(
    df, x: str = "task", y: str = "success", hue: str | None = None, title: str = "", ylabel: str = "full success rate"
):
    """Bars of mean success (with 95% bootstrap intervals) per ``x`` (and ``hue``), from one row per episode."""
    import matplotlib.pyplot as plt
    import seaborn as sns

    _style()
    fig, ax = plt.subplots(
        figsize=(max(4.5, 1.1 * df[x].nunique() * (1 if hue is None else df[hue].nunique() ** 0.5)), 3)
    )
    style = {"hue": hue} if hue else {"color": PALETTE[0]}
    sns.barplot(data=df, x=x, y=y, ax=ax, errorbar=("ci", 95), seed=0, **style)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel(ylabel)
    ax.set_xlabel("")
    ax.tick_params(axis="x", rotation=20)
    for lab in ax.get_xticklabels():
        lab.set_ha("right")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


#: One colour per policy in every figure (Fig. 6, Fig. 7); other names take the unused tab10 colours.
POLICY_COLOURS = {
    "VLM2VLA (constrained)": "C0",
    "VLM2VLA-AT (constrained)": "C1",
    "reactive (full FT, constrained)": "C2",
    "expert": "C3",
    "random": "C4",
    "VLM2VLA (unconstrained)": "C5",
    "OpenVLA-style": "C6",
    "ECoT-style": "C8",
}


def plot_rates(
    table,
    value: str = "success_rate",
    low: str = "ci_low",
    high: str = "ci_high",
    x: str = "task",
    hue: str = "policy",
    title: str = "",
    ylabel: str = "full success rate",
    points: str | None = None,
):
    """Grouped bars of a rate per ``x`` and ``hue`` from a summary table (``tables.success_table``),
    with its interval (Wilson, from ``low`` / ``high``) as error bars and, with ``points``, a second
    value (e.g. the partial-credit mean) as a dot on each bar."""
    import matplotlib.pyplot as plt

    _style()
    xs = list(dict.fromkeys(table[x]))
    hues = list(dict.fromkeys(table[hue]))
    width = 0.8 / len(hues)
    spare = iter([f"C{k}" for k in range(10) if f"C{k}" not in POLICY_COLOURS.values()] * 10)
    colour = {h: POLICY_COLOURS.get(h) or next(spare) for h in hues}
    fig, ax = plt.subplots(figsize=(max(5.0, 1.5 * len(xs) * max(1.0, len(hues) / 4)), 3.2))
    for j, h in enumerate(hues):
        sub = table[table[hue] == h].set_index(x).reindex(xs)
        pos = np.arange(len(xs)) - 0.4 + width * (j + 0.5)
        v = sub[value].to_numpy(float)
        err = np.clip(
            np.vstack([v - sub[low].to_numpy(float), sub[high].to_numpy(float) - v]), 0, None
        )  # float noise at 0 and 1
        ax.bar(pos, v, width, yerr=err, capsize=2, color=colour[h], label=h, error_kw={"lw": 0.8})
        if points:
            ax.plot(
                pos,
                sub[points].to_numpy(float),
                "o",
                ms=3,
                color="black",
                label="partial credit (mean)" if j == 0 else None,
            )
    ax.set_xticks(np.arange(len(xs)), [t.replace("_", " ") for t in xs], rotation=15, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)  # outside: never over a bar
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def plot_retention(retention, threshold: float | None = 0.85, title: str = "Retention relative to the base model"):
    """Grouped bars of retention (score / base score) per benchmark, one bar per model row."""
    _style()
    ax = (retention.T * 100).plot.bar(figsize=(8, 3), rot=30, color=PALETTE[: len(retention)])
    if threshold is not None:
        ax.axhline(threshold * 100, color="k", ls="--", lw=0.8)
        ax.annotate(f"{threshold:.0%}", (len(retention.columns) - 0.5, threshold * 100 + 2), fontsize=8, ha="right")
    ax.set_ylabel("retention [%]")
    ax.set_title(title)
    for lab in ax.get_xticklabels():
        lab.set_ha("right")
    ax.figure.tight_layout()
    return ax.figure


def plot_logprobs(df, title: str = "Log-probability of the same action chunks, before fine-tuning (Fig. 3)"):
    """Fig. 3: per model (rows), the distribution of the mean log-prob per token and of the sequence
    log-prob (columns), one colour per representation; dashed lines mark each representation's mean.
    ``df``: ``logprobs.score_representations``' long table (several models may be concatenated)."""
    import matplotlib.pyplot as plt
    import seaborn as sns

    _style()
    models = list(dict.fromkeys(df["model"]))
    reps = list(dict.fromkeys(df["representation"]))
    colours = dict(zip(reps, PALETTE))
    fig, axes = plt.subplots(len(models), 2, figsize=(9, 2.6 * len(models)), squeeze=False)
    for r, m in enumerate(models):
        sub = df[df["model"] == m]
        for c, (col, label) in enumerate(
            (("logprob_per_token", "mean log-prob per token [nats]"), ("logprob_sum", "sequence log-prob [nats]"))
        ):
            ax = axes[r, c]
            sns.histplot(
                data=sub,
                x=col,
                hue="representation",
                hue_order=reps,
                palette=colours,
                stat="density",
                common_norm=False,
                element="step",
                kde=sub.groupby("representation")[col].nunique().min() > 1,
                ax=ax,
                legend=(r == 0 and c == 0),
            )
            for rep in reps:
                ax.axvline(sub.loc[sub["representation"] == rep, col].mean(), color=colours[rep], ls="--", lw=0.9)
            ax.set_xlabel(label)
            ax.set_title(m, fontsize=9, loc="left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


#: The policy diagnostic's teacher-forced metrics shown as bars (all in [0, 1]) and their labels.
DIAGNOSTIC_BARS = {
    "subtasks_exact": "subtask list exact",
    "subtasks_prefix": "subtask list prefix",
    "subtasks_p": "subtasks: p(true token)",
    "plan_direction": "plan direction (3 axes)",
    "plan_objects": "plan names the objects",
    "plan_p": "plan: p(true token)",
    "chunk_parsed": "chunk parses",
    "chunk_gripper": "chunk gripper",
    "chunk_p": "chunk: p(true token)",
}


def plot_policy_diagnostic(table, title: str = "Which stage limits the policy?"):
    """Two panels from ``diagnose.PolicyDiagnostic.table``: teacher-forced accuracy per stage
    (bars per task; the chunk's displacement error in cm is written under each task), and
    closed-loop success per rung, from the policy as deployed to the expert (one line per task,
    the limiting stage named in the legend)."""
    import matplotlib.pyplot as plt

    from ..evaluation.diagnose import RUNGS

    _style()
    tasks = list(table["task"])
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 3.8), gridspec_kw={"width_ratios": [1.6, 1]})
    metrics = [m for m in DIAGNOSTIC_BARS if m in table]
    width = 0.8 / max(1, len(metrics))
    for j, m in enumerate(metrics):
        pos = np.arange(len(tasks)) - 0.4 + width * (j + 0.5)
        a.bar(pos, table[m].to_numpy(float), width, label=DIAGNOSTIC_BARS[m], color=f"C{j}")
    err = table["chunk_error_cm"].to_numpy(float) if "chunk_error_cm" in table else np.full(len(tasks), np.nan)
    a.set_xticks(
        np.arange(len(tasks)),
        [f"{t.replace('_', ' ')}\n(chunk error {e:.1f} cm)" for t, e in zip(tasks, err)],
        rotation=15,
        ha="right",
        fontsize=7,
    )
    a.set_ylim(0, 1.05)
    a.set_ylabel("teacher-forced accuracy")
    a.set_title("Each stage given the true inputs (held-out expert states)", fontsize=9)
    a.legend(
        fontsize=6, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.3), frameon=False
    )  # below: never over a bar
    rungs = [r for r in RUNGS if f"success: {r}" in table]
    for k, row in table.reset_index(drop=True).iterrows():
        b.plot(
            np.arange(len(rungs)) + 0.04 * (k - 1),
            [row[f"success: {r}"] for r in rungs],
            "o-",
            color=f"C{k % 10}",  # nudged: equal lines stay visible
            label=f"{row['task'].replace('_', ' ')} (limits: {row['limiting']})",
        )
    b.set_xticks(range(len(rungs)), rungs, rotation=20, ha="right", fontsize=7)
    b.set_ylim(-0.03, 1.05)
    b.set_ylabel("closed-loop success")
    b.set_title("Oracle stages swapped in, left to right", fontsize=9)
    b.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.3), frameon=False)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_tradeoff(
    points,
    x: str = "retention",
    y: str = "success",
    label: str = "setting",
    low: str = "ci_low",
    high: str = "ci_high",
    x_target: float | None = 0.85,
    y_target: float | None = None,
    title: str = "MiniBench retention against closed-loop success",
):
    """One point per policy setting: what it keeps of the base (``x``, a fraction) against what it
    does in closed loop (``y``, a success rate, with its Wilson interval ``low``..``high`` if given),
    each point labelled with ``label``. Dashed lines mark the targets."""
    import matplotlib.pyplot as plt

    _style()
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for i, (_, r) in enumerate(points.iterrows()):
        colour = PALETTE[i % len(PALETTE)]
        yerr = None
        if low in points and high in points:
            yerr = [[100 * (r[y] - r[low])], [100 * (r[high] - r[y])]]
        ax.errorbar(100 * r[x], 100 * r[y], yerr=yerr, fmt="o", color=colour, capsize=3)
        ax.annotate(
            str(r[label]), (100 * r[x], 100 * r[y]), textcoords="offset points", xytext=(6, 4), fontsize=8, color=colour
        )
    if x_target is not None:
        ax.axvline(100 * x_target, color="k", ls="--", lw=0.8)
    if y_target is not None:
        ax.axhline(100 * y_target, color="k", ls="--", lw=0.8)
    ax.set_xlim(0, 105)
    ax.set_ylim(-3, 103)
    ax.set_xlabel("MiniBench retention [% of the base]")
    ax.set_ylabel("closed-loop full success [%]")
    ax.set_title(title)
    fig.tight_layout()
    return fig


def plot_vision_probe(
    table, tolerance_cm: float | None = None, title: str = "What the frozen image tokens tell about where things are"
):
    """The perception probe (``vision_probe.vision_probe``): one bar per reader for each quantity, its
    held-out error in cm, with the carrot's measured capture radius as a dashed line."""
    import matplotlib.pyplot as plt

    from ..pretraining.vision_probe import CAPTURE_RADIUS_CM, QUANTITIES, READERS

    _style()
    tolerance_cm = CAPTURE_RADIUS_CM if tolerance_cm is None else tolerance_cm
    readers = [r for r in READERS if r in set(table["reader"])]
    quantities = [q for q in QUANTITIES if q in set(table["quantity"])]
    fig, ax = plt.subplots(figsize=(7.0, 3.4))
    width = 0.8 / len(readers)
    colours = list(PALETTE) + ["#9467bd", "#8c564b"]
    for j, reader in enumerate(readers):
        values = [table[(table["quantity"] == q) & (table["reader"] == reader)]["error_cm"].item() for q in quantities]
        xs = np.arange(len(quantities)) + (j - (len(readers) - 1) / 2) * width
        ax.bar(xs, values, width, color=colours[j % len(colours)], label=reader, zorder=2)
        for x, v in zip(xs, values):
            ax.text(x, v + 0.2, f"{v:.1f}", ha="center", va="bottom", fontsize=7)
    ax.axhline(tolerance_cm, color="k", ls="--", lw=0.8)
    ax.text(
        -0.45, tolerance_cm + 0.2, f"the carrot's capture radius {tolerance_cm} cm", ha="left", va="bottom", fontsize=7
    )
    ax.set_xticks(np.arange(len(quantities)), quantities)
    ax.set_ylabel("held-out error [cm]")
    ax.set_title(title)
    ax.legend(fontsize=7, frameon=False, loc="upper right")
    fig.tight_layout()
    return fig


def plot_retention_success(
    points, x_target: float | None = 0.85, title: str = "What a policy keeps against what it does"
):
    """MiniBench retention (x) against closed-loop full success (y), in distribution and out of
    distribution side by side, one point per policy (``tradeoff.retention_success_points``), with the
    success's Wilson interval; the dashed line is the 85% retention bar."""
    import matplotlib.pyplot as plt

    _style()
    splits = list(dict.fromkeys(points["split"]))
    fig, axes = plt.subplots(1, len(splits), figsize=(4.4 * len(splits) + 1.8, 3.6), sharey=True, squeeze=False)
    spare = iter([f"C{k}" for k in range(10) if f"C{k}" not in POLICY_COLOURS.values()] * 10)
    colour = {p: POLICY_COLOURS.get(p) or next(spare) for p in dict.fromkeys(points["policy"])}
    for ax, split in zip(axes[0], splits):
        sub = points[points.split == split]
        for r in sub.itertuples():
            ax.errorbar(
                100 * r.retention,
                100 * r.success,
                yerr=[[max(0.0, 100 * (r.success - r.ci_low))], [max(0.0, 100 * (r.ci_high - r.success))]],
                fmt="o",
                color=colour[r.policy],
                capsize=3,
                label=r.policy,
            )
        if x_target is not None:
            ax.axvline(100 * x_target, color="k", ls="--", lw=0.8)
        ax.set_xlim(0, 105)
        ax.set_ylim(-3, 103)
        ax.set_xlabel("MiniBench retention [% of the base]")
        ax.set_title(f"{split} (n = {int(sub.n.max()) if len(sub) else 0} per policy)", fontsize=9)
    axes[0][0].set_ylabel("closed-loop full success [%]")
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_transfer_ladder(table, title: str = "The transfer ladder: from what the base knows to what the policy does"):
    """One panel per out-of-distribution task: the rate of each link of the chain
    (``transfer.STAGES``) per policy, with Wilson intervals; the base's own knowledge is the first bar.
    Rows of the diagnostic ``transfer.OWN_ANSWER`` (``own_answer_decompositions``), when the table holds
    them, are drawn as hatched outlines behind the policy's 'decomposes' bar."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from ..evaluation.transfer import OWN_ANSWER, STAGES

    _style()
    tasks = list(dict.fromkeys(table["task"]))
    policies = [p for p in dict.fromkeys(table["policy"]) if p != "base"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.6 * len(tasks) + 1.8, 3.4), sharey=True, squeeze=False)
    spare = iter([f"C{k}" for k in range(10) if f"C{k}" not in POLICY_COLOURS.values()] * 10)
    colour = {p: POLICY_COLOURS.get(p) or next(spare) for p in policies}
    width = 0.8 / max(1, len(policies))
    for ax, task in zip(axes[0], tasks):
        sub = table[table.task == task]
        base = sub[sub.policy == "base"]
        if len(base):
            r = base.iloc[0]
            ax.bar(
                0,
                r.rate,
                0.8,
                yerr=[[max(0.0, r.rate - r.ci_low)], [max(0.0, r.ci_high - r.rate)]],
                color="0.6",
                capsize=2,
                label="base",
                error_kw={"lw": 0.8},
            )  # clipped: float noise at 0 and 1
        for j, pol in enumerate(policies):
            mine = sub[sub.policy == pol].set_index("stage").reindex(STAGES[1:])
            pos = np.arange(1, len(STAGES)) - 0.4 + width * (j + 0.5)
            v = mine["rate"].to_numpy(float)
            err = np.clip(np.vstack([v - mine["ci_low"].to_numpy(float), mine["ci_high"].to_numpy(float) - v]), 0, None)
            ax.bar(pos, v, width, yerr=err, color=colour[pol], capsize=2, label=pol, error_kw={"lw": 0.8})
            own = sub[(sub.policy == pol) & (sub.stage == OWN_ANSWER)]
            if len(own):
                ax.bar(
                    pos[STAGES.index("decomposes") - 1],
                    float(own.rate.iloc[0]),
                    width,
                    fill=False,
                    edgecolor=colour[pol],
                    hatch="///",
                    lw=0.8,
                    zorder=0.5,
                )
        ax.set_xticks(
            np.arange(len(STAGES)),
            [s.replace(" given", "\ngiven") for s in STAGES],
            rotation=30,
            ha="right",
            fontsize=7,
        )
        ax.set_ylim(0, 1.05)
        lo, hi = int(sub.n.min()), int(sub.n.max())
        ax.set_title(
            f"{task.replace('_', ' ')} (n = {hi})"
            if lo == hi
            else f"{task.replace('_', ' ')} (n = {lo} to {hi} per link)",
            fontsize=9,
        )
    axes[0][0].set_ylabel("rate")
    handles, labels = axes[0][0].get_legend_handles_labels()
    if (table.stage == OWN_ANSWER).any():
        handles.append(Patch(fill=False, edgecolor="0.3", hatch="///", lw=0.8))
        labels.append("hatched: decomposes from\nits own answer (diagnostic)")
    axes[0][-1].legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_batch_speed(table, title: str = "Closed-loop evaluation: episodes in lockstep"):
    """Episodes per second against the number of episodes stepped in lockstep (``batch_size``, 1: one
    at a time), one line per policy, from ``benchmarks/bench_batched_eval.py``'s table."""
    import matplotlib.pyplot as plt

    _style()
    fig, ax = plt.subplots(figsize=(5.0, 3.2))
    for k, (pol, g) in enumerate(table.groupby("policy", sort=False)):
        g = g.sort_values("batch_size")
        ax.plot(
            g["batch_size"],
            g["episodes_per_s"],
            "o-",
            color=POLICY_COLOURS.get(pol, PALETTE[k % len(PALETTE)]),
            label=pol,
        )
        for r in g.itertuples():
            ax.annotate(
                f"{r.speedup:.1f}x",
                (r.batch_size, r.episodes_per_s),
                textcoords="offset points",
                xytext=(4, -10),
                fontsize=7,
            )
    ax.set_xscale("log", base=2)
    sizes = sorted(set(int(b) for b in table["batch_size"]))
    ax.set_xticks(sizes, [str(b) for b in sizes])
    ax.minorticks_off()
    ax.set_xlabel("episodes in lockstep (batch size)")
    ax.set_ylabel("episodes / s")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, frameon=False)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_ladder(df, ax=None):
    """Held-out accuracy against steps, one line per rung (and line style per family); chance dashed."""
    import matplotlib.pyplot as plt

    from ..pretraining.ladder import RUNGS

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.2))
    styles = ["-", "--", ":", "-."]
    for f, fam in enumerate(sorted(df.family.unique())):
        for r, rung in enumerate([x for x in RUNGS if x in set(df.rung)]):
            d = df[(df.rung == rung) & (df.family == fam)]
            ax.plot(d.step, d.accuracy, styles[f % 4], color=PALETTE[r % len(PALETTE)], label=f"{rung} · {fam}")
    ax.axhline(0.5, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("training step (batch of 32)")
    ax.set_ylabel("held-out accuracy")
    ax.set_ylim(0.3, 1.02)
    ax.legend(fontsize=7, ncol=2)
    return ax
