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

import numpy as np

RUNGS = ("text", "oracle", "tower", "pixels")
FAMILIES = ("presence", "left_of")
_ANSWERS = ("yes", "no")


def ladder_questions(layout, rng: np.random.Generator, families=FAMILIES) -> list[tuple[str, str, str]]:
    """(family, question, answer) for one layout; the presence question is balanced yes/no."""
    from ..sim.scene import OBJECTS
    from .world import left_of_question, presence_question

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
        raise ValueError(f"the ladder has binary-answer families {FAMILIES}, not {sorted(unknown)}")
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
    from .world import cell_counts

    counts = cell_counts(labels, side, int(labels.max()) + 1)
    fg = counts[:, 1:]
    return np.where(fg.sum(1) > 0, fg.argmax(1) + 1, 0).astype(np.int64)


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
    from tqdm.auto import tqdm
    from transformers.modeling_outputs import BaseModelOutputWithPooling

    from ..sim.env import SEGMENT_CLASSES
    from .loader import chat_prompt, load
    from .micro import build_micro
    from .pretrain import normalise_images
    from .world import BENCH_SEED_OFFSET, render_scenes

    if "tower" in rungs and tower is None:
        raise ValueError("the 'tower' rung needs tower=<a model whose vision tower to use>, e.g. load('micro')[0]")
    bad = set(rungs) - set(RUNGS)
    if bad:
        raise ValueError(f"unknown rungs {sorted(bad)}; the ladder has {RUNGS}")
    if threads:
        torch.set_num_threads(threads)
    _, base_proc = load("micro-untrained")
    tok = base_proc.tokenizer
    probe, _ = build_micro(tok, seed=seed)
    size = probe.config.vision_config.image_size
    side = int(round(probe.config.mm_tokens_per_image**0.5))
    hidden = probe.config.text_config.hidden_size
    del probe
    train = render_scenes(range(n_scenes), size, progress, labels=True)
    test = render_scenes(range(BENCH_SEED_OFFSET, BENCH_SEED_OFFSET + n_heldout), size, progress, labels=True)

    def items(scenes, s):
        rng = np.random.default_rng(s)
        return [(i, *q) for i, sc in enumerate(scenes) for q in ladder_questions(sc.layout, rng, families)]

    tr_items, te_items = items(train, seed), items(test, seed + 1)
    images = {"train": np.stack([sc.image for sc in train]), "test": np.stack([sc.image for sc in test])}
    classes = {
        "train": torch.tensor(np.stack([token_classes(sc.labels, side) for sc in train])),
        "test": torch.tensor(np.stack([token_classes(sc.labels, side) for sc in test])),
    }
    scenes = {"train": train, "test": test}
    end = tok.convert_tokens_to_ids("<end_of_turn>")
    image_token = tok.convert_tokens_to_ids("<image_soft_token>")
    answer_ids = [tok(a, add_special_tokens=False)["input_ids"][0] for a in _ANSWERS]
    rows = []

    for rung in rungs:
        torch.manual_seed(seed)
        model, proc = build_micro(tok, seed=seed)
        if rung == "tower":
            model.model.vision_tower.load_state_dict(tower.model.vision_tower.state_dict())
            model.model.multi_modal_projector.load_state_dict(tower.model.multi_modal_projector.state_dict())
            for p in model.model.vision_tower.parameters():
                p.requires_grad_(False)
        oracle = _Oracle(len(SEGMENT_CLASSES), side * side, hidden, seed) if rung == "oracle" else None
        cache = {}

        def prompt(split, i, question):
            if rung == "text":
                question = "Objects: " + ", ".join(scenes[split][i].layout.objects) + ". " + question
            if question not in cache:
                text = (
                    chat_prompt(proc, question, 0)
                    if rung == "text"
                    else chat_prompt(proc, question, 1).replace(proc.boi_token, proc.full_image_sequence)
                )
                cache[question] = tok(text, add_special_tokens=False)["input_ids"]
            return cache[question]

        def batch(split, its):
            seqs = [prompt(split, i, q) for i, _, q, _ in its]
            answers = [tok(a, add_special_tokens=False)["input_ids"] + [end] for *_, a in its]
            n = max(len(p) + len(a) for p, a in zip(seqs, answers))
            ids = torch.full((len(its), n), tok.pad_token_id)
            labels = torch.full((len(its), n), -100)
            mask = torch.zeros((len(its), n), dtype=torch.long)
            for r, (p, a) in enumerate(zip(seqs, answers)):
                s = torch.tensor(p + a)
                ids[r, : len(s)] = s
                mask[r, : len(s)] = 1
                labels[r, len(p) : len(s)] = s[len(p) :]
            kw = dict(input_ids=ids, attention_mask=mask, labels=labels)
            idx = [i for i, *_ in its]
            if rung != "text":
                kw["token_type_ids"] = (ids == image_token).long()
            if rung == "oracle":
                kw["mm_encoder_outputs"] = {
                    "image": BaseModelOutputWithPooling(pooler_output=oracle(classes[split][idx]))
                }
            elif rung in ("tower", "pixels"):
                kw["pixel_values"] = normalise_images(images[split][idx])
            return kw, [len(p) for p in seqs]

        params = [p for p in model.parameters() if p.requires_grad] + (oracle.parameters() if oracle else [])
        opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
        rng = np.random.default_rng(seed)

        def evaluate(step, loss):
            model.eval()
            hits = {}
            with torch.no_grad():
                for s in range(0, len(te_items), 64):
                    chunk = te_items[s : s + 64]
                    kw, starts = batch("test", chunk)
                    kw.pop("labels")
                    logits = model(**kw).logits
                    for r, (_, fam, _, ans) in enumerate(chunk):
                        pair = logits[r, starts[r] - 1, answer_ids]
                        hits.setdefault(fam, []).append(_ANSWERS[int(pair.argmax())] == ans)
            model.train()
            for fam, h in hits.items():
                rows.append(
                    {
                        "rung": rung,
                        "step": step,
                        "family": fam,
                        "accuracy": float(np.mean(h)),
                        "loss": loss,
                        "n": len(h),
                    }
                )

        model.train()
        losses = []
        evaluate(0, float("nan"))
        for step in tqdm(range(1, steps + 1), desc=f"ladder: {rung}", disable=not progress):
            chunk = [tr_items[j] for j in rng.integers(len(tr_items), size=batch_size)]
            kw, _ = batch("train", chunk)
            loss = model(**kw).loss
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            losses.append(float(loss.detach()))
            if step % eval_every == 0 or step == steps:
                evaluate(step, float(np.mean(losses[-eval_every:])))
    return pd.DataFrame(rows)
