"""A diagnostic ladder for question-conditioned binding (why a VLM ignores its image).

'Is there a banana on the counter?' can only be answered by binding the word *banana* in the
question to a place in the image. When pretraining plateaus at the blind baseline, this ladder says
which part is at fault, by training a fresh micro language model on binary-answer question families
(``presence``: 'Is there a X on the counter?'; ``left_of``: 'Is the X to the left of the Y?') with
ever less help:

==========  ========================================================================================
``text``    no image: the objects are listed in words before the question. Can the language model
            do the lookup at all, from its own token embeddings?
``oracle``  the image tokens are replaced by clean per-token embeddings of what the cell shows (from
            the simulator's segmentation) plus a learned position. Can it bind when vision is perfect?
``tower``   the image tokens come from a given vision tower and projector (e.g. stage 1 of
            ``pretrain``), frozen. Are that tower's features enough?
``pixels``  end to end from pixels, with a fresh tower: the plain recipe.
==========  ========================================================================================

Each rung starts from the same seed, sees the same batches of the same questions, and is scored on
held-out (MiniBench-range) scenes by comparing the log-probabilities of the two answers, so chance is
50%. ``diagnostic_ladder`` returns a tidy DataFrame (rung, step, family, accuracy, loss).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import UnknownName

RUNGS = ("text", "oracle", "tower", "pixels")
FAMILIES = ("presence", "left_of")
_ANSWERS = ("yes", "no")


def ladder_questions(layout, rng: np.random.Generator, families=FAMILIES) -> list[tuple[str, str, str]]:
    """(family, question, answer) for one layout; the presence question is balanced yes/no."""
    from ..models.world import left_of_question, presence_question
    from ..sim.scene import OBJECTS

    objs = list(layout.objects)
    pos = {o: np.array(p) for o, p in layout.objects.items()}
    absent = [o for o in OBJECTS if o not in objs]
    out = []
    if "presence" in families:
        out.append(("presence", *presence_question(objs, absent, rng)))
    if "left_of" in families:
        left_of = left_of_question(objs, pos, rng)
        if left_of:
            out.append(("left_of", *left_of))
    unknown = set(families) - set(FAMILIES)
    if unknown:
        raise UnknownName(f"the ladder has binary-answer families {FAMILIES}, not {sorted(unknown)}")
    return out


class _Oracle:
    """Per-token class embeddings plus a learned position: a perfect, clean 'vision tower'."""

    def __init__(self, n_classes: int, n_tokens: int, hidden: int, seed: int):
        import torch

        g = torch.Generator().manual_seed(seed)
        self.cls = torch.nn.Parameter(torch.randn(n_classes, hidden, generator=g))
        self.pos = torch.nn.Parameter(torch.randn(n_tokens, hidden, generator=g) * 0.02)

    def parameters(self):
        return [self.cls, self.pos]

    def __call__(self, labels):
        return self.cls[labels] + self.pos


def token_classes(labels: np.ndarray, side: int) -> np.ndarray:
    """The dominant thing in each of ``side`` x ``side`` cells of a segmentation (objects, cards,
    containers and the hand before the background), row major."""
    from ..models.world import cell_counts

    counts = cell_counts(labels, side, int(labels.max()) + 1)
    fg = counts[:, 1:]
    return np.where(fg.sum(1) > 0, fg.argmax(1) + 1, 0).astype(np.int64)


@dataclass
class LadderData:
    """What every rung sees: the training and held-out scenes (``'train'``, ``'test'``), their
    (scene index, family, question, answer) items, images (N, H, W, 3) and per-token classes (N, side²),
    and the micro model's tokenizer and sizes."""

    tok: object
    side: int
    hidden: int
    scenes: dict
    items: dict
    images: dict
    classes: dict


def ladder_data(families, n_scenes: int, n_heldout: int, seed: int, progress: bool) -> LadderData:
    """Render the ladder's scenes (training: seeds 0..n_scenes-1; held out: MiniBench's range) and ask
    their questions (``ladder_questions``)."""
    import torch

    from ..models.loader import load
    from ..models.micro import build_micro
    from ..models.world import BENCH_SEED_OFFSET, render_scenes

    _, base_proc = load("micro-untrained")
    tok = base_proc.tokenizer
    probe, _ = build_micro(tok, seed=seed)
    size = probe.config.vision_config.image_size
    side = int(round(probe.config.mm_tokens_per_image**0.5))
    hidden = probe.config.text_config.hidden_size
    del probe
    scenes = {
        "train": render_scenes(range(n_scenes), size, progress, labels=True),
        "test": render_scenes(range(BENCH_SEED_OFFSET, BENCH_SEED_OFFSET + n_heldout), size, progress, labels=True),
    }

    def items(split, s):
        rng = np.random.default_rng(s)
        return [(i, *q) for i, sc in enumerate(scenes[split]) for q in ladder_questions(sc.layout, rng, families)]

    return LadderData(
        tok,
        side,
        hidden,
        scenes,
        {"train": items("train", seed), "test": items("test", seed + 1)},
        {k: np.stack([sc.image for sc in v]) for k, v in scenes.items()},
        {k: torch.tensor(np.stack([token_classes(sc.labels, side) for sc in v])) for k, v in scenes.items()},
    )


class RungModel:
    """One rung's fresh micro language model and how its questions reach it: the objects in words
    (``text``), clean per-token embeddings (``oracle``), a given frozen tower (``tower``) or pixels
    through a fresh tower (``pixels``)."""

    def __init__(self, rung: str, data: LadderData, seed: int, tower=None):
        import torch

        from ..models.micro import build_micro
        from ..sim.env import SEGMENT_CLASSES

        self.rung, self.data, tok = rung, data, data.tok
        torch.manual_seed(seed)
        self.model, self.proc = build_micro(tok, seed=seed)
        if rung == "tower":
            self.model.model.vision_tower.load_state_dict(tower.model.vision_tower.state_dict())
            self.model.model.multi_modal_projector.load_state_dict(tower.model.multi_modal_projector.state_dict())
            for p in self.model.model.vision_tower.parameters():
                p.requires_grad_(False)
        side = data.side
        self.oracle = _Oracle(len(SEGMENT_CLASSES), side * side, data.hidden, seed) if rung == "oracle" else None
        self.end = tok.convert_tokens_to_ids("<end_of_turn>")
        self.image_token = tok.convert_tokens_to_ids("<image_soft_token>")
        self.answer_ids = [tok(a, add_special_tokens=False)["input_ids"][0] for a in _ANSWERS]
        self._prompts = {}

    def parameters(self) -> list:
        trained = [p for p in self.model.parameters() if p.requires_grad]
        return trained + (self.oracle.parameters() if self.oracle else [])

    def prompt(self, split: str, i: int, question: str) -> list[int]:
        """The token ids of the question's chat prompt (for ``text``, with the scene's objects listed)."""
        from ..models.loader import chat_prompt

        tok, proc = self.data.tok, self.proc
        if self.rung == "text":
            question = "Objects: " + ", ".join(self.data.scenes[split][i].layout.objects) + ". " + question
        if question not in self._prompts:
            text = (
                chat_prompt(proc, question, 0)
                if self.rung == "text"
                else chat_prompt(proc, question, 1).replace(proc.boi_token, proc.full_image_sequence)
            )
            self._prompts[question] = tok(text, add_special_tokens=False)["input_ids"]
        return self._prompts[question]

    def batch(self, split: str, items) -> tuple[dict, list[int]]:
        """The model's keyword arguments for ``items`` (labels on the answer only), and where each
        answer starts."""
        import torch
        from transformers.modeling_outputs import BaseModelOutputWithPooling

        from .pretrain import normalise_images

        tok = self.data.tok
        seqs = [self.prompt(split, i, q) for i, _, q, _ in items]
        answers = [tok(a, add_special_tokens=False)["input_ids"] + [self.end] for *_, a in items]
        n = max(len(p) + len(a) for p, a in zip(seqs, answers))
        ids = torch.full((len(items), n), tok.pad_token_id)
        labels = torch.full((len(items), n), -100)
        mask = torch.zeros((len(items), n), dtype=torch.long)
        for r, (p, a) in enumerate(zip(seqs, answers)):
            s = torch.tensor(p + a)
            ids[r, : len(s)] = s
            mask[r, : len(s)] = 1
            labels[r, len(p) : len(s)] = s[len(p) :]
        kw = dict(input_ids=ids, attention_mask=mask, labels=labels)
        idx = [i for i, *_ in items]
        if self.rung != "text":
            kw["token_type_ids"] = (ids == self.image_token).long()
        if self.rung == "oracle":
            pooled = self.oracle(self.data.classes[split][idx])
            kw["mm_encoder_outputs"] = {"image": BaseModelOutputWithPooling(pooler_output=pooled)}
        elif self.rung in ("tower", "pixels"):
            kw["pixel_values"] = normalise_images(self.data.images[split][idx])
        return kw, [len(p) for p in seqs]

    def heldout_hits(self) -> dict[str, list[bool]]:
        """family -> whether the likelier of the two answers is right, for each held-out item."""
        import torch

        items = self.data.items["test"]
        self.model.eval()
        hits = {}
        with torch.no_grad():
            for s in range(0, len(items), 64):
                chunk = items[s : s + 64]
                kw, starts = self.batch("test", chunk)
                kw.pop("labels")
                logits = self.model(**kw).logits
                for r, (_, fam, _, ans) in enumerate(chunk):
                    pair = logits[r, starts[r] - 1, self.answer_ids]
                    hits.setdefault(fam, []).append(_ANSWERS[int(pair.argmax())] == ans)
        self.model.train()
        return hits


def train_rung(
    rung: str,
    data: LadderData,
    steps: int,
    eval_every: int,
    lr: float,
    batch_size: int,
    seed: int,
    tower=None,
    progress: bool = True,
) -> list[dict]:
    """Train one rung's fresh model on the training items and score it on the held-out ones at step 0,
    every ``eval_every`` steps and at the end; one row per evaluation and family."""
    import torch
    from tqdm.auto import tqdm

    rm = RungModel(rung, data, seed, tower)
    params = rm.parameters()
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    rng = np.random.default_rng(seed)
    rows = []

    def evaluate(step, loss):
        for fam, h in rm.heldout_hits().items():
            rows.append(
                {"rung": rung, "step": step, "family": fam, "accuracy": float(np.mean(h)), "loss": loss, "n": len(h)}
            )

    rm.model.train()
    losses = []
    evaluate(0, float("nan"))
    train_items = data.items["train"]
    for step in tqdm(range(1, steps + 1), desc=f"ladder: {rung}", disable=not progress):
        chunk = [train_items[j] for j in rng.integers(len(train_items), size=batch_size)]
        kw, _ = rm.batch("train", chunk)
        loss = rm.model(**kw).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        losses.append(float(loss.detach()))
        if step % eval_every == 0 or step == steps:
            evaluate(step, float(np.mean(losses[-eval_every:])))
    return rows


def diagnostic_ladder(
    rungs=RUNGS,
    families=("presence",),
    steps: int = 600,
    eval_every: int = 100,
    n_scenes: int = 3000,
    n_heldout: int = 300,
    lr: float = 3e-4,
    batch_size: int = 32,
    seed: int = 0,
    tower=None,
    progress: bool = True,
    threads: int | None = None,
):
    """Train one fresh micro language model per rung and score it as it learns (see the module
    docstring). ``tower``: a model whose vision tower and projector the ``tower`` rung uses (frozen);
    required for that rung. Returns a DataFrame with one row per (rung, evaluation step, family)."""
    import pandas as pd
    import torch

    if "tower" in rungs and tower is None:
        raise ValueError("the 'tower' rung needs tower=<a model whose vision tower to use>, e.g. load('micro')[0]")
    bad = set(rungs) - set(RUNGS)
    if bad:
        raise UnknownName(f"unknown rungs {sorted(bad)}; the ladder has {RUNGS}")
    if threads:
        torch.set_num_threads(threads)
    data = ladder_data(families, n_scenes, n_heldout, seed, progress)
    rows = []
    for rung in rungs:
        rows += train_rung(rung, data, steps, eval_every, lr, batch_size, seed, tower, progress)
    return pd.DataFrame(rows)
