"""Grammar-constrained decoding: outputs that always parse.

A ``CharGrammar`` is a finite automaton over characters (``start``, ``step``, ``accepts``) with a
bounded longest sentence (``max_length``). ``GrammarLogitsProcessor`` is a transformers
``LogitsProcessor`` that, at every decoding step, masks each token whose text would leave the
output outside the grammar, and allows the end of turn only where a sentence is complete. Because
every state that is not complete has a continuation made of single-character tokens, and every
sentence is at most ``max_length`` characters, a generation with ``max_new_tokens >= max_length + 1``
always ends in a complete sentence: a format failure cannot happen (``tests/test_policy.py``).

Two grammars, the two outputs the hierarchical policy must parse:

- ``ActionChunkGrammar``: ``[[dx, dy, dz, gripper], ...]`` exactly as ``actions.format_actions``
  writes it and ``actions.parse_actions`` accepts it (1 to ``max_rows`` rows; displacements
  ``-0.0dd``, below 0.1 m, ``actions.MAX_DISPLACEMENT``; the gripper 0 or 1, as ``1.0``);
  with a ``TokenActionCodec`` the digits are the codec's tokens (actions as tokens, App. A.3).
- ``SubtaskListGrammar``: a Python list of quoted step names (``['Move to the Carrot', ...]``),
  as the subtask examples' targets are written (``repr`` of a list of strings), each name one the
  rule annotator writes (``step_names``): a fragment such as 'ld' cannot be decoded.

Allowed-token masks are cached per automaton state, so after the first episode a step costs a
dictionary look-up. The token texts come from ``token_texts`` (each token decoded after a fixed
neighbour, so SentencePiece's leading spaces survive).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from ..core.actions import TokenActionCodec

_DIGITS = frozenset("0123456789")


class CharGrammar:
    """A character automaton. Subclasses define ``start``, ``step`` and ``accepts`` over hashable states."""

    max_length: int = 0
    alphabet: frozenset | None = None  # None: any character may appear

    def start(self):
        raise NotImplementedError

    def step(self, state, ch: str):
        """The state after ``ch``, or None when ``ch`` is not allowed here."""
        raise NotImplementedError

    def accepts(self, state) -> bool:
        raise NotImplementedError

    def feed(self, state, text: str):
        for ch in text:
            state = self.step(state, ch)
            if state is None:
                return None
        return state

    def is_prefix(self, text: str) -> bool:
        return self.feed(self.start(), text) is not None

    def matches(self, text: str) -> bool:
        state = self.feed(self.start(), text)
        return state is not None and self.accepts(state)


class ActionChunkGrammar(CharGrammar):
    """``[[dx, dy, dz, g], [dx, dy, dz, g]]`` with ", " separators, as ``format_actions`` writes it.

    Args:
        max_rows: the most rows a chunk may have. The teleoperation-style demonstrations' merged
            chunks have 1 to 28 (their jitter closes a merged action at each sign change), 19% of
            them more than 8; but the policies' training rows stop at 512 tokens (about 10 rows), so
            a model never learns to end a long chunk, and 16 rows made the chunks overshoot and the
            policy diagnostic worse (docs/history.md). 8 stays until the policies train on whole long chunks.
        max_decimals: digits after the point (language actions carry 3).
    """

    def __init__(self, max_rows: int = 8, max_decimals: int = 3):
        self.max_rows, self.max_decimals = int(max_rows), int(max_decimals)
        row = 1 + 3 * (2 + self.max_decimals + 1 + 2) + (1 + 1 + self.max_decimals) + 1  # '[-0.ddd, ' x3 'g.ddd]'
        self.max_length = 2 + self.max_rows * row + 2 * (self.max_rows - 1)
        self.alphabet = frozenset("0123456789.-[], ")

    # states: ('start',) | ('end',) | (part, row, field, n)
    def start(self):
        return ("start",)

    def accepts(self, state) -> bool:
        return state == ("end",)

    def _number_done(self, row, field, ch):
        if field < 3 and ch == ",":
            return ("space", row, field, 0)
        if field == 3 and ch == "]":
            return ("rowclosed", row, 3, 0)
        return None

    def step(self, state, ch):
        kind = state[0]
        if kind == "start":
            return ("rowopen", 0, 0, 0) if ch == "[" else None
        if kind == "end":
            return None
        _, row, field, n = state
        if kind == "rowopen":
            return ("sign", row, 0, 0) if ch == "[" else None
        if kind == "sign":  # the first character of a number
            if field == 3:
                return ("int", row, 3, 1) if ch in "01" else None
            if ch == "-":
                return ("minus", row, field, 0)
            return ("int", row, field, 1) if ch == "0" else None
        if kind == "minus":
            return ("int", row, field, 1) if ch == "0" else None
        if kind == "int":  # the integer digit: then the point or the end of the number
            if ch == ".":
                return ("point", row, field, 0)
            return self._number_done(row, field, ch)
        if kind == "point":  # the first decimal is 0: a displacement below 0.1 m, a gripper of 0 or 1
            return ("frac", row, field, 1) if ch == "0" else None
        if kind == "frac":
            if n < self.max_decimals and ch in ("0" if field == 3 else _DIGITS):
                return ("frac", row, field, n + 1)
            return self._number_done(row, field, ch)
        if kind == "space":
            return ("sign", row, field + 1, 0) if ch == " " else None
        if kind == "rowclosed":
            if ch == "]":
                return ("end",)
            if ch == "," and row + 1 < self.max_rows:
                return ("rowsep", row + 1, 0, 0)
            return None
        if kind == "rowsep":
            return ("rowopen", row, 0, 0) if ch == " " else None
        raise ValueError(f"unknown state {state!r}")


def step_names(objects: Iterable[str] | None = None, containers: Iterable[str] | None = None) -> tuple[str, ...]:
    """Every step name the rule annotator writes (``RuleAnnotator``'s vocabulary: 'Move Above the
    Carrot', 'Lower the Carrot onto the Yellow Plate', 'Retract', ...) for the kitchen's objects and
    containers (default: all of ``sim.scene``'s). What the constrained subtask decoder may write
    (``constrained.SubtaskListGrammar``): a well-formed step, whatever object it names."""
    from ..data.annotators import title_case
    from ..sim.scene import CONTAINERS, OBJECTS

    objects = sorted(OBJECTS if objects is None else objects)
    containers = sorted(CONTAINERS if containers is None else containers)
    names = {"Retract"}
    for o in map(title_case, objects):
        names.update(
            f"{verb} the {o}"
            for verb in ("Move Above", "Move Down to", "Move to", "Grasp", "Lift", "Lower", "Move", "Release")
        )
        for t in map(title_case, containers):
            names.update((f"Lower the {o} onto the {t}", f"Lower the {o} into the {t}", f"Move the {o} to the {t}"))
    return tuple(sorted(names))


#: ``SubtaskListGrammar``'s default vocabulary: the rule annotator's step names (``step_names``).
KITCHEN_STEPS = "kitchen"
#: Bumped when a grammar's language changes, so that cached episode rows of constrained policies
#: (``policies._ModelPolicy.fingerprint``) are run again. 2: subtask names from the step vocabulary.
GRAMMAR_REVISION = 2


class SubtaskListGrammar(CharGrammar):
    """``['Move to the Carrot', 'Grasp the Carrot']``: 1 to ``max_items`` well-formed step names.

    Args:
        names: the step names allowed (default ``KITCHEN_STEPS``: every name the rule annotator,
            which wrote the policies' D_lan, writes for the kitchen's objects and containers: the
            format of a step, not which object a task needs); None allows any name of 1 to
            ``max_chars`` characters (no quote, backslash or line break), for a D_lan relabeled by
            another annotator.
        max_items: the most steps in a list (16: two pick-and-place parts of 8 steps each).
    """

    def __init__(self, max_items: int = 16, max_chars: int = 60, names=KITCHEN_STEPS):
        if names == KITCHEN_STEPS:
            names = step_names()
        self.names = frozenset(names) if names is not None else None
        if self.names is not None:
            if not self.names or any(
                not n or "'" in n or "\\" in n or not n.isprintable() or n[0] == " " for n in self.names
            ):
                raise ValueError(
                    "step names must be non-empty printable strings without quotes or backslashes that start with a word"
                )
            max_chars = max(len(n) for n in self.names)
            self._prefixes = frozenset(n[:k] for n in self.names for k in range(len(n) + 1))
        self.max_items, self.max_chars = int(max_items), int(max_chars)
        self.max_length = 2 + self.max_items * (self.max_chars + 2) + 2 * (self.max_items - 1)

    def start(self):
        return ("start",)

    def accepts(self, state) -> bool:
        return state == ("end",)

    def step(self, state, ch):
        kind = state[0]
        if kind == "start":
            return ("quote", 0, "") if ch == "[" else None
        if kind == "end":
            return None
        _, item, name = state
        if kind == "quote":
            return ("in", item, "") if ch == "'" else None
        if kind == "in":
            if self.names is not None:
                if ch == "'":
                    return ("after", item, "") if name in self.names else None
                return ("in", item, name + ch) if name + ch in self._prefixes else None
            n = name or 0  # free names: the state keeps the length only (a few states, each mask cached)
            if ch == "'":
                return ("after", item, "") if n else None
            if ch in "\\\n\r" or not ch.isprintable() or n >= self.max_chars:
                return None
            if not n and ch == " ":
                return None  # names start with a word
            return ("in", item, n + 1)
        if kind == "after":
            if ch == "]":
                return ("end",)
            if ch == "," and item + 1 < self.max_items:
                return ("sep", item + 1, "")
            return None
        if kind == "sep":
            return ("quote", item, "") if ch == " " else None
        raise ValueError(f"unknown state {state!r}")

    def well_formed(self, subtasks) -> bool:
        """Whether a parsed list (``generation.parse_subtasks``) is one this grammar accepts."""
        return bool(subtasks) and len(subtasks) <= self.max_items and self.matches(repr(list(subtasks)))


def token_texts(tokenizer, codec: TokenActionCodec | None = None) -> list[str | None]:
    """Each token id's text as it appears in decoded output (None for special tokens), with a
    codec's tokens read as the digits they stand for."""
    vocab = len(tokenizer)
    special = set(getattr(tokenizer, "all_special_ids", []))
    codec_ids = {}
    if codec is not None:
        for digit, tok in enumerate(codec.tokens):
            tid = tokenizer.convert_tokens_to_ids(tok)
            if isinstance(tid, int) and tid != tokenizer.unk_token_id:
                codec_ids[tid] = str(digit)
    anchor = tokenizer.encode("a", add_special_tokens=False)[:1]
    base = tokenizer.decode(anchor) if anchor else ""
    out: list[str | None] = []
    for i in range(vocab):
        if i in codec_ids:
            out.append(codec_ids[i])
            continue
        if i in special:
            out.append(None)
            continue
        text = tokenizer.decode(anchor + [i]) if anchor else tokenizer.decode([i])
        text = text[len(base) :] if text.startswith(base) else tokenizer.decode([i])
        if codec is not None:
            if any(t in text for t in codec.tokens):
                text = codec.decode(text)
            elif any(ch in _DIGITS for ch in text):
                text = None  # with tokens for digits, a plain digit is not part of the format
        out.append(text or None)
    return out


class GrammarLogitsProcessor:
    """A transformers ``LogitsProcessor`` that keeps each generated row inside ``grammar``.

    Args:
        grammar: the ``CharGrammar``.
        texts: ``token_texts(tokenizer, codec)``, one entry per token id.
        stop_ids: end-of-turn / end-of-sequence ids, allowed (alone) once a sentence is complete.

    Call ``reset()`` before each generation; the allowed-token masks are kept across generations.
    """

    def __init__(self, grammar: CharGrammar, texts: Sequence[str | None], stop_ids: Sequence[int]):
        self.grammar, self.texts, self.stop_ids = grammar, list(texts), [int(i) for i in stop_ids]
        alphabet = grammar.alphabet
        self.candidates = [i for i, t in enumerate(self.texts) if t and (alphabet is None or set(t) <= alphabet)]
        self._masks: dict = {}
        self._rows: list | None = None
        self.prompt_len = None

    def _mask(self, state, vocab: int):
        import torch

        key = (state, vocab)
        if key not in self._masks:
            allowed = [i for i in self.candidates if i < vocab and self.grammar.feed(state, self.texts[i]) is not None]
            if self.grammar.accepts(state):
                allowed += [i for i in self.stop_ids if i < vocab]
            mask = torch.ones(vocab, dtype=torch.bool)
            mask[allowed] = False  # True: forbidden
            self._masks[key] = mask
        return self._masks[key]

    def reset(self):
        self._rows, self.prompt_len = None, None

    def __call__(self, input_ids, scores):
        n_rows, length = input_ids.shape
        if self._rows is None or self.prompt_len is None or length <= self.prompt_len or len(self._rows) != n_rows:
            self.prompt_len = length  # the first call of a generation: nothing generated yet
            self._rows = [[self.grammar.start(), length, False] for _ in range(n_rows)]
        for r in range(n_rows):
            state, seen, done = self._rows[r]
            if done:
                continue
            for t in input_ids[r, seen:length].tolist():
                if t in self.stop_ids:
                    done = True
                    break
                text = self.texts[t] if t < len(self.texts) else None
                state = self.grammar.feed(state, text) if text else None
                if state is None:
                    raise RuntimeError(
                        f"token {t} left the grammar: the processor must be first in the logits processor list"
                    )
            self._rows[r] = [state, length, done]
            if not done:
                scores[r].masked_fill_(self._mask(state, scores.shape[-1]).to(scores.device), float("-inf"))
        return scores


def grammar_processor(
    processor, kind: str, codec: TokenActionCodec | None = None, **grammar_kw
) -> GrammarLogitsProcessor:
    """A ``GrammarLogitsProcessor`` for ``kind`` 'actions' or 'subtasks' and a model's processor
    (the codec applies to 'actions' only). Keep it and ``reset()`` it before each generation, so
    its per-state masks are computed once."""
    from ..models.loader import stop_token_ids, tokenizer_of

    tok = tokenizer_of(processor)
    grammar = (
        ActionChunkGrammar(**grammar_kw)
        if kind == "actions"
        else SubtaskListGrammar(**grammar_kw)
        if kind == "subtasks"
        else None
    )
    if grammar is None:
        raise ValueError(f"kind must be 'actions' or 'subtasks', got {kind!r}")
    return GrammarLogitsProcessor(grammar, token_texts(tok, codec if kind == "actions" else None), stop_token_ids(tok))


def sample_sentence(grammar: CharGrammar, rng: np.random.Generator, alphabet: str) -> str:
    """A random complete sentence of ``grammar`` built from ``alphabet`` (for tests and demos)."""
    state, out = grammar.start(), []
    while not grammar.accepts(state):
        options = [c for c in alphabet if grammar.step(state, c) is not None]
        c = options[rng.integers(len(options))]
        out.append(c)
        state = grammar.step(state, c)
    return "".join(out)
