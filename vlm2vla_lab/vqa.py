"""VQA retention (paper Sec. 4.1, Table 1): MiniBench, two evaluation engines, the retention table.

- ``build_minibench`` writes the held-out MiniBench (``data_samples/minibench/test.parquet``: columns
  ``image``, ``question``, ``answer``, ``category``, ``family``, ``language``, ``scene_seed``, ``id``);
  ``load_benchmark`` reads it as a ``datasets.Dataset``.
- ``evaluate_vqa(model, processor, engine='builtin' | 'lmms-eval')``: greedy answers scored by exact
  match after ``world.normalize_answer``; per-category and overall accuracy with counts. The
  'lmms-eval' engine runs the same items as lmms-eval tasks through our plugin model and
  ``lmms_eval.evaluator.simple_evaluate``; both engines give the same answers.
- ``retention_table``: the paper's Table 1 layout with retention relative to a base model.
"""
from __future__ import annotations

import io
import os
from pathlib import Path

from .models import REPO_ROOT
from .storage import atomic_path
from .world import CATEGORIES, exact_match

MAX_NEW_TOKENS = 16


def minibench_path() -> Path:
    return Path(os.environ.get("VLM2VLA_MINIBENCH", REPO_ROOT / "data_samples" / "minibench" / "test.parquet"))


def build_minibench(out: str | os.PathLike | None = None, n_scenes: int = 120, image_size: int = 96, progress: bool = True) -> Path:
    """Render MiniBench's held-out scenes and write its parquet (JPEG images keep it small)."""
    import datasets
    from PIL import Image

    from .world import minibench_items

    items = minibench_items(n_scenes, image_size, progress=progress)
    rows = []
    for i, it in enumerate(items):
        buf = io.BytesIO()
        Image.fromarray(it["image"]).save(buf, format="JPEG", quality=92)
        rows.append({"id": i, "image": {"bytes": buf.getvalue(), "path": None}, **{k: it[k] for k in ("question", "answer", "category", "family", "language", "scene_seed")}})
    features = datasets.Features({
        "id": datasets.Value("int64"), "image": datasets.Image(), "question": datasets.Value("string"), "answer": datasets.Value("string"),
        "category": datasets.Value("string"), "family": datasets.Value("string"), "language": datasets.Value("string"), "scene_seed": datasets.Value("int64"),
    })
    out = Path(out) if out else minibench_path()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        datasets.Dataset.from_list(rows, features=features).to_parquet(str(tmp))
    return out


def load_benchmark(split: str = "test", path: str | os.PathLike | None = None):
    """MiniBench as a ``datasets.Dataset`` (images decoded to PIL)."""
    import datasets

    if split != "test":
        raise ValueError(f"MiniBench has one split, 'test' (got {split!r}); the pretraining corpus is world.corpus_items")
    path = Path(path) if path else minibench_path()
    if not path.exists():
        raise FileNotFoundError(f"MiniBench is missing at {path}; build it with vlm2vla_lab.vqa.build_minibench()")
    return datasets.load_dataset("parquet", data_files={"test": str(path)}, split="test")


def _summary(rows: list[dict]) -> dict:
    cats = {}
    for r in rows:
        c = cats.setdefault(r["category"], [0, 0])
        c[0] += r["correct"]
        c[1] += 1
    n = len(rows)
    return {
        "overall": {"accuracy": (sum(r["correct"] for r in rows) / n) if n else 0.0, "n": n},
        "categories": {k: {"accuracy": v[0] / v[1], "n": v[1]} for k, v in sorted(cats.items())},
        "predictions": rows,
    }


def evaluate_vqa(model, processor, benchmark=None, limit: int | None = None, engine: str = "builtin", batch_size: int = 16,
                 categories=None, progress: bool = True, blank_images: bool = False) -> dict:
    """Accuracy on MiniBench (or another dataset with the same columns).

    Returns ``{'overall': {'accuracy', 'n'}, 'categories': {name: {'accuracy', 'n'}}, 'predictions': [...]}``.
    ``limit`` keeps the first ``limit`` items (after the ``categories`` filter). ``blank_images``
    replaces every image by a uniform grey one: the model's *blind* baseline.
    """
    ds = benchmark if benchmark is not None else load_benchmark()
    if categories is not None:
        wanted = set(categories)
        ds = ds.filter(lambda c: c in wanted, input_columns="category")
    if limit is not None:
        ds = ds.select(range(min(limit, len(ds))))
    if engine == "builtin":
        return _evaluate_builtin(model, processor, ds, batch_size, progress, blank_images)
    if blank_images:
        raise ValueError("blank_images is supported by the builtin engine")
    if engine == "lmms-eval":
        return _evaluate_lmms(model, processor, ds, batch_size)
    raise ValueError(f"engine must be 'builtin' or 'lmms-eval', got {engine!r}")


def _evaluate_builtin(model, processor, ds, batch_size, progress, blank_images=False):
    from PIL import Image
    from tqdm.auto import tqdm

    from .models import generate

    rows = []
    for start in tqdm(range(0, len(ds), batch_size), desc="MiniBench", disable=not progress):
        batch = ds[start : start + batch_size]
        images = batch["image"]
        if blank_images:
            images = [Image.new("RGB", im.size, (128, 128, 128)) for im in images]
        answers = generate(model, processor, batch["question"], [[im] for im in images], max_new_tokens=MAX_NEW_TOKENS)
        for i, pred in enumerate(answers):
            rows.append({"id": batch["id"][i], "category": batch["category"][i], "question": batch["question"][i], "answer": batch["answer"][i],
                         "prediction": pred, "correct": bool(exact_match(pred, batch["answer"][i]))})
    return _summary(rows)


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
        out = simple_evaluate(model=lm, tasks=[f"minibench_{c}" for c in present], task_manager=TaskManager(include_path=str(task_dir)),
                              batch_size=batch_size, log_samples=True, bootstrap_iters=0, verbosity="WARNING")
    rows = []
    for c in present:
        for s in out["samples"][f"minibench_{c}"]:
            doc = s["doc"]
            pred = s["filtered_resps"][0] if isinstance(s["filtered_resps"], list) else s["filtered_resps"]
            rows.append({"id": doc["id"], "category": c, "question": doc["question"], "answer": doc["answer"], "prediction": pred,
                         "correct": bool(s["exact_match"])})
    rows.sort(key=lambda r: r["id"])
    summary = _summary(rows)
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
    """A folder of lmms-eval task YAMLs for MiniBench (one task per category plus the group
    ``minibench``), pointing at ``data`` (default: the shipped MiniBench). Pass it to lmms-eval
    as ``--include_path`` or ``TaskManager(include_path=...)``."""
    from .models import cache_dir

    out = Path(out_dir) if out_dir else cache_dir() / "lmms_tasks" / "minibench"
    out.mkdir(parents=True, exist_ok=True)
    data = Path(data).resolve() if data else minibench_path().resolve()
    src = Path(__file__).parent / "lmms_tasks" / "minibench_utils.py"
    (out / "utils.py").write_text(src.read_text())
    for c in CATEGORIES:
        (out / f"minibench_{c}.yaml").write_text(TASK_TEMPLATE.format(category=c, data=data, max_new_tokens=MAX_NEW_TOKENS))
    (out / "minibench.yaml").write_text(
        "group: minibench\ntask:\n" + "".join(f"  - minibench_{c}\n" for c in CATEGORIES)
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


def policy_retention(policies: dict, base: str = "micro", benchmark=None, engine: str = "builtin", progress: bool = False,
                     base_scores=None, merge: bool = False):
    """The MiniBench retention of deployed policies: ``(RetentionTable, long scores)`` with the base
    (``base``, a ``models.load`` name) as the first row, named 'base'. ``policies`` maps a name to a
    fine-tuning run folder (``train.load_run``).

    ``base_scores``: the base's rows of ``minibench_scores`` on the same ``benchmark``, when they are
    already at hand (their model name is replaced by 'base'), so the base is not scored twice.
    ``merge``: fold each LoRA adapter into its base before scoring (``load_run(merge=True)``: the
    same model, evaluated faster)."""
    import functools

    import pandas as pd

    from .models import load
    from .train import load_run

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
        long = pd.concat([given.assign(model="base"), minibench_scores(models, benchmark, engine, progress)], ignore_index=True)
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
            raise ValueError(f"column {col!r} mixes numbers and text: {dict(bad.head(5))}; give every score as a number (or leave it empty)")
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
            lines.append(f"| {m} | " + " | ".join(self._cell(m, c, lambda v: f"**{v}**", lambda v: f"<u>{v}</u>") for c in cols) + " |")
        return "\n".join(lines)

    def to_latex(self) -> str:
        cols = list(self.scores.columns)
        lines = ["\\begin{tabular}{l" + "c" * len(cols) + "}", "\\toprule", "Model & " + " & ".join(cols) + " \\\\", "\\midrule"]
        for m in self.scores.index:
            lines.append(f"{m} & " + " & ".join(self._cell(m, c, lambda v: f"\\textbf{{{v}}}", lambda v: f"\\underline{{{v}}}") for c in cols) + " \\\\")
        lines += ["\\bottomrule", "\\end{tabular}"]
        return "\n".join(lines)

    def style(self):
        def css(col):
            return ["font-weight: bold" if m == "best" else "text-decoration: underline" if m == "second" else "" for m in self.marks[col.name]]

        return self.scores.style.apply(css, axis=0).format(f"{{:.{self.decimals}f}}")


# --- baselines ----------------------------------------------------------------------------------

def baselines(train_items, benchmark):
    """Accuracy per category of two image-free baselines fitted on pretraining items:

    - *majority*: the most common answer of the category;
    - *blind*: the most common answer of the exact question text (a text-only model at its best),
      falling back to the category's majority for unseen questions.
    """
    from collections import Counter

    import pandas as pd

    by_cat, by_q = {}, {}
    for it in train_items:
        by_cat.setdefault(it["category"], Counter())[it["answer"]] += 1
        by_q.setdefault(it["question"], Counter())[it["answer"]] += 1
    rows = []
    for q, a, c in zip(benchmark["question"], benchmark["answer"], benchmark["category"]):
        major = by_cat[c].most_common(1)[0][0] if c in by_cat else ""
        blind = by_q[q].most_common(1)[0][0] if q in by_q else major
        rows.append({"category": c, "majority": exact_match(major, a), "blind": exact_match(blind, a)})
    df = pd.DataFrame(rows)
    table = df.groupby("category")[["majority", "blind"]].mean()
    table.loc["overall"] = df[["majority", "blind"]].mean()
    table["n"] = list(df.groupby("category").size()) + [len(df)]
    return table


def minibench_report(model_name: str = "micro", limit: int | None = None, n_train_scenes: int = 2000, progress: bool = True):
    """MiniBench accuracy of a model beside the three baselines of the base-model issue: the
    majority answer, the same model given a blank image (blind), and an untrained micro model.
    Returns a DataFrame (rows: categories and 'overall'; columns: model, blind, untrained, majority, n)."""
    import pandas as pd

    from .models import load
    from .world import corpus_items

    bench = load_benchmark()
    if limit is not None:
        bench = bench.select(range(0, len(bench), max(1, len(bench) // limit))[:limit])
    model, processor = load(model_name)
    cols = {}
    for col, (m, p, blank) in {"model": (model, processor, False), "blind": (model, processor, True)}.items():
        r = evaluate_vqa(m, p, bench, progress=progress, blank_images=blank)
        cols[col] = {**{k: v["accuracy"] for k, v in r["categories"].items()}, "overall": r["overall"]["accuracy"]}
    um, up = load("micro-untrained")
    r = evaluate_vqa(um, up, bench, progress=progress)
    cols["untrained"] = {**{k: v["accuracy"] for k, v in r["categories"].items()}, "overall": r["overall"]["accuracy"]}
    base = baselines(corpus_items(n_train_scenes, seed=0, image_size=16), bench)
    table = pd.DataFrame(cols)
    table["majority"] = base["majority"]
    table["n"] = base["n"].astype(int)
    return table
