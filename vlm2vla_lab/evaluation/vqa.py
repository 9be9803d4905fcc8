"""VQA retention (paper Sec. 4.1, Table 1): MiniBench, two evaluation engines, the retention table.

- MiniBench itself (its items, ``load_benchmark`` and the built-in scorer) is ``pretraining.minibench``.
- ``evaluate_vqa(model, processor, engine='builtin' | 'lmms-eval')``: greedy answers scored by exact
  match after ``world.normalize_answer``; per-category and overall accuracy with counts. The
  'lmms-eval' engine runs the same items as lmms-eval tasks through our plugin model and
  ``lmms_eval.evaluator.simple_evaluate``; both engines give the same answers.
- ``retention_table``: the paper's Table 1 layout with retention relative to a base model.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..models.world import CATEGORIES
from ..pretraining.minibench import (
    MAX_NEW_TOKENS,
    answer_minibench,
    load_benchmark,
    minibench_path,
    select_items,
    summarise_answers,
)


def evaluate_vqa(
    model,
    processor,
    benchmark=None,
    limit: int | None = None,
    engine: str = "builtin",
    batch_size: int = 16,
    categories=None,
    progress: bool = True,
    blank_images: bool = False,
) -> dict:
    """Accuracy on MiniBench (or another dataset with the same columns).

    Returns ``{'overall': {'accuracy', 'n'}, 'categories': {name: {'accuracy', 'n'}}, 'predictions': [...]}``.
    ``limit`` keeps the first ``limit`` items (after the ``categories`` filter). ``blank_images``
    replaces every image by a uniform grey one: the model's *blind* baseline.
    """
    ds = select_items(benchmark if benchmark is not None else load_benchmark(), categories, limit)
    if engine == "builtin":
        return answer_minibench(
            model, processor, ds, batch_size=batch_size, progress=progress, blank_images=blank_images
        )
    if blank_images:
        raise ValueError("blank_images is supported by the builtin engine")
    if engine == "lmms-eval":
        return _evaluate_lmms(model, processor, ds, batch_size)
    raise ValueError(f"engine must be 'builtin' or 'lmms-eval', got {engine!r}")


def _evaluate_lmms(model, processor, ds, batch_size):
    """Run the items as lmms-eval tasks (one per category) through ``simple_evaluate``."""
    import tempfile

    from lmms_eval.evaluator import simple_evaluate
    from lmms_eval.tasks import TaskManager

    from .lmms_plugin import VLM2VLALab

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "items.parquet"
        ds.to_parquet(str(data))
        task_dir = lmms_task_dir(Path(tmp) / "tasks", data)
        present = sorted(set(ds["category"]))
        lm = VLM2VLALab(model=model, processor=processor, batch_size=batch_size)
        out = simple_evaluate(
            model=lm,
            tasks=[f"minibench_{c}" for c in present],
            task_manager=TaskManager(include_path=str(task_dir)),
            batch_size=batch_size,
            log_samples=True,
            bootstrap_iters=0,
            verbosity="WARNING",
        )
    rows = []
    for c in present:
        for s in out["samples"][f"minibench_{c}"]:
            doc = s["doc"]
            pred = s["filtered_resps"][0] if isinstance(s["filtered_resps"], list) else s["filtered_resps"]
            rows.append(
                {
                    "id": doc["id"],
                    "category": c,
                    "question": doc["question"],
                    "answer": doc["answer"],
                    "prediction": pred,
                    "correct": bool(s["exact_match"]),
                }
            )
    rows.sort(key=lambda r: r["id"])
    summary = summarise_answers(rows)
    summary["lmms_results"] = {k: v for k, v in out["results"].items()}
    return summary


TASK_TEMPLATE = """task: minibench_{category}
dataset_path: parquet
dataset_kwargs:
  data_files:
    test: {data}
test_split: test
output_type: generate_until
doc_to_visual: !function utils.doc_to_visual
doc_to_text: !function utils.doc_to_text
doc_to_target: answer
process_docs: !function utils.process_{category}
process_results: !function utils.process_results
generation_kwargs:
  max_new_tokens: {max_new_tokens}
  temperature: 0
  do_sample: false
metric_list:
  - metric: exact_match
    aggregation: mean
    higher_is_better: true
metadata:
  version: 0.1
"""


def lmms_task_dir(out_dir: str | os.PathLike | None = None, data: str | os.PathLike | None = None) -> Path:
    """A folder of lmms-eval task YAMLs for MiniBench (one task per category that ``data`` holds, plus
    the group ``minibench``), pointing at ``data`` (default: the shipped MiniBench). Pass it to lmms-eval
    as ``--include_path`` or ``TaskManager(include_path=...)``."""
    from ..models.loader import cache_dir

    out = Path(out_dir) if out_dir else cache_dir() / "lmms_tasks" / "minibench"
    out.mkdir(parents=True, exist_ok=True)
    data = Path(data).resolve() if data else minibench_path().resolve()
    src = Path(__file__).parent / "lmms_tasks" / "minibench_utils.py"
    (out / "utils.py").write_text(src.read_text())
    import pyarrow.parquet as pq

    # one task per category the data holds (an empty one would break lmms-eval's group)
    held = set(pq.read_table(data, columns=["category"]).column("category").to_pylist())
    categories = [c for c in CATEGORIES if c in held]
    for stale in out.glob("minibench_*.yaml"):
        stale.unlink()
    for c in categories:
        (out / f"minibench_{c}.yaml").write_text(
            TASK_TEMPLATE.format(category=c, data=data, max_new_tokens=MAX_NEW_TOKENS)
        )
    (out / "minibench.yaml").write_text(
        "group: minibench\ntask:\n"
        + "".join(f"  - minibench_{c}\n" for c in categories)
        + "aggregate_metric_list:\n  - metric: exact_match\n    aggregation: mean\n    weight_by_size: true\nmetadata:\n  version: 0.1\n"
    )
    return out


def minibench_scores(models: dict, benchmark=None, engine: str = "builtin", progress: bool = False):
    """MiniBench accuracy of several models, one row per model and category (and ``overall``):
    a ``pandas.DataFrame`` with ``model``, ``category``, ``accuracy``, ``n``. ``models`` maps a name
    to ``(model, processor)`` or to a zero-argument callable returning it (loaded one at a time)."""
    import pandas as pd

    long = []
    for name, m in models.items():
        model, processor = m() if callable(m) else m
        res = evaluate_vqa(model, processor, benchmark, engine=engine, progress=progress)
        for cat, r in {**res["categories"], "overall": res["overall"]}.items():
            long.append({"model": name, "category": cat, "accuracy": r["accuracy"], "n": r["n"]})
    return pd.DataFrame(long)


def policy_retention(
    policies: dict,
    base: str = "micro",
    benchmark=None,
    engine: str = "builtin",
    progress: bool = False,
    base_scores=None,
    merge: bool = False,
):
    """The MiniBench retention of deployed policies: ``(RetentionTable, long scores)`` with the base
    (``base``, a ``loader.load`` name) as the first row, named 'base'. ``policies`` maps a name to a
    fine-tuning run folder (``finetune.load_run``).

    ``base_scores``: the base's rows of ``minibench_scores`` on the same ``benchmark``, when they are
    already at hand (their model name is replaced by 'base'), so the base is not scored twice.
    ``merge``: fold each LoRA adapter into its base before scoring (``load_run(merge=True)``: the
    same model, evaluated faster)."""
    import functools

    import pandas as pd

    from ..models.loader import load
    from ..training.runs import load_run, run_config

    for run in policies.values():  # a faulty run folder fails now, not after the base has been scored
        run_config(run, needs_base=(Path(run) / "adapter").exists())

    def run_model(run):
        model, processor, _ = load_run(run, merge=merge)
        return model, processor

    models = {k: functools.partial(run_model, v) for k, v in policies.items()}
    if base_scores is None:
        long = minibench_scores({"base": functools.partial(load, base), **models}, benchmark, engine, progress)
    else:
        given = pd.DataFrame(base_scores)
        if given["model"].nunique() != 1 or not {"category", "accuracy", "n"} <= set(given.columns):
            raise ValueError("base_scores must be one model's rows of minibench_scores (model, category, accuracy, n)")
        long = pd.concat(
            [given.assign(model="base"), minibench_scores(models, benchmark, engine, progress)], ignore_index=True
        )
    scores = long.pivot_table(index="model", columns="category", values="accuracy", sort=False) * 100
    return retention_table(scores, base="base"), long


# --- Table 1 ------------------------------------------------------------------------------------


def retention_table(results, base: str, decimals: int = 1):
    """The paper's Table 1 layout from a models x benchmarks table of scores.

    Args:
        results: a ``pandas.DataFrame`` (rows: models, columns: benchmarks) or a dict of dicts.
        base: the row to measure retention against.
    Returns:
        A ``RetentionTable`` with ``scores``, ``retention`` (score / base score, per benchmark),
        ``marks`` ('best' / 'second' per benchmark column over all rows, at the shown precision, as
        the paper marks them), ``min_retention(model)``, and ``to_markdown()``, ``to_latex()``,
        ``style()`` (a pandas Styler): best in bold, second underlined.

    A column with no number in it (``params`` in ``data_samples/paper_table1.csv``: '7b', '12b')
    describes the models, not a benchmark: it is left out and named in ``dropped``. A column that
    mixes numbers and text raises ``ValueError`` naming the cells that are not numbers.
    """
    import pandas as pd

    scores = results if isinstance(results, pd.DataFrame) else pd.DataFrame(results).T
    if base not in scores.index:
        raise KeyError(f"base model {base!r} is not a row of the results (rows: {list(scores.index)})")
    numeric, dropped = {}, []
    for col in scores.columns:
        values = pd.to_numeric(scores[col], errors="coerce")
        bad = scores[col][values.isna() & scores[col].notna()]
        if len(bad) and values.notna().any():
            raise ValueError(
                f"column {col!r} mixes numbers and text: {dict(bad.head(5))}; give every score as a number (or leave it empty)"
            )
        if len(bad):
            dropped.append(col)
        else:
            numeric[col] = values.astype(float)
    if not numeric:
        raise ValueError(f"no column of scores: every column ({list(scores.columns)}) holds text")
    return RetentionTable(pd.DataFrame(numeric, index=scores.index), base, decimals, dropped)


class RetentionTable:
    def __init__(self, scores, base, decimals, dropped=()):
        self.scores, self.base, self.decimals = scores, base, decimals
        self.dropped: list[str] = list(dropped)  # text columns left out (e.g. 'params')
        self.retention = scores / scores.loc[base]
        self.marks = self._marks()

    def _marks(self):
        import pandas as pd

        marks = pd.DataFrame("", index=self.scores.index, columns=self.scores.columns)
        for col in self.scores.columns:
            vals = self.scores[col].round(self.decimals)
            order = sorted(vals.dropna().unique(), reverse=True)
            if order:
                marks.loc[vals == order[0], col] = "best"
            if len(order) > 1:
                marks.loc[vals == order[1], col] = "second"
        return marks

    def min_retention(self, model: str) -> float:
        return float(self.retention.loc[model].min())

    def _cell(self, model, col, bold, under):
        v = f"{self.scores.loc[model, col]:.{self.decimals}f}"
        m = self.marks.loc[model, col]
        return bold(v) if m == "best" else under(v) if m == "second" else v

    def to_markdown(self) -> str:
        cols = list(self.scores.columns)
        lines = ["| model | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        for m in self.scores.index:
            lines.append(
                f"| {m} | "
                + " | ".join(self._cell(m, c, lambda v: f"**{v}**", lambda v: f"<u>{v}</u>") for c in cols)
                + " |"
            )
        return "\n".join(lines)

    def to_latex(self) -> str:
        cols = list(self.scores.columns)
        lines = [
            "\\begin{tabular}{l" + "c" * len(cols) + "}",
            "\\toprule",
            "Model & " + " & ".join(cols) + " \\\\",
            "\\midrule",
        ]
        for m in self.scores.index:
            lines.append(
                f"{m} & "
                + " & ".join(
                    self._cell(m, c, lambda v: f"\\textbf{{{v}}}", lambda v: f"\\underline{{{v}}}") for c in cols
                )
                + " \\\\"
            )
        lines += ["\\bottomrule", "\\end{tabular}"]
        return "\n".join(lines)

    def style(self):
        def css(col):
            return [
                "font-weight: bold" if m == "best" else "text-decoration: underline" if m == "second" else ""
                for m in self.marks[col.name]
            ]

        return self.scores.style.apply(css, axis=0).format(f"{{:.{self.decimals}f}}")


def forgetting_curve(runs: dict, benchmark, base) -> "pd.DataFrame":  # noqa: F821
    """MiniBench accuracy along fine-tuning, from the checkpoints each run saved: one row per run
    (``variant``, its name in ``runs``), checkpoint ``step`` and ``accuracy``, starting at step 0 with
    the ``base`` model's ``(model, processor)``."""
    import pandas as pd

    from ..training.runs import checkpoints, load_checkpoint

    base_acc = evaluate_vqa(*base, benchmark, progress=False)["overall"]["accuracy"]
    rows = []
    for name, run in runs.items():
        rows.append({"variant": name, "step": 0, "accuracy": base_acc})
        for step, ckpt in checkpoints(run):
            model, processor = load_checkpoint(run, ckpt, merge=True)
            rows.append(
                {
                    "variant": name,
                    "step": step,
                    "accuracy": evaluate_vqa(model, processor, benchmark, progress=False)["overall"]["accuracy"],
                }
            )
    return pd.DataFrame(rows)
