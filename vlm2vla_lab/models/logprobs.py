"""How likely a model finds an action representation before any fine-tuning (the paper's Fig. 3).

- ``completion_logprobs``: the teacher-forced log-probability of each completion given its prompt
  (and images), batched: the sum, the mean per token, the token count and the per-token values.
- ``token_scores`` / ``least_likely_tokens``: each vocabulary entry's mean log-probability over a
  reference corpus, and the ``k`` least likely usable tokens as a ``TokenActionCodec`` (App. A.3:
  digits 0-9 -> the model's least likely tokens). ``frequent_tokens_codec`` and ``last_ids_codec``
  give the two other mappings of the study: random frequent tokens, and the last ids of the
  vocabulary (OpenVLA overwrites the last 256 ids of Llama's vocabulary).
- ``score_representations``: the same action chunks written as language and through codecs, as a
  long table (``model``, ``representation``, ``example_id``, ``logprob_sum``, ``logprob_per_token``,
  ``n_tokens``), and ``logprob_gap``: the mean difference with a paired bootstrap interval.

A codec token is only usable if the tokenizer keeps it whole inside an action chunk: writing the
encoded chunk and tokenising it must give the language chunk's tokens with each digit replaced by
that token's id (``atomic_in_actions``). Otherwise the 'tokens' representation would be scored on
different pieces than the ones the codec names.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from ..core.actions import TokenActionCodec
from ..core.progress import BAR_DELAY
from .loader import tokenizer_of

#: Action chunks for tokenisation checks (every digit, signs, the gripper values).
_PROBE_CHUNKS = ("[[-0.012, 0.034, -0.056, 1.0], [0.078, -0.009, 0.0, 0.0]]", "[[0.123, -0.045, 0.067, 0.0]]")
_STRUCTURE_CHARS = set("[]-., \n\t")  # a codec token may hold digits ('<unused6133>') but not these


def _prompt_batch(processor, prompts, images, chat):
    """Per-example prompt ids (images expanded) and, for a VLM, its pixel tensors."""
    from .loader import chat_prompt, is_multimodal

    tok = tokenizer_of(processor)
    ids, pixels = [], []
    for i, text in enumerate(prompts):
        imgs = list(images[i]) if images is not None and images[i] is not None else []
        if imgs and not is_multimodal(processor):
            raise ValueError("images were given but the processor is text-only; pass images=None")
        formatted = chat_prompt(processor, text, len(imgs)) if chat else text
        if imgs:
            from PIL import Image

            imgs = [im if hasattr(im, "convert") else Image.fromarray(np.asarray(im)) for im in imgs]
            enc = processor(text=[formatted], images=[imgs], return_tensors="pt", add_special_tokens=not chat)
            pixels.append(enc["pixel_values"])
            ids.append(enc["input_ids"][0].tolist())
        else:
            ids.append(tok(formatted, add_special_tokens=not chat)["input_ids"])
            pixels.append(None)
    return ids, pixels


def _padded(seqs, pad: int, left: bool = False):
    """``(ids, mask)`` tensors of token-id lists padded to the longest (on the left if ``left``)."""
    import torch

    n = max(len(q) for q in seqs)
    ids = torch.full((len(seqs), n), pad, dtype=torch.long)
    mask = torch.zeros((len(seqs), n), dtype=torch.long)
    for r, q in enumerate(seqs):
        where = slice(n - len(q), n) if left else slice(0, len(q))
        ids[r, where] = torch.tensor(q, dtype=torch.long)
        mask[r, where] = 1
    return ids, mask


def _with_images(kw: dict, pixels, ids, model, device) -> dict:
    """Add a batch's pixel values and image-token types to the forward keywords ``kw`` (a VLM)."""
    import torch

    px = [p for p in pixels if p is not None]
    if px:
        if len(px) != len(pixels):
            raise ValueError("within a batch, either every prompt has images or none has")
        kw["pixel_values"] = torch.cat(px).to(device, dtype=next(model.parameters()).dtype)
        kw["token_type_ids"] = (ids == getattr(model.config, "image_token_id", None)).long().to(device)
    return kw


def _accepts(model, name: str) -> bool:
    """Whether ``model.forward`` takes the keyword ``name`` (transformers' ``logits_to_keep``, say)."""
    import inspect

    try:
        return name in inspect.signature(model.forward).parameters
    except (TypeError, ValueError):
        return False


def completion_logprobs(
    model,
    processor,
    prompts: Sequence[str],
    completions: Sequence,
    images=None,
    batch_size: int = 8,
    chat: bool = True,
    progress: bool = False,
) -> list[dict]:
    """Teacher-forced log-probabilities of ``completions[i]`` after ``prompts[i]``.

    Args:
        prompts: user-turn texts; formatted with the model's chat template when ``chat`` (the answer
            starts where the assistant's turn starts), else used as raw text.
        completions: strings (tokenised without special tokens) or lists of token ids.
        images: per prompt, a list of images (PIL or arrays) or None; None for text-only.
        batch_size: examples per forward pass (right padding: with causal attention the padded
            positions never reach the scored ones).
    Returns:
        One dict per example: ``logprob_sum``, ``logprob_per_token`` (mean), ``n_tokens``,
        ``token_logprobs`` (list of floats).
    """
    import torch
    from tqdm.auto import tqdm

    if len(prompts) != len(completions):
        raise ValueError(f"{len(prompts)} prompts but {len(completions)} completions")
    if images is not None and len(images) != len(prompts):
        raise ValueError(f"{len(prompts)} prompts but {len(images)} image lists")
    tok = tokenizer_of(processor)
    comp_ids = [
        list(c) if not isinstance(c, str) else tok(c, add_special_tokens=False)["input_ids"] for c in completions
    ]
    if any(not c for c in comp_ids):
        raise ValueError("every completion needs at least one token")
    pad = tok.pad_token_id if tok.pad_token_id is not None else 0
    device = next(model.parameters()).device
    # Batches of similar length: completions range from a few to hundreds of tokens, and a batch is
    # padded to its longest row. The examples are scored in order of completion length and the results
    # returned in the caller's order (the scores do not depend on the batch a row is in).
    order = sorted(range(len(prompts)), key=lambda i: (len(comp_ids[i]), i))
    out = [None] * len(prompts)
    was_training = model.training
    model.eval()
    for start in tqdm(range(0, len(prompts), batch_size), desc="log-probs", disable=not progress, delay=BAR_DELAY):
        batch = order[start : start + batch_size]
        p_ids, pixels = _prompt_batch(
            processor, [prompts[i] for i in batch], None if images is None else [images[i] for i in batch], chat
        )
        c_ids = [comp_ids[i] for i in batch]
        ids, mask = _padded([p + c for p, c in zip(p_ids, c_ids)], pad)
        n = ids.shape[1]
        kw = _with_images({"input_ids": ids.to(device), "attention_mask": mask.to(device)}, pixels, ids, model, device)
        # Only the positions that predict a completion token need the vocabulary projection: the last
        # ``keep`` positions of the batch (from the shortest prompt's last token on).
        keep = n - (min(len(p) for p in p_ids) - 1)
        if _accepts(model, "logits_to_keep"):
            kw["logits_to_keep"] = keep
        with torch.no_grad():
            logits = model(**kw).logits
        offset = logits.shape[1] - n  # -(n - keep) when the model kept the tail, else 0
        for r, (p, c) in enumerate(zip(p_ids, c_ids)):
            rows = logits[
                r, offset + len(p) - 1 : offset + len(p) + len(c) - 1
            ].float()  # position t predicts token t + 1
            lp = (
                torch.log_softmax(rows, dim=-1)
                .gather(1, torch.tensor(c, device=rows.device)[:, None])[:, 0]
                .cpu()
                .numpy()
            )
            out[batch[r]] = {
                "logprob_sum": float(lp.sum()),
                "logprob_per_token": float(lp.mean()),
                "n_tokens": len(c),
                "token_logprobs": [float(v) for v in lp],
            }
    model.train(was_training)
    return out


def shared_prompt_logprobs(
    model,
    processor,
    prompts: Sequence[str],
    completion_sets: dict,
    images=None,
    batch_size: int = 8,
    chat: bool = True,
    progress: bool = False,
) -> dict:
    """``completion_logprobs`` for several completions of each prompt, the prompt run once.

    ``completion_sets``: ``{name: completions}``, each a list as long as ``prompts`` (strings or
    token-id lists), e.g. one action chunk written as language and through each codec. Each batch of
    prompts (left padded, images included) is run once into a key-value cache; every set's
    completions then continue from a copy of it. The scores equal ``completion_logprobs``' up to
    float rounding, at the cost of the completions alone plus one prompt pass.
    Returns ``{name: [one dict per example, as completion_logprobs]}``.
    """
    import copy

    import torch
    from tqdm.auto import tqdm

    if not completion_sets:
        raise ValueError("completion_sets is empty: pass {name: completions}")
    for name, comps in completion_sets.items():
        if len(comps) != len(prompts):
            raise ValueError(f"{len(prompts)} prompts but {len(comps)} completions in {name!r}")
    if images is not None and len(images) != len(prompts):
        raise ValueError(f"{len(prompts)} prompts but {len(images)} image lists")
    tok = tokenizer_of(processor)
    sets = {
        name: [list(c) if not isinstance(c, str) else tok(c, add_special_tokens=False)["input_ids"] for c in comps]
        for name, comps in completion_sets.items()
    }
    for name, comps in sets.items():
        if any(not c for c in comps):
            raise ValueError(f"every completion needs at least one token (an empty one in {name!r})")
    pad = tok.pad_token_id if tok.pad_token_id is not None else 0
    device = next(model.parameters()).device
    cache_arg = "cache" if _accepts(model, "cache") else "past_key_values"  # transformers 5 renamed it
    longest = [max(len(c[i]) for c in sets.values()) for i in range(len(prompts))]
    order = sorted(range(len(prompts)), key=lambda i: (longest[i], i))
    out = {name: [None] * len(prompts) for name in sets}
    was_training = model.training
    model.eval()
    for start in tqdm(range(0, len(prompts), batch_size), desc="log-probs", disable=not progress, delay=BAR_DELAY):
        batch = order[start : start + batch_size]
        p_ids, pixels = _prompt_batch(
            processor, [prompts[i] for i in batch], None if images is None else [images[i] for i in batch], chat
        )
        ids, mask = _padded(p_ids, pad, left=True)  # left padding: every prompt ends at the last position
        kw = _with_images(
            {
                "input_ids": ids.to(device),
                "attention_mask": mask.to(device),
                "position_ids": (mask.cumsum(1) - 1).clamp(min=0).to(device),
                "use_cache": True,
            },
            pixels,
            ids,
            model,
            device,
        )
        px = "pixel_values" in kw
        if _accepts(model, "logits_to_keep"):
            kw["logits_to_keep"] = 1
        with torch.no_grad():
            prefill = model(**kw)
        cache = getattr(prefill, cache_arg)
        first = torch.log_softmax(prefill.logits[:, -1].float(), dim=-1)  # predicts each completion's first token
        lengths = torch.tensor([len(p) for p in p_ids])
        for name, comps in sets.items():
            c_ids = [comps[i] for i in batch]
            cids, cmask = _padded(c_ids, pad)
            n_c = cids.shape[1]
            ckw = {
                "input_ids": cids.to(device),
                "attention_mask": torch.cat([mask, cmask], 1).to(device),
                "position_ids": (lengths[:, None] + torch.arange(n_c)[None]).to(device),
                cache_arg: copy.deepcopy(cache),
                "use_cache": True,
            }
            if px:
                ckw["token_type_ids"] = torch.zeros_like(cids).to(device)
            with torch.no_grad():
                logits = model(**ckw).logits
            for r, c in enumerate(c_ids):
                target = torch.tensor(c, device=logits.device)
                rest = torch.log_softmax(logits[r, : len(c) - 1].float(), dim=-1).gather(1, target[1:, None])[:, 0]
                lp = torch.cat([first[r, target[:1]], rest]).cpu().numpy()
                out[name][batch[r]] = {
                    "logprob_sum": float(lp.sum()),
                    "logprob_per_token": float(lp.mean()),
                    "n_tokens": len(c),
                    "token_logprobs": [float(v) for v in lp],
                }
    model.train(was_training)
    return out


# --- which tokens does a model find least likely? -------------------------------------------


def reference_corpus() -> list[str]:
    """Plain text for token statistics: the mini-internet's facts, questions and the paper's prompts."""
    from ..core.prompts import ACTION_GENERATION_PROMPT, MOTION_PLANNING_PROMPT, SUBTASK_PROMPT, TRAINING_ACTION_PROMPT
    from .world import text_corpus

    lines = list(text_corpus())
    lines += [
        SUBTASK_PROMPT.format(task="put the carrot in the bowl"),
        MOTION_PLANNING_PROMPT.format(subtask="Grasp the Carrot"),
        ACTION_GENERATION_PROMPT.format(
            subtask="Grasp the Carrot", reasoning="Move down to the carrot and close the gripper."
        ),
        TRAINING_ACTION_PROMPT.format(image="image", subtask="Grasp the Carrot"),
    ]
    return lines


def token_scores(model, tokenizer, corpus: Sequence[str] | None = None, batch_size: int = 8) -> np.ndarray:
    """Each vocabulary entry's mean log-probability over every position of ``corpus`` (default
    ``reference_corpus()``): low means the model rarely expects that token anywhere."""
    import torch

    tok = tokenizer_of(tokenizer)
    texts = list(corpus) if corpus is not None else reference_corpus()
    if not texts:
        raise ValueError("the reference corpus is empty")
    device = next(model.parameters()).device
    total, count = None, 0
    was_training = model.training
    model.eval()
    for start in range(0, len(texts), batch_size):
        enc = tok(texts[start : start + batch_size], return_tensors="pt", padding=True)
        with torch.no_grad():
            logits = model(
                input_ids=enc["input_ids"].to(device), attention_mask=enc["attention_mask"].to(device)
            ).logits.float()
        lp = torch.log_softmax(logits, dim=-1) * enc["attention_mask"].to(device)[..., None]
        s = lp.sum(dim=(0, 1)).cpu()
        total = s if total is None else total + s
        count += int(enc["attention_mask"].sum())
    model.train(was_training)
    return (total / count).numpy()


_RESERVED = re.compile(r"^<\|?(unused|reserved)[\w-]*\|?>$")


def _special_ids(tok) -> set[int]:
    """Control tokens (bos, eos, pad, turn and image markers...): never codec tokens. Reserved
    placeholders (``<unusedN>``, ``<|reserved_...|>``) are not control tokens: the paper uses them."""
    ids = set(tok.all_special_ids)
    for i, added in getattr(tok, "added_tokens_decoder", {}).items():
        if getattr(added, "special", False) and not _RESERVED.match(str(added)):
            ids.add(int(i))
    return ids


def atomic_in_actions(tokenizer, tokens: Sequence[str], token_ids: Sequence[int]) -> bool:
    """Whether action chunks with digit d written as ``tokens[d % len]`` tokenise to the language
    chunk's ids with each digit id replaced by ``token_ids[d % len]`` (the codec's tokens stay whole),
    for every ordered pair of the tokens side by side and beside every character of the format."""
    tok = tokenizer_of(tokenizer)
    n = len(tokens)
    digit_ids = {}
    for d in "0123456789":
        ids = tok(d, add_special_tokens=False)["input_ids"]
        if len(ids) != 1:
            return False
        digit_ids[ids[0]] = int(d)
    pairs = [f"[[-0.{a}{b}, {b}{a}.{a}, -{b}.0, 1.0]]" for a in range(n) for b in range(n)]
    for chunk in list(_PROBE_CHUNKS) + pairs:
        lang = tok(chunk, add_special_tokens=False)["input_ids"]
        if sum(i in digit_ids for i in lang) != sum(ch.isdigit() for ch in chunk):
            return False  # digits are merged with something else in the language chunk
        encoded = "".join(tokens[int(ch) % n] if ch.isdigit() else ch for ch in chunk)
        expected = [token_ids[digit_ids[i] % n] if i in digit_ids else i for i in lang]
        if tok(encoded, add_special_tokens=False)["input_ids"] != expected:
            return False
    return True


def skip_reason(
    tokenizer, i: int, tokens: Sequence[str] = (), ids: Sequence[int] = (), special: set | None = None
) -> str | None:
    """Why id ``i`` cannot stand for a digit beside the codec tokens ``tokens`` (ids ``ids``) already
    kept, or None when it can (App. A.3's choice of tokens, made explicit for a new tokenizer).
    ``special``: the tokenizer's control-token ids, when the caller has them already."""
    tok = tokenizer_of(tokenizer)
    i = int(i)
    if i in (_special_ids(tok) if special is None else special):
        return "a control token"
    if i >= len(tok):
        return "beyond the vocabulary"
    s = tok.decode([i])
    core = s[1:] if s.startswith(" ") else s  # a word-initial token (' the') may stand for a digit too
    if not core:
        return "empty (or a lone space)"
    if core.isdigit():
        return "a number"
    if not s.isprintable():
        return "not printable"
    if "\ufffd" in s:
        return "a piece of a multi-byte character (it decodes to '\ufffd')"
    if _STRUCTURE_CHARS & set(core):
        return "holds a character of the action format, a space inside it, a tab or a newline"
    overlap = next((t for t in tokens if s in t or t in s), None)
    if overlap is not None:
        return f"overlaps {overlap!r}, already kept"
    if tok(s, add_special_tokens=False)["input_ids"] != [i]:
        return "not one id when tokenized alone"
    if not atomic_in_actions(tok, list(tokens) + [s], list(ids) + [i]):
        return "splits or merges inside a chunk beside the kept tokens"
    return None


def pick_tokens(tokenizer, order: Sequence[int], k: int, vocab: int) -> tuple[list[str], list[int]]:
    """The first ``k`` ids of ``order`` whose strings can serve as codec tokens together (``skip_reason``
    says why each other id is skipped); ids at or beyond ``vocab`` are skipped too."""
    tok = tokenizer_of(tokenizer)
    special = _special_ids(tok)
    tokens, ids = [], []
    for i in order:
        i = int(i)
        if i >= vocab or skip_reason(tok, i, tokens, ids, special) is not None:
            continue
        tokens.append(tok.decode([i]))
        ids.append(i)
        if len(tokens) == k:
            return tokens, ids
    raise ValueError(f"only {len(tokens)} tokens of this vocabulary can stand for digits (need {k})")


def least_likely_tokens(
    model, tokenizer, k: int = 10, corpus: Sequence[str] | None = None, scores: np.ndarray | None = None
):
    """The ``k`` usable tokens with the lowest mean log-probability over ``corpus`` (control tokens,
    digits, the action format's characters and tokens the tokenizer would split are excluded).

    Returns ``(table, codec)``: rows of ``(token, token_id, mean_logprob)``, lowest first, and the
    ``TokenActionCodec`` that writes digit d as the d-th of them (``k`` must be 10 for the codec).
    """
    scores = token_scores(model, tokenizer, corpus) if scores is None else np.asarray(scores)
    tokens, ids = pick_tokens(
        tokenizer, np.argsort(scores, kind="stable"), k, min(len(scores), len(tokenizer_of(tokenizer)))
    )
    table = [(t, i, float(scores[i])) for t, i in zip(tokens, ids)]
    codec = (
        TokenActionCodec.from_least_likely(
            tokens,
            ids,
            source=f"{k} least likely tokens (mean log-prob over {'a given' if corpus else 'the reference'} corpus)",
        )
        if k == 10
        else None
    )
    return table, codec


def frequent_tokens_codec(
    tokenizer, corpus: Sequence[str] | None = None, top: int = 200, seed: int = 0
) -> TokenActionCodec:
    """Digits -> 10 tokens drawn at random (``seed``) from the ``top`` most frequent usable tokens of ``corpus``."""
    tok = tokenizer_of(tokenizer)
    texts = list(corpus) if corpus is not None else reference_corpus()
    counts = np.zeros(len(tok), dtype=np.int64)
    for text in texts:
        np.add.at(counts, np.asarray(tok(text, add_special_tokens=False)["input_ids"], dtype=np.int64), 1)
    frequent = [int(i) for i in np.argsort(-counts, kind="stable")[:top] if counts[i] > 0]
    order = np.random.default_rng(seed).permutation(frequent)
    tokens, ids = pick_tokens(tok, order, 10, len(tok))
    return TokenActionCodec.from_least_likely(
        tokens, ids, source=f"10 random tokens of the {top} most frequent (seed {seed})"
    )


def last_ids_codec(tokenizer, vocab_size: int | None = None) -> TokenActionCodec:
    """Digits -> the last usable ids of the vocabulary (0 -> the lowest of the ten), as OpenVLA maps its action bins."""
    tok = tokenizer_of(tokenizer)
    n = vocab_size or len(tok)
    tokens, ids = pick_tokens(tok, range(n - 1, -1, -1), 10, n)
    return TokenActionCodec.from_least_likely(
        tokens[::-1], ids[::-1], source="the last 10 usable ids of the vocabulary"
    )


# --- the study --------------------------------------------------------------------------------


def score_representations(
    model,
    processor,
    examples: Sequence[dict],
    codecs: dict,
    model_name: str,
    with_images: bool | None = None,
    batch_size: int = 8,
    progress: bool = False,
):
    """Score every example's action chunk as language and through each codec.

    ``examples``: dicts with ``prompt`` (text), ``completion`` (the language chunk), optional
    ``images`` (list) and ``example_id``. ``codecs``: ``{representation name: TokenActionCodec}``.
    ``with_images``: default True for a VLM's processor, False for a text-only tokenizer.
    Each prompt is run once for all the representations (``shared_prompt_logprobs``).
    Returns a DataFrame: ``model``, ``representation``, ``example_id``, ``logprob_sum``,
    ``logprob_per_token``, ``n_tokens``.
    """
    import pandas as pd

    from .loader import is_multimodal

    if with_images is None:  # a VLM sees the image, a text-only LM the prompt alone
        with_images = is_multimodal(processor)
    prompts = [ex["prompt"] for ex in examples]
    images = [ex.get("images") for ex in examples] if with_images else None
    ids = [ex.get("example_id", i) for i, ex in enumerate(examples)]
    sets = {
        name: [ex["completion"] if codec is None else codec.encode(ex["completion"]) for ex in examples]
        for name, codec in {"language": None, **codecs}.items()
    }
    scored = shared_prompt_logprobs(model, processor, prompts, sets, images, batch_size=batch_size, progress=progress)
    rows = []
    for name, scores in scored.items():
        for i, s in zip(ids, scores):
            rows.append(
                {
                    "model": model_name,
                    "representation": name,
                    "example_id": i,
                    "logprob_sum": s["logprob_sum"],
                    "logprob_per_token": s["logprob_per_token"],
                    "n_tokens": s["n_tokens"],
                }
            )
    return pd.DataFrame(rows)


def logprob_gap(
    df,
    a: str = "language",
    b: str = "least_likely",
    column: str = "logprob_per_token",
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> dict:
    """Mean of ``column`` for representations ``a`` and ``b`` (one model's rows), their difference
    a - b in nats, and percentile bootstrap intervals (``scipy.stats.bootstrap``: examples resampled,
    paired across a and b; ``n_boot`` resamples from ``seed``)."""
    wide = df.pivot_table(index="example_id", columns="representation", values=column)
    if a not in wide or b not in wide:
        raise ValueError(f"representations {a!r} and {b!r} must both be present, got {sorted(wide.columns)}")
    x, y = wide[a].to_numpy(), wide[b].to_numpy()
    from scipy.stats import bootstrap

    def ci(samples, statistic):
        # the same seed for each interval: the same resampled examples for a, b and their difference
        res = bootstrap(
            samples,
            statistic,
            n_resamples=n_boot,
            paired=len(samples) > 1,
            vectorized=True,
            confidence_level=level,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
        return [float(res.confidence_interval.low), float(res.confidence_interval.high)]

    def gap(u, v, axis=-1):
        return np.mean(u - v, axis=axis)

    return {
        "a": a,
        "b": b,
        "column": column,
        "n": len(x),
        "mean_a": float(x.mean()),
        "mean_b": float(y.mean()),
        "ci_a": ci((x,), np.mean),
        "ci_b": ci((y,), np.mean),
        "gap": float((x - y).mean()),
        "ci_gap": ci((x, y), gap),
    }


def action_examples(trajectories, annotator=None, limit: int | None = None, prompt: str = "appendix") -> list[dict]:
    """The study's examples from robot trajectories: relabeled into D_lan (``annotator``, default the
    rule annotator), then one row per subtask with App. A.2's training prompt (``prompt='appendix'``)
    or the test-time prompt with the motion plan ('inference'), its image, and the merged action
    chunk written as language. Rows: ``example_id``, ``prompt``, ``images``, ``completion``."""
    from ..data.annotators import RuleAnnotator
    from ..data.relabel import annotate_trajectory
    from ..data.sft import build_examples, completion_text, prompt_text

    annotator = annotator or RuleAnnotator()
    out = []
    for traj in trajectories:
        dlan = annotate_trajectory(traj, annotator)
        for row in build_examples([dlan], kinds=("action",), action_prompt=prompt):
            out.append(
                {
                    "example_id": f"{row['trajectory_id']}/{row['step']}",
                    "prompt": prompt_text(row),
                    "images": row["images"],
                    "completion": completion_text(row),
                }
            )
            if limit is not None and len(out) >= limit:
                return out
    return out


def gap_table(scores, representations=("least_likely", "frequent", "last_ids"), n_boot: int = 2000, seed: int = 0):
    """Fig. 3's gaps: per model (``scores``' ``model`` column), per alternative representation and per
    measure (log-prob per token, and per sequence), the mean log-prob of the chunks as language and
    as that representation, with paired bootstrap intervals (``logprob_gap``)."""
    import pandas as pd

    rows = []
    for model_name, sub in scores.groupby("model", sort=False):
        for rep in representations:
            for column in ("logprob_per_token", "logprob_sum"):
                g = logprob_gap(sub, "language", rep, column=column, n_boot=n_boot, seed=seed)
                rows.append(
                    {
                        "model": model_name,
                        "vs": rep,
                        "measure": column,
                        "language": g["mean_a"],
                        "language_ci": g["ci_a"],
                        "other": g["mean_b"],
                        "other_ci": g["ci_b"],
                        "gap": g["gap"],
                        "gap_ci": g["ci_gap"],
                        "n": g["n"],
                    }
                )
    return pd.DataFrame(rows)
