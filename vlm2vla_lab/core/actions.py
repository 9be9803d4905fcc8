"""Actions as language and as tokens (paper Sec. 3.1, App. A.2, App. A.3).

An *action* is one row ``[dx, dy, dz, gripper]``: end-effector displacements in metres in the
robot base frame (+x forward, +y left, +z up) and the gripper command (1 open, 0 closed).
An *action chunk* is a list of such rows.

This module holds the paper's action representations:

- ``format_actions`` / ``parse_actions``: a chunk written as language, a Python list of lists
  with 3-decimal floats (``[[-0.002, -0.004, -0.023, 1.0], [0.0, 0.0, -0.006, 1.0]]``).
- ``merge_chunk``: App. A.2's post-processing that merges small raw actions into larger ones.
- ``TokenActionCodec``: the actions-as-tokens ablation (App. A.3), digits -> least-likely tokens.
- ``direction_label`` / ``describe_motion``: direction words for the auxiliary data and motion plans.
"""

from __future__ import annotations

import ast
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import UnknownName, UserInputError

# --- paper constants (one place each) -------------------------------------------------------
#: How an action chunk is written in a completion: as language (Sec. 3.1) or as tokens (App. A.3).
REPRESENTATIONS = ("language", "tokens")


def check_representation(representation: str) -> str:
    """``representation`` if it is one of ``REPRESENTATIONS``, else ``UnknownName`` saying which are."""
    if representation not in REPRESENTATIONS:
        raise UnknownName(f"representation must be one of {REPRESENTATIONS}, got {representation!r}")
    return representation


#: App. A.2: absolute cap on any translational component of a merged action (5 cm).
MERGE_CAP = 0.05
#: App. A.2: single-axis movement threshold (2.5 cm) for direction labels and primary movements.
DIRECTION_THRESHOLD = 0.025
#: Ours (the paper gives none): below the primary threshold, a total of at least this much on an
#: axis is called a 'slight' movement in motion-plan text (the paper's 'slightly right (-dy)').
SLIGHT_THRESHOLD = 0.005
#: Language actions carry 3 decimals (App. A.2 writes them so; docs/architecture.md, "Paper constants").
DECIMALS = 3
#: App. A.3, Table 5: digit -> least-likely Gemma-3 token and its id.
GEMMA3_DIGIT_TOKENS = {str(d): (f"<unused{6133 + d}>", 262035 + d) for d in range(10)}

AXES = ("x", "y", "z")
#: Direction words per axis: (positive, negative), as in the paper's prompts.
AXIS_WORDS = {"x": ("forward", "backward"), "y": ("left", "right"), "z": ("up", "down")}
#: Adjective forms used in motion-plan sentences ('downward (-dz)').
_MOTION_WORDS = {"x": ("forward", "backward"), "y": ("left", "right"), "z": ("upward", "downward")}


class ActionParseError(UserInputError):
    """Model or annotator text that is not a list of ``[dx, dy, dz, gripper]`` rows."""


def quote_text(text: str, limit: int = 160) -> str:
    text = str(text)
    return repr(text if len(text) <= limit else text[:limit] + "...")


def _check_number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not hasattr(value, "__float__"):
        raise ValueError(f"{where} is {value!r}, not a number")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{where} is {value!r}; actions must be finite")
    return value


def _rows(chunk) -> list[list[float]]:
    """Validate a chunk (list of 4-number rows, or a (N, 4) array) into plain floats."""
    if isinstance(chunk, np.ndarray):
        if chunk.ndim == 2 and chunk.shape[1] == 4 and chunk.dtype.kind in "fi" and np.isfinite(chunk).all():
            return chunk.astype(float).tolist()
    elif isinstance(chunk, list):
        # fast path for the common case (plain lists of plain numbers); anything else is checked below
        out = []
        for row in chunk:
            if type(row) is not list or len(row) != 4:
                break
            a, b, c, d = row
            if not (
                type(a) in _PLAIN
                and type(b) in _PLAIN
                and type(c) in _PLAIN
                and type(d) in _PLAIN
                and math.isfinite(a + b + c + d)
            ):
                break
            out.append([float(a), float(b), float(c), float(d)])
        else:
            return out
    return _rows_checked(chunk)


_PLAIN = (float, int)


def _rows_checked(chunk) -> list[list[float]]:
    rows = chunk.tolist() if hasattr(chunk, "tolist") else chunk
    if not isinstance(rows, (list, tuple)):
        raise ValueError(f"an action chunk is a list of [dx, dy, dz, gripper] rows, got {type(chunk).__name__}")
    out = []
    for i, row in enumerate(rows):
        if hasattr(row, "tolist"):
            row = row.tolist()
        if not isinstance(row, (list, tuple)) or len(row) != 4:
            raise ValueError(f"action row {i} is {row!r}; expected 4 numbers [dx, dy, dz, gripper]")
        out.append([_check_number(v, f"action row {i} value {j}") for j, v in enumerate(row)])
    return out


def round_value(value: float, decimals: int = DECIMALS) -> float:
    """Round to ``decimals`` places, never returning ``-0.0``."""
    value = round(float(value), decimals)
    return 0.0 if value == 0 else value


def format_actions(chunk, decimals: int = DECIMALS) -> str:
    """Write an action chunk as language, the paper's post-processed format (App. A.2).

    >>> format_actions([[-0.0021, -0.004, -0.023, 1], [0.0, -0.0004, 0.0, 1]])
    '[[-0.002, -0.004, -0.023, 1.0], [0.0, 0.0, 0.0, 1.0]]'

    Args:
        chunk: (N, 4) rows ``[dx, dy, dz, gripper]`` (metres; gripper 1 open / 0 closed).
    Returns:
        A Python list-of-lists literal; each value rounded to ``decimals`` and written as Python
        writes a float (``repr``), so ``-0.0`` never appears.
    """
    rows = _rows(chunk)
    return "[" + ", ".join("[" + ", ".join(repr(round_value(v, decimals)) for v in r) + "]" for r in rows) + "]"


#: Ours (the paper's format is the guide, App. A.2): a parsed action moves at most this far on any
#: axis (metres). Merged actions are capped at 5 cm (``MERGE_CAP``) and the kitchen moves 3 cm a
#: step, so a larger value is malformed output, not an action; the constrained decoder
#: (``constrained.ActionChunkGrammar``) writes only values below it.
MAX_DISPLACEMENT = 0.1
#: App. A.2: the gripper value of an action, 1 open and 0 closed (continuous logs are binarised
#: when they are read, ``trajectories.binarise_gripper``).
GRIPPER_VALUES = (0.0, 1.0)

_PREFIX = re.compile(r"[A-Za-z][A-Za-z0-9 _-]{0,40}:\s*")
# a decimal number as Python or JSON writes one; no hex, no '_' digit groups, no nan or inf words
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
# the lexical pieces of a chunk: brackets, commas, whitespace, and any other run of characters
_PIECE = re.compile(r"[\[\],]|\s+|[^\s\[\],]+")


def unfence(body: str, tags: tuple[str, ...] | None = None) -> str | None:
    """The inside of a Markdown code fence that is all of ``body`` (stripped), else None.

    ``tags`` are the language tags allowed after the opening fence (None: any word). Linear in the
    length of ``body``: a fence that is never closed is simply not a fence.
    """
    if len(body) < 6 or not (body.startswith("```") and body.endswith("```")):
        return None
    inner = body[3:-3]
    i = 0
    while i < len(inner) and (inner[i].isascii() and (inner[i].isalnum() or inner[i] in "_+-")):
        i += 1
    if i and (tags is None or inner[:i] in tags):
        inner = inner[i:]
    return inner.strip()


def _unfenced_or_same(body: str) -> str:
    inner = unfence(body)
    return body if inner is None else inner


def fenced_blocks(text: str, tags: tuple[str, ...] | None = None) -> list[str]:
    """The insides of every closed Markdown code fence in ``text``, in order (linear time)."""
    parts = text.split("```")
    blocks = []
    for k in range(1, len(parts) - 1, 2):  # odd pieces lie between an opening and a closing fence
        block = unfence("```" + parts[k] + "```", tags)
        blocks.append(block if block is not None else parts[k].strip())
    return blocks


def literal_list(body: str, text: str, name: str, kind: str, error: type = ActionParseError):
    """``ast.literal_eval`` of ``body``, which must start with '[' (``name`` is what it should be,
    ``kind`` the literal it should be); failures raise ``error`` quoting ``text``."""
    if not body.startswith("["):
        raise error(f"{name} must start with '[', got {quote_text(text)}")
    try:
        return ast.literal_eval(body)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError) as exc:
        raise error(f"not {kind} ({type(exc).__name__}): {quote_text(text)}") from None


def _chunk_rows(body: str, text: str) -> list[list[str]]:
    """The number strings of a ``[[a, b, c, d], ...]`` literal, row by row (a one-pass scanner).

    Accepts whitespace anywhere and a trailing comma after a value or a row; anything else that is
    not this shape raises ``ActionParseError`` saying what was found where.
    """
    if not body.startswith("["):
        raise ActionParseError(f"an action chunk must start with '[', got {quote_text(text)}")
    rows: list[list[str]] = []
    row: list[str] | None = None
    depth, closed, expect_value = 0, False, True  # expect_value: a value (or a closing bracket) may come next
    for m in _PIECE.finditer(body):
        piece = m.group(0)
        if piece[0].isspace():
            continue
        if closed:
            raise ActionParseError(
                f"not a Python list of lists (text after the chunk at character {m.start()}): {quote_text(text)}"
            )
        if piece == "[":
            if depth == 0:
                depth = 1
            elif depth == 1 and expect_value:
                depth, row = 2, []
            elif depth == 1:
                raise ActionParseError(
                    f"not a Python list of lists (a ',' is missing before row {len(rows)}): {quote_text(text)}"
                )
            else:
                raise ActionParseError(
                    f"row {len(rows)} holds a list; a row is 4 numbers [dx, dy, dz, gripper]: {quote_text(text)}"
                )
            expect_value = True
        elif piece == "]":
            if depth == 2:
                rows.append(row)
                depth, row, expect_value = 1, None, False
            else:
                depth, closed = 0, True
        elif piece == ",":
            if expect_value:
                raise ActionParseError(
                    f"not a Python list of lists (an empty value at character {m.start()}): {quote_text(text)}"
                )
            expect_value = True
        elif depth == 2:
            if not expect_value:
                raise ActionParseError(
                    f"not a Python list of lists (a ',' is missing at character {m.start()}): {quote_text(text)}"
                )
            row.append(piece)
            expect_value = False
        elif depth == 1:
            if _NUMBER.fullmatch(piece):
                raise ActionParseError(
                    f"expected a list of rows, got one flat list of numbers (wrap a single action in another pair of brackets): {quote_text(text)}"
                )
            raise ActionParseError(
                f"row {len(rows)} starts with {piece[:20]}, not a list [dx, dy, dz, gripper]: {quote_text(text)}"
            )
    if not closed:
        raise ActionParseError(f"not a Python list of lists (a ']' is missing at the end): {quote_text(text)}")
    return rows


def parse_actions(text: str, max_displacement: float | None = MAX_DISPLACEMENT) -> list[list[float]]:
    """Parse a language action chunk back into rows of floats.

    Tolerant of whitespace, newlines, ints (``1`` for ``1.0``), a Markdown code fence, a trailing
    comma and a short leading label such as ``Actions:``. Strict about everything else (the paper's
    format, App. A.2):

    - a non-empty list of rows of exactly 4 decimal numbers (no ``0x10``, ``1_000``, ``nan``, quotes);
    - dx, dy, dz finite and at most ``max_displacement`` metres in magnitude (None: no bound);
    - the gripper exactly 0 or 1.

    Runs in time linear in the length of ``text``.

    Raises:
        ActionParseError: quoting the offending text and saying what is wrong.
    """
    if not isinstance(text, str):
        raise ActionParseError(f"expected the action chunk as text, got {type(text).__name__}")
    body = text.strip()
    body = _unfenced_or_same(body)
    label = _PREFIX.match(body)
    if label:
        body = _unfenced_or_same(body[label.end() :].strip())  # 'Actions: ```[[...]]```'
    if not body:
        raise ActionParseError(f"no action chunk found in {quote_text(text)}")
    pieces = _chunk_rows(body, text)
    if not pieces:
        raise ActionParseError(f"the action chunk is empty: {quote_text(text)}")
    for i, row in enumerate(pieces):  # shape first, then numbers, then their ranges: the most basic fault is named
        if len(row) != 4:
            raise ActionParseError(
                f"row {i} has {len(row)} values, expected 4 [dx, dy, dz, gripper]: {quote_text(text)}"
            )
    rows = []
    for i, row in enumerate(pieces):
        out = []
        for j, piece in enumerate(row):
            if not _NUMBER.fullmatch(piece):
                raise ActionParseError(f"row {i} value {j} is {piece[:20]}, not a number: {quote_text(text)}")
            v = float(piece)
            if not math.isfinite(v):
                raise ActionParseError(f"row {i} value {j} is {piece[:20]}; actions must be finite: {quote_text(text)}")
            out.append(v + 0.0)  # never -0.0
        rows.append(out)
    for i, row in enumerate(rows):
        for j, v in enumerate(row[:3]):
            if max_displacement is not None and abs(v) > max_displacement:
                raise ActionParseError(
                    f"row {i} value {j} is {v!r} m; a displacement is at most {max_displacement} m in magnitude: {quote_text(text)}"
                )
        if row[3] not in GRIPPER_VALUES:
            raise ActionParseError(
                f"row {i} gripper is {row[3]!r}; it must be 0 (closed) or 1 (open): {quote_text(text)}"
            )
    return rows


def merge_spans(actions, cap: float = MERGE_CAP) -> list[tuple[int, int]]:
    """The ``[start, end)`` index ranges of raw actions that ``merge_chunk`` sums into one action."""
    rows = _rows(actions)
    spans: list[tuple[int, int]] = []
    eps = 1e-9  # float sums like 0.045 + 0.005 must not count as exceeding the cap
    start, acc = 0, None
    for t, row in enumerate(rows):
        if acc is not None:
            gripper_changes = row[3] != acc[3]
            sign_flip = any(row[k] * acc[k] < 0 for k in range(3))
            too_big = any(abs(acc[k] + row[k]) > cap + eps for k in range(3))
            if gripper_changes or sign_flip or too_big:
                spans.append((start, t))
                start, acc = t, None
        acc = list(row) if acc is None else [acc[0] + row[0], acc[1] + row[1], acc[2] + row[2], acc[3]]
    if acc is not None:
        spans.append((start, len(rows)))
    return spans


def merge_chunk(actions, cap: float = MERGE_CAP) -> list[list[float]]:
    """Merge consecutive raw actions into larger ones (App. A.2; the rule the paper leaves open is fixed in docs/architecture.md).

    Walk the actions in order with a running sum. Close the current merged action *before* adding
    the next raw action when (a) the gripper value changes, (b) the next action's dx, dy or dz has
    the opposite sign of the running sum on that axis (both non-zero), or (c) adding it would make
    any translational component of the sum exceed ``cap`` in magnitude. A merged action is the sum
    of its raw xyz and carries their gripper value.

    Args:
        actions: (T, 4) raw rows ``[dx, dy, dz, gripper]`` in metres.
        cap: the absolute per-axis limit of a merged action (metres, paper: 5 cm).
    Returns:
        (M, 4) merged rows, M <= T; xyz sums rounded to 9 decimals to drop float noise.
    """
    rows = _rows(actions)
    out = []
    for s, e in merge_spans(rows, cap):
        xyz = [round(sum(r[k] for r in rows[s:e]), 9) + 0.0 for k in range(3)]
        out.append([*xyz, rows[s][3]])
    return out


def _axis_index(axis) -> int:
    if axis in (0, 1, 2):
        return int(axis)
    name = str(axis).lower().lstrip("+-d")
    if name in AXES:
        return AXES.index(name)
    raise UnknownName(f"axis must be one of 'x', 'y', 'z' (or 0, 1, 2), got {axis!r}")


def direction_label(chunk, axis, threshold: float = DIRECTION_THRESHOLD) -> str:
    """The direction of a chunk's total movement along one axis (App. A.2 auxiliary data).

    Returns 'forward'/'backward' (x), 'left'/'right' (y), 'up'/'down' (z), or 'none' when the
    total displacement on that axis is below ``threshold`` metres in magnitude.
    """
    k = _axis_index(axis)
    total = sum(r[k] for r in _rows(chunk))
    if abs(total) < threshold:
        return "none"
    pos, neg = AXIS_WORDS[AXES[k]]
    return pos if total > 0 else neg


def _join(words: list[str]) -> str:
    if len(words) <= 2:
        return " and ".join(words)
    return ", ".join(words[:-1]) + ", and " + words[-1]


def describe_motion(
    chunk,
    previous_gripper: float | None = None,
    threshold: float = DIRECTION_THRESHOLD,
    slight: float = SLIGHT_THRESHOLD,
) -> str:
    """A motion-plan phrase in the paper's style, from a chunk's total displacement.

    >>> describe_motion([[0.0, -0.01, -0.03, 1.0]])
    'Primarily downward (-dz) and slightly right (-dy). Gripper remains open (1).'

    An axis is *primary* when its total is at least ``threshold`` (2.5 cm) in magnitude and
    *slight* when it is at least ``slight``. The gripper sentence says whether the gripper changes
    (relative to ``previous_gripper`` when given, else within the chunk) or remains.
    """
    rows = _rows(chunk)
    if not rows:
        raise ValueError("cannot describe an empty action chunk")
    totals = [sum(r[k] for r in rows) for k in range(3)]
    primary, minor = [], []
    for k, total in enumerate(totals):
        pos, neg = _MOTION_WORDS[AXES[k]]
        word = f"{pos} (+d{AXES[k]})" if total > 0 else f"{neg} (-d{AXES[k]})"
        if abs(total) >= threshold:
            primary.append(word)
        elif abs(total) >= slight:
            minor.append(word.replace("upward", "up").replace("downward", "down"))
    if primary:
        movement = "Primarily " + _join(primary) + (f" and slightly {_join(minor)}" if minor else "") + "."
    elif minor:
        movement = "Slightly " + _join(minor) + "."
    else:
        movement = "No significant translation."
    start = rows[0][3] if previous_gripper is None else previous_gripper
    end = rows[-1][3]
    state = "open (1)" if end >= 0.5 else "closed (0)"
    if (start >= 0.5) != (end >= 0.5):
        grip = f"{'Open' if end >= 0.5 else 'Close'} gripper ({int(end >= 0.5)}). Gripper changes to {int(end >= 0.5)}."
    else:
        grip = f"Gripper remains {state}."
    return f"{movement} {grip}"


@dataclass(frozen=True)
class TokenActionCodec:
    """Digits <-> reserved tokens, the actions-as-tokens ablation (App. A.3).

    Every digit 0-9 of a language action chunk is replaced by one token string; every other
    character ('[', '-', '.', ',', ' ') stays. ``decode(encode(text)) == text`` exactly.

    Attributes:
        tokens: the ten token strings, ``tokens[d]`` stands for digit ``d``.
        token_ids: their ids in the model's vocabulary, when known.
        source: where the mapping came from (e.g. 'paper App. A.3' or how it was computed).
    """

    tokens: tuple[str, ...]
    token_ids: tuple[int, ...] | None = None
    source: str = ""
    _pattern: re.Pattern = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        tokens = tuple(self.tokens)
        object.__setattr__(self, "tokens", tokens)
        if len(tokens) != 10:
            raise ValueError(f"a digit codec needs exactly 10 tokens (for 0-9), got {len(tokens)}")
        if any(not isinstance(t, str) or not t for t in tokens):
            raise ValueError("codec tokens must be non-empty strings")
        if len(set(tokens)) != 10:
            raise ValueError(f"codec tokens must be distinct, got {tokens}")
        for a in tokens:
            for b in tokens:
                if a != b and a in b:
                    raise ValueError(f"codec token {a!r} is part of {b!r}; decoding would be ambiguous")
            if len(a) == 1 and a in "0123456789[]-., \n":
                raise ValueError(f"codec token {a!r} collides with a character of the action format")
        if self.token_ids is not None:
            ids = tuple(int(i) for i in self.token_ids)
            if len(ids) != 10:
                raise ValueError(f"token_ids must have 10 entries, got {len(ids)}")
            object.__setattr__(self, "token_ids", ids)
        alternatives = "|".join(re.escape(t) for t in sorted(tokens, key=len, reverse=True))
        object.__setattr__(self, "_pattern", re.compile(alternatives))

    @classmethod
    def gemma3(cls) -> "TokenActionCodec":
        """The paper's mapping for Gemma-3: 0 -> ``<unused6133>`` ... 9 -> ``<unused6142>``."""
        pairs = [GEMMA3_DIGIT_TOKENS[str(d)] for d in range(10)]
        return cls(tuple(t for t, _ in pairs), tuple(i for _, i in pairs), source="paper App. A.3, Table 5")

    @classmethod
    def from_least_likely(
        cls, tokens: Sequence[str], token_ids: Sequence[int] | None = None, source: str = "least likely tokens"
    ) -> "TokenActionCodec":
        """A codec for any tokenizer: ``tokens[d]`` (e.g. the d-th least likely token) encodes digit d."""
        return cls(tuple(tokens), None if token_ids is None else tuple(token_ids), source=source)

    def encode(self, text: str) -> str:
        """Replace every digit by its token; other characters are kept."""
        if self._pattern.search(text):
            raise ValueError(
                f"text already contains a codec token, so encoding would not round-trip: {quote_text(text)}"
            )
        return "".join(self.tokens[ord(c) - 48] if "0" <= c <= "9" else c for c in text)

    def decode(self, text: str) -> str:
        """Replace every codec token by its digit (the exact inverse of ``encode``)."""
        lookup = {t: str(d) for d, t in enumerate(self.tokens)}
        return self._pattern.sub(lambda m: lookup[m.group(0)], text)

    def to_json(self) -> str:
        return json.dumps(
            {
                "tokens": list(self.tokens),
                "token_ids": None if self.token_ids is None else list(self.token_ids),
                "source": self.source,
            }
        )

    @classmethod
    def from_json(cls, text: str) -> "TokenActionCodec":
        data = json.loads(text)
        return cls(
            tuple(data["tokens"]),
            None if data.get("token_ids") is None else tuple(data["token_ids"]),
            data.get("source", ""),
        )


def chunk_displacement(chunk: Iterable) -> list[float]:
    """Total [dx, dy, dz] of a chunk in metres."""
    rows = _rows(list(chunk))
    return [sum(r[k] for r in rows) for k in range(3)]
