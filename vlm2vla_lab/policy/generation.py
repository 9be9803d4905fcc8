"""Generation for the policies: the paper's sampling settings (App. C.4), the requests an episode
yields, and the generator that answers them one at a time or batched across episodes in lockstep.

An episode is a generator (``Policy.episode``) that yields each generation it needs as a
``GenRequest`` and is sent the text back: ``drive`` runs one alone, ``lockstep`` runs many
together and answers the requests of one kind in one batched call (``Generator.batch``).
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..core.actions import TokenActionCodec, literal_list, quote_text


@dataclass(frozen=True)
class Sampling:
    """Decoding temperatures per stage, nucleus ``top_p``; a temperature of 0 is greedy."""

    subtask_in: float = 0.5  # subtasks of an in-distribution task
    subtask_out: float = 1.0  # subtasks of an out-of-distribution task
    motion: float = 0.1
    action: float = 0.5
    top_p: float = 0.95
    retry_temperature: float = 0.7  # a greedy stage resamples at this temperature when it retries


#: Sec. 3.1 / App. C.4: top-p 0.95; temperature 0.5 (1.0 out of distribution) for subtasks, 0.1 for
#: motion plans, 0.5 for actions.
PAPER_SAMPLING = Sampling()


#: Greedy decoding everywhere (for tests and deterministic demos).
GREEDY = Sampling(0.0, 0.0, 0.0, 0.0, 1.0)


MAX_NEW_TOKENS = {"subtasks": 160, "motion": 96, "actions": 200, "verifier": 4}


class PolicyOutputError(ValueError):
    """Model output that cannot be used (an unparseable subtask list or verifier answer)."""


def parse_subtasks(text: str) -> list[str]:
    """A subtask list as the subtask examples write it (``['Move to the Carrot', 'Grasp the Carrot']``).

    Raises:
        PolicyOutputError: saying what is wrong, quoting the text.
    """
    text = text or ""
    value = literal_list(text.strip(), text, "a subtask list", "a Python list of strings", PolicyOutputError)
    if not isinstance(value, list) or not value:
        raise PolicyOutputError(f"expected a non-empty list of subtask names, got {quote_text(text)}")
    if not all(isinstance(v, str) and v.strip() for v in value):
        raise PolicyOutputError(f"every subtask must be a non-empty string: {quote_text(text)}")
    return [v.strip() for v in value]


@dataclass(frozen=True)
class GenRequest:
    """One generation a policy's episode asks for: what ``Generator.__call__`` takes. An episode
    (``Policy.episode``) yields these and is sent back the generated text, so that one episode can be
    driven alone (``drive``) or many in lockstep, one batched call per round (``closed_loop.run_suite``'s
    ``batch_size``). ``share_prefix``: the request may reuse the key/value cache of its images'
    prefix computed for an earlier request on the same images (the motion and action prompts of one
    cycle, ``reuse_prefix=True``); batched generation ignores it."""

    text: str
    images: tuple
    temperature: float
    top_p: float
    seed: int
    max_new_tokens: int
    grammar: str | None = None
    codec: TokenActionCodec | None = None
    share_prefix: bool = False

    def batch_key(self) -> tuple:
        """Requests with the same key can be generated in one batched call."""
        return (
            self.grammar,
            self.codec.to_json() if self.codec is not None else None,
            self.temperature,
            self.top_p,
            self.max_new_tokens,
            len(self.images),
        )


class Generator:
    """One model's text generation for the policy: a prompt with images, optionally from a cached
    prefix and under a grammar; each call seeded."""

    def __init__(self, model, processor):
        self.model, self.processor = model, processor
        self._grammars: dict = {}  # (kind, codec) -> GrammarLogitsProcessor, whose per-state masks carry over between calls

    def inputs(self, text: str, images: Sequence) -> dict:
        from PIL import Image

        from ..models.loader import chat_prompt, encode, is_multimodal

        imgs = (
            [Image.fromarray(np.asarray(im)) if not hasattr(im, "convert") else im for im in images]
            if is_multimodal(self.processor)
            else []
        )
        prompt = chat_prompt(self.processor, text, len(imgs))
        return encode(self.processor, [prompt], [imgs] if imgs else None).to(self.model.device)

    def prefix_length(self, inputs) -> int:
        """Tokens up to and including the last image token block (0: no image)."""
        from ..models.loader import tokenizer_of

        tok = tokenizer_of(self.processor)
        ids = inputs["input_ids"][0].tolist()
        for marker in ("<end_of_image>", "<image>", "<image_soft_token>"):
            tid = tok.convert_tokens_to_ids(marker)
            if isinstance(tid, int) and tid != tok.unk_token_id and tid in ids:
                return len(ids) - ids[::-1].index(tid)
        return 0

    def prefix_cache(self, inputs, n: int):
        """The key/value cache of the first ``n`` tokens (image included)."""
        import torch
        from transformers import DynamicCache

        sliced = {
            k: (v[:, :n] if k in ("input_ids", "attention_mask", "token_type_ids") else v) for k, v in inputs.items()
        }
        cache = DynamicCache(config=self.model.config)
        with torch.no_grad():
            self.model(**sliced, cache=cache, use_cache=True)  # fills ``cache`` in place
        return cache

    def __call__(
        self,
        text: str,
        images: Sequence,
        temperature: float,
        top_p: float,
        seed: int,
        max_new_tokens: int,
        grammar: str | None = None,
        codec: TokenActionCodec | None = None,
        prefix=None,
    ) -> str:
        import torch

        from ..models.loader import stop_token_ids, tokenizer_of

        tok = tokenizer_of(self.processor)
        inputs = self.inputs(text, images)
        gen = dict(max_new_tokens=max_new_tokens, pad_token_id=tok.pad_token_id, eos_token_id=stop_token_ids(tok))
        if grammar is not None:
            self._processor_for(grammar, codec, max_new_tokens, gen)
        if temperature > 0:
            gen.update(do_sample=True, temperature=temperature, top_p=top_p)
        else:
            gen.update(do_sample=False)
        if prefix is not None:
            n, cache, ids = prefix
            if inputs["input_ids"][0, :n].tolist() != ids:
                raise RuntimeError("the prompt does not start with the cached prefix")
            gen["cache"] = copy.deepcopy(cache)
            inputs = {
                k: v for k, v in inputs.items() if k not in ("pixel_values", "token_type_ids", "pixel_attention_mask")
            }
        torch.manual_seed(seed)
        with torch.no_grad():
            out = self.model.generate(**inputs, **gen)
        return self._decode(out[0, inputs["input_ids"].shape[1] :], codec)

    def request(self, req: GenRequest, prefix=None) -> str:
        """``req``'s text, one call."""
        return self(
            req.text,
            list(req.images),
            req.temperature,
            req.top_p,
            req.seed,
            req.max_new_tokens,
            grammar=req.grammar,
            codec=req.codec,
            prefix=prefix,
        )

    def _processor_for(self, grammar, codec, max_new_tokens, gen: dict) -> None:
        from .constrained import grammar_processor

        key = (grammar, codec.to_json() if codec is not None else None)
        if key not in self._grammars:
            self._grammars[key] = grammar_processor(self.processor, grammar, codec)
        proc = self._grammars[key]
        proc.reset()
        gen["logits_processor"] = [proc]
        gen["max_new_tokens"] = max(max_new_tokens, proc.grammar.max_length + 1)

    def _decode(self, new, codec) -> str:
        from ..models.loader import stop_token_ids, tokenizer_of

        tok = tokenizer_of(self.processor)
        keep_special = codec is not None  # a codec's tokens may be special tokens of the tokenizer
        text_out = tok.decode(new, skip_special_tokens=not keep_special)
        if keep_special:
            for t in stop_token_ids(tok) + [tok.pad_token_id]:
                s = tok.convert_ids_to_tokens(t) if t is not None else None
                if s:
                    text_out = text_out.replace(s, "")
        return text_out.strip()

    def batch(self, requests: Sequence[GenRequest]) -> list[str]:
        """The texts for several requests of one ``GenRequest.batch_key`` in one batched ``generate``
        call (left-padded prompts). Greedy requests give what one call each gives; sampled ones are
        drawn from one stream seeded with the first request's seed, so they differ from one-at-a-time
        draws in the way two seeds do."""
        import torch
        from PIL import Image

        from ..models.loader import chat_prompt, encode, is_multimodal, stop_token_ids, tokenizer_of

        if not requests:
            return []
        keys = {r.batch_key() for r in requests}
        if len(keys) > 1:
            raise ValueError(
                f"a batch needs requests of one kind (grammar, codec, temperature, top_p, max_new_tokens, images); got {len(keys)}"
            )
        first = requests[0]
        tok = tokenizer_of(self.processor)
        multimodal = is_multimodal(self.processor)
        imgs = [
            [Image.fromarray(np.asarray(im)) if not hasattr(im, "convert") else im for im in r.images]
            if multimodal
            else []
            for r in requests
        ]
        prompts = [chat_prompt(self.processor, r.text, len(i)) for r, i in zip(requests, imgs)]
        side, tok.padding_side = tok.padding_side, "left"  # generation continues every row from its last token
        try:
            inputs = encode(self.processor, prompts, imgs if any(imgs) else None).to(self.model.device)
        finally:
            tok.padding_side = side
        gen = dict(max_new_tokens=first.max_new_tokens, pad_token_id=tok.pad_token_id, eos_token_id=stop_token_ids(tok))
        if first.grammar is not None:
            self._processor_for(first.grammar, first.codec, first.max_new_tokens, gen)
        if first.temperature > 0:
            gen.update(do_sample=True, temperature=first.temperature, top_p=first.top_p)
        else:
            gen.update(do_sample=False)
        torch.manual_seed(first.seed)
        with torch.no_grad():
            out = self.model.generate(**inputs, **gen)
        n = inputs["input_ids"].shape[1]
        return [self._decode(out[k, n:], first.codec) for k in range(len(requests))]

    def answer_logprobs(self, text: str, images: Sequence, answer: str) -> list[float]:
        """Teacher-forced log-probability of each token of ``answer`` after the prompt (how sure the
        model is of a given output, not what it samples)."""
        import torch
        from PIL import Image

        from ..models.loader import chat_prompt, encode, is_multimodal, tokenizer_of

        imgs = (
            [Image.fromarray(np.asarray(im)) if not hasattr(im, "convert") else im for im in images]
            if is_multimodal(self.processor)
            else []
        )
        prompt = chat_prompt(self.processor, text, len(imgs))
        prompt_ids = encode(self.processor, [prompt], [imgs] if imgs else None)["input_ids"][0].tolist()
        n = len(prompt_ids)
        full = encode(self.processor, [prompt + answer], [imgs] if imgs else None).to(self.model.device)
        with torch.no_grad():
            logp = self.model(**full).logits[0].float().log_softmax(-1)
        ids = full["input_ids"][0]
        if ids[:n].tolist() != prompt_ids:
            raise RuntimeError(f"the answer changes the prompt's tokens ({tokenizer_of(self.processor).name_or_path})")
        return [float(logp[t - 1, ids[t]]) for t in range(n, len(ids))]

    def shared_prefix(self, images) -> tuple:
        """``(n, cache, ids)`` for the chat header and the images (what the motion and action prompts share)."""
        inputs = self.inputs(" ", images)
        n = self.prefix_length(inputs)
        if n == 0:
            return None
        return n, self.prefix_cache(inputs, n), inputs["input_ids"][0, :n].tolist()


_START = object()


def lockstep(generate: Generator, steps, width: int | None = None):
    """Drive several generators of ``GenRequest``s together (episodes, or one stage of many): each
    round, every pending request is gathered, those of one ``GenRequest.batch_key`` are generated in
    one ``generate.batch`` call, and each generator is sent its text. Yields ``(key, result)`` as
    each generator returns.

    ``steps``: a dict ``key -> generator`` or an iterable of ``(key, generator)`` pairs, taken
    lazily; with ``width``, at most that many run at once and a finished one's place goes to the next
    (so a long episode holds up no batch: continuous batching)."""
    source = iter(steps.items() if isinstance(steps, dict) else steps)
    live: dict = {}

    def take():
        new = []
        while width is None or len(live) < width:
            try:
                k, gen = next(source)
            except StopIteration:
                break
            live[k] = gen
            new.append((k, _START))
        return new

    queue = take()
    while queue:
        pending = {}
        while queue:
            k, text = queue.pop(0)
            try:
                req = next(live[k]) if text is _START else live[k].send(text)
            except StopIteration as stop:
                del live[k]
                yield k, stop.value
                queue += take()
                continue
            pending[k] = req
        groups: dict = {}
        for k, req in pending.items():
            groups.setdefault(req.batch_key(), []).append(k)
        for keys in groups.values():
            queue += list(zip(keys, generate.batch([pending[k] for k in keys])))


def seed_stream(seed: int) -> Callable[[], int]:
    """The seeds of one episode's generation calls: ``seed * 100_003 + k`` for the k-th call (k = 1, 2, ...)."""
    calls = itertools.count(1)
    return lambda: seed * 100_003 + next(calls)
