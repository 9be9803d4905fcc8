"""MiniBench, the mini-world's VQA benchmark: its held-out items, the built-in scorer (greedy
answers, exact match after ``world.normalize_answer``, pointing answers by distance: ``world.answer_correct``)
and the image-free baselines.

``build_minibench`` writes ``data_samples/minibench/test.parquet`` (columns ``image``, ``question``,
``answer``, ``category``, ``family``, ``language``, ``scene_seed``, ``id``); ``load_benchmark`` reads
it as a ``datasets.Dataset``. Pretraining scores its checkpoints here; ``evaluation.vqa`` adds the
lmms-eval engine and the retention table on top.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

from ..core.storage import atomic_path
from ..models.micro import REPO_ROOT
from ..models.world import answer_correct

MAX_NEW_TOKENS = 16


def minibench_path() -> Path:
    return Path(os.environ.get("VLM2VLA_MINIBENCH", REPO_ROOT / "data_samples" / "minibench" / "test.parquet"))


def build_minibench(
    out: str | os.PathLike | None = None,
    n_scenes: int = 120,
    image_size: int = 96,
    progress: bool = True,
    pointing: bool = True,
) -> Path:
    """Render MiniBench's held-out scenes and write its parquet (JPEG images keep it small).
    ``pointing=False`` leaves the pointing category out: the benchmark the shipped base and policies were
    scored on (its 1,423 items are the first rows of the one with pointing, byte for byte)."""
    import datasets
    from PIL import Image

    from ..models.world import minibench_items

    items = minibench_items(n_scenes, image_size, progress=progress, pointing=pointing)
    rows = []
    for i, it in enumerate(items):
        buf = io.BytesIO()
        Image.fromarray(it["image"]).save(buf, format="JPEG", quality=92)
        rows.append(
            {
                "id": i,
                "image": {"bytes": buf.getvalue(), "path": None},
                **{k: it[k] for k in ("question", "answer", "category", "family", "language", "scene_seed")},
            }
        )
    features = datasets.Features(
        {
            "id": datasets.Value("int64"),
            "image": datasets.Image(),
            "question": datasets.Value("string"),
            "answer": datasets.Value("string"),
            "category": datasets.Value("string"),
            "family": datasets.Value("string"),
            "language": datasets.Value("string"),
            "scene_seed": datasets.Value("int64"),
        }
    )
    out = Path(out) if out else minibench_path()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        datasets.Dataset.from_list(rows, features=features).to_parquet(str(tmp))
    return out


def load_benchmark(split: str = "test", path: str | os.PathLike | None = None):
    """MiniBench as a ``datasets.Dataset`` (images decoded to PIL)."""
    import datasets

    if split != "test":
        raise ValueError(
            f"MiniBench has one split, 'test' (got {split!r}); the pretraining corpus is world.corpus_items"
        )
    path = Path(path) if path else minibench_path()
    if not path.exists():
        raise FileNotFoundError(
            f"MiniBench is missing at {path}; build it with vlm2vla_lab.pretraining.minibench.build_minibench()"
        )
    return datasets.load_dataset("parquet", data_files={"test": str(path)}, split="test")


def summarise_answers(rows: list[dict]) -> dict:
    """Overall and per-category accuracy of scored answers (rows with ``category`` and ``correct``)."""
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


def select_items(ds, categories=None, limit: int | None = None):
    """The items of ``ds`` in ``categories`` (all when None), the first ``limit`` of them."""
    if categories is not None:
        wanted = set(categories)
        ds = ds.filter(lambda c: c in wanted, input_columns="category")
    if limit is not None:
        ds = ds.select(range(min(limit, len(ds))))
    return ds


def answer_minibench(
    model,
    processor,
    benchmark=None,
    limit: int | None = None,
    batch_size: int = 16,
    categories=None,
    progress: bool = True,
    blank_images: bool = False,
) -> dict:
    """Greedy answers to MiniBench (or a dataset with its columns), scored by exact match after
    ``world.normalize_answer``: ``{'overall': {'accuracy', 'n'}, 'categories': {...}, 'predictions': [...]}``.
    ``blank_images`` replaces every image by a uniform grey one: the model's *blind* baseline."""
    ds = select_items(benchmark if benchmark is not None else load_benchmark(), categories, limit)
    from PIL import Image
    from tqdm.auto import tqdm

    from ..models.loader import generate

    rows = []
    for start in tqdm(range(0, len(ds), batch_size), desc="MiniBench", disable=not progress):
        batch = ds[start : start + batch_size]
        images = batch["image"]
        if blank_images:
            images = [Image.new("RGB", im.size, (128, 128, 128)) for im in images]
        answers = generate(model, processor, batch["question"], [[im] for im in images], max_new_tokens=MAX_NEW_TOKENS)
        for i, pred in enumerate(answers):
            rows.append(
                {
                    "id": batch["id"][i],
                    "category": batch["category"][i],
                    "question": batch["question"][i],
                    "answer": batch["answer"][i],
                    "prediction": pred,
                    "correct": bool(answer_correct(pred, batch["answer"][i], batch["category"][i])),
                }
            )
    return summarise_answers(rows)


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
        rows.append({"category": c, "majority": answer_correct(major, a, c), "blind": answer_correct(blind, a, c)})
    df = pd.DataFrame(rows)
    table = df.groupby("category")[["majority", "blind"]].mean()
    table.loc["overall"] = df[["majority", "blind"]].mean()
    table["n"] = list(df.groupby("category").size()) + [len(df)]
    return table


def minibench_report(
    model_name: str = "micro", limit: int | None = None, n_train_scenes: int = 2000, progress: bool = True
):
    """MiniBench accuracy of a model beside three baselines: the
    majority answer, the same model given a blank image (``blank_image``; not ``baselines``' *blind*, which
    never sees a question's image at all), and an untrained micro model.
    Returns a DataFrame (rows: categories and 'overall'; columns: model, blank_image, untrained, majority, n)."""
    import pandas as pd

    from ..models.loader import load
    from ..models.world import corpus_items

    bench = load_benchmark()
    if limit is not None:
        bench = bench.select(range(0, len(bench), max(1, len(bench) // limit))[:limit])
    model, processor = load(model_name)
    cols = {}
    for col, (m, p, blank) in {"model": (model, processor, False), "blank_image": (model, processor, True)}.items():
        r = answer_minibench(m, p, bench, progress=progress, blank_images=blank)
        cols[col] = {**{k: v["accuracy"] for k, v in r["categories"].items()}, "overall": r["overall"]["accuracy"]}
    um, up = load("micro-untrained")
    r = answer_minibench(um, up, bench, progress=progress)
    cols["untrained"] = {**{k: v["accuracy"] for k, v in r["categories"].items()}, "overall": r["overall"]["accuracy"]}
    base = baselines(corpus_items(n_train_scenes, seed=0, image_size=16), bench)
    table = pd.DataFrame(cols)
    table["majority"] = base["majority"]
    table["n"] = base["n"].astype(int)
    return table
