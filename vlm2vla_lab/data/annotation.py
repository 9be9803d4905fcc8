"""Annotations of a trajectory (App. A.1): steps, parsing the annotator's JSON, validation.

An annotation splits a trajectory's actions into N steps, each with a subtask description l_i,
reasoning and main movements (together the motion plan m_i), and the exact logged actions of
that step. ``AnnotatedTrajectory`` is one element of D_lan.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, replace

import numpy as np

from ..core.actions import DECIMALS, fenced_blocks, quote_text, round_value
from ..core.errors import UserInputError


class AnnotationError(UserInputError):
    """An annotation that cannot be used; the message names the step and field."""


class AnnotationMismatch(AnnotationError):
    """An annotation whose actions are not exactly the trajectory's logged actions."""


@dataclass
class Step:
    """One step of an annotated trajectory.

    Attributes:
        step_description: the subtask l_i, e.g. 'Grasp Lid Handle'.
        reasoning: the annotator's chain of thought for this step.
        main_movements: a short direction summary, e.g. 'Primarily upward (+dz). Gripper remains closed (0).'
        actions: the step's raw logged actions, rows [dx, dy, dz, gripper] (metres).
        start: index of the step's first action in the trajectory (set by ``validate_annotation``).
    """

    step_description: str
    reasoning: str
    main_movements: str
    actions: list[list[float]]
    start: int | None = None

    @property
    def end(self) -> int | None:
        return None if self.start is None else self.start + len(self.actions)

    @property
    def motion_plan(self) -> str:
        """m_i: the reasoning followed by the main movements."""
        return " ".join(s for s in (self.reasoning.strip(), self.main_movements.strip()) if s)

    def to_dict(self) -> dict:
        return {
            "step_description": self.step_description,
            "reasoning": self.reasoning,
            "main_movements": self.main_movements,
            "actions": [list(map(float, a)) for a in self.actions],
            "start": -1 if self.start is None else int(self.start),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Step":
        start = d.get("start")
        return cls(
            d["step_description"],
            d.get("reasoning", ""),
            d.get("main_movements", ""),
            [list(a) for a in d["actions"]],
            None if start is None or start < 0 else int(start),
        )


@dataclass
class AnnotatedTrajectory:
    """One element of D_lan: tau_bar = {(o_i, l_i, m_i, a_i)} for i < N, plus the final frame.

    ``observations[i]`` is o_i (the frame before step i's first action); ``observations[N]`` is the
    frame after the last step.
    """

    trajectory_id: str
    instruction: str
    steps: list[Step]
    observations: list[np.ndarray]
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        if len(self.observations) != len(self.steps) + 1:
            raise AnnotationError(
                f"trajectory {self.trajectory_id!r}: {len(self.observations)} observations for {len(self.steps)} steps; expected one per step plus the final frame"
            )


_KEYS = ("step_description", "reasoning", "main_movements", "actions")
_FENCE_TAGS = ("json", "JSON", "python")


def _load_json(text: str):
    """The first JSON value in ``text``: inside a code fence if there is one, else the first [ or {.

    Linear in the length of ``text``; a value nested too deeply to decode is an ``AnnotationError``.
    """
    candidates = fenced_blocks(text, _FENCE_TAGS) or [text]
    decoder = json.JSONDecoder(strict=False)  # the paper's printed example wraps lines inside strings
    last_error = None
    for body in candidates:
        starts = [i for i in (body.find("["), body.find("{")) if i >= 0]
        if not starts:
            continue
        try:
            value, _ = decoder.raw_decode(body, min(starts))
            return value
        except json.JSONDecodeError as exc:
            last_error = exc
        except RecursionError:
            raise AnnotationError(
                f"the annotation's JSON is nested too deeply to be a list of steps: {quote_text(text, 120)}"
            ) from None
    if last_error is not None:
        raise AnnotationError(
            f"the annotation is not valid JSON ({last_error.msg} at line {last_error.lineno} column {last_error.colno}): {quote_text(text, 120)}"
        )
    raise AnnotationError(f"no JSON list of steps found in the annotation: {quote_text(text, 120)}")


def _collapse(s: str) -> str:
    return re.sub(r"\s+", " ", s).strip()


def parse_annotation(text: str) -> list[Step]:
    """Parse an annotator's answer into steps.

    Accepts the paper's output example (App. A.1, upper-case keys such as ``STEP_DESCRIPTION``) and
    the prompt's own format (lower-case keys), inside or outside a code fence, as a list of step
    objects, a single step object, or an object with a ``steps`` list. ``reasoning`` and
    ``main_movements`` are optional; ``step_description`` and ``actions`` are required.

    Raises:
        AnnotationError: naming the step (number and description) and the field that is wrong.
    """
    if not isinstance(text, str):
        raise AnnotationError(f"expected the annotation as text, got {type(text).__name__}")
    value = _load_json(text)
    if isinstance(value, dict):
        lowered = {str(k).lower(): v for k, v in value.items()}
        if "steps" in lowered:
            value = lowered["steps"]
        elif "step_description" in lowered or "actions" in lowered:
            value = [value]
        else:
            raise AnnotationError(f"expected a list of steps, got an object with keys {sorted(value)}")
    if not isinstance(value, list):
        raise AnnotationError(f"expected a list of steps, got {type(value).__name__}")
    if not value:
        raise AnnotationError("the annotation has no steps")
    steps = []
    for i, raw in enumerate(value):
        where = f"step {i}"
        if not isinstance(raw, dict):
            raise AnnotationError(
                f"{where} is a {type(raw).__name__}, not an object with 'step_description' and 'actions'"
            )
        d = {str(k).lower(): v for k, v in raw.items()}
        desc = d.get("step_description")
        if not isinstance(desc, str) or not desc.strip():
            raise AnnotationError(f"{where}: field 'step_description' is missing or empty")
        where = f"step {i} ({desc.strip()!r})"
        for key in ("reasoning", "main_movements"):
            if key in d and not isinstance(d[key], str):
                raise AnnotationError(f"{where}: field {key!r} must be a string, got {type(d[key]).__name__}")
        if "actions" not in d:
            raise AnnotationError(f"{where}: field 'actions' is missing")
        acts = d["actions"]
        if not isinstance(acts, list) or not acts:
            raise AnnotationError(f"{where}: field 'actions' must be a non-empty list of [dx, dy, dz, gripper] rows")
        rows = []
        for j, row in enumerate(acts):
            if not isinstance(row, list) or len(row) != 4:
                raise AnnotationError(
                    f"{where}: field 'actions' row {j} is {row!r}; expected 4 numbers [dx, dy, dz, gripper]"
                )
            for k, v in enumerate(row):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
                    raise AnnotationError(
                        f"{where}: field 'actions' row {j} value {k} is {repr(v)[:40]}, not a finite number"
                    )
            rows.append([float(v) for v in row])
        steps.append(
            Step(_collapse(desc), _collapse(d.get("reasoning", "")), _collapse(d.get("main_movements", "")), rows)
        )
    return steps


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an int too large for a float
        return False


def _step_array(step: Step, i: int) -> np.ndarray:
    """A step's actions as a finite (n, 4) float array, or ``AnnotationMismatch`` saying what is wrong."""
    where = f"step {i} ({step.step_description!r})"
    try:
        got = np.asarray(step.actions, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise AnnotationMismatch(f"{where}: actions are not rows of 4 numbers ({exc})") from None
    if got.ndim != 2 or got.shape[1] != 4:
        raise AnnotationMismatch(
            f"{where}: actions must be rows of 4 numbers [dx, dy, dz, gripper], got shape {got.shape}"
        )
    if not np.isfinite(got).all():
        j, k = (int(x) for x in np.argwhere(~np.isfinite(got))[0])
        raise AnnotationMismatch(f"{where}: action {j} value {k} is {got[j, k]}; actions must be finite")
    return got


def validate_annotation(steps: list[Step], trajectory, decimals: int = DECIMALS) -> list[Step]:
    """Check that the annotated actions are exactly the logged ones, in order.

    Values are compared at the log's precision: an annotated value matches when it is within half a
    unit of the last logged decimal (``decimals``, the paper logs 3) of the logged value. Returns the
    steps with ``start`` set; raises ``AnnotationMismatch`` saying where they differ.
    """
    logged = np.asarray(trajectory.actions, dtype=np.float64)
    tol = 0.5 * 10.0**-decimals + 1e-9
    total = sum(len(s.actions) for s in steps)
    t = 0
    out = []
    for i, step in enumerate(steps):
        n = len(step.actions)
        if not n:
            raise AnnotationMismatch(f"step {i} ({step.step_description!r}) has no actions")
        if t + n > len(logged):
            j = len(logged) - t
            raise AnnotationMismatch(
                f"step {i} ({step.step_description!r}) action {j} goes past the end of the trajectory: the annotation has {total} actions, {total - len(logged)} more than the {len(logged)} logged"
            )
        got = _step_array(step, i)
        bad = np.flatnonzero((np.abs(got - logged[t : t + n]) > tol).any(axis=1))
        if bad.size:
            j = int(bad[0])
            show = lambda row: [round_value(v, decimals) for v in row]
            raise AnnotationMismatch(
                f"step {i} ({step.step_description!r}) action {j} is {show(got[j])}, but logged action {t + j} is {show(logged[t + j])}"
            )
        out.append(replace(step, start=t))
        t += n
    if t != len(logged):
        raise AnnotationMismatch(
            f"the annotation covers {t} of {len(logged)} logged actions; actions {t}..{len(logged) - 1} are missing"
        )
    return out
