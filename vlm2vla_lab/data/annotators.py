"""The annotators that decompose a trajectory into steps (paper App. A.1), and how well they segment.

Two annotators share one interface, ``annotate(trajectory) -> list[Step]``:

- ``RuleAnnotator``: offline, no LLM; segments at gripper transitions and sustained direction
  changes and writes the text from the instruction and the action statistics.
- ``LLMAnnotator(backend)``: the paper's route: App. A.1's prompt with the trajectory log and the
  frames, sent to a pluggable backend (``GoogleGenAIBackend`` for Gemini, or any callable).

``boundary_f1`` and ``name_accuracy`` score a segmentation against the expert's own phases.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..core.actions import DECIMALS, DIRECTION_THRESHOLD, describe_motion, format_actions
from ..core.errors import MissingDependency, UserInputError
from ..core.prompts import ANNOTATOR_PROMPT
from .annotation import (
    AnnotationError,
    Step,
    parse_annotation,
    validate_annotation,
)
from .trajectories import Trajectory


def trajectory_log(trajectory: Trajectory, decimals: int = DECIMALS) -> str:
    """The text file 'trajectory_log_content' of App. A.1: the instruction and every action."""
    lines = [f"Instruction: {trajectory.instruction}", "Actions [dx, dy, dz, gripper], one per timestep:"]
    for t, a in enumerate(trajectory.actions):
        lines.append(f"{t}: " + format_actions([a], decimals)[1:-1])
    return "\n".join(lines)


def annotator_prompt(trajectory: Trajectory) -> str:
    """App. A.1's annotator prompt with this trajectory's log content filled in."""
    return ANNOTATOR_PROMPT.format(trajectory_log_content=trajectory_log(trajectory))


_PLACE = re.compile(
    r"^(?:please\s+)?(?:put|place|move|set|drop|transfer|bring)\s+(?:the\s+|a\s+)?(?P<obj>.+?)\s+"
    r"(?:on top of|onto|into|inside|on|in|to|next to|near)\s+(?:the\s+|a\s+)?(?P<tgt>.+?)\.?$",
    re.I,
)


_PICK = re.compile(
    r"^(?:please\s+)?(?:pick up|pick|grab|grasp|lift|take)\s+(?:up\s+)?(?:the\s+|a\s+)?(?P<obj>.+?)(?:\s+from\s+.*)?\.?$",
    re.I,
)


_GENERIC = re.compile(r"^(?:please\s+)?\w+\s+(?:up\s+)?(?:the\s+|a\s+)?(?P<obj>.+?)\.?$", re.I)


_SMALL = {"the", "a", "an", "of", "on", "in", "to", "onto", "into", "and", "from"}


def title_case(phrase: str) -> str:
    """A step name's casing: every word capitalised except small words after the first ('Lower the Carrot onto the Yellow Plate')."""
    words = phrase.split()
    return " ".join(w if (w.lower() in _SMALL and i) else w[:1].upper() + w[1:] for i, w in enumerate(words))


def parse_instruction(instruction: str) -> tuple[str, str | None]:
    """(object, target) named by an instruction; target is None for pick-up style tasks."""
    obj, tgt, _ = instruction_parts(instruction)[0]
    return obj, tgt


_THEN = re.compile(r",?\s+(?:and\s+)?then\s+|,\s+and\s+", re.I)


def instruction_parts(instruction: str) -> list[tuple[str, str | None, str]]:
    """The (object, target, preposition) of each part of an instruction ('..., then lift the fish')."""
    parts = []
    for text in _THEN.split(instruction.strip()):
        text = text.strip()
        if not text:
            continue
        m = _PLACE.match(text)
        if m:
            prep = (
                re.search(r"\b(on top of|onto|into|inside|on|in|to|next to|near)\b", text[m.end("obj") :], re.I)
                .group(1)
                .lower()
            )
            parts.append((m.group("obj"), m.group("tgt"), "into" if prep in ("in", "into", "inside") else "onto"))
            continue
        m = _PICK.match(text) or _GENERIC.match(text)
        parts.append(((m.group("obj") if m else text), None, ""))
    return parts or [(instruction, None, "")]


# --- the rule annotator: segments, their names, their text ------------------------------------


def direction_of(row, still: float = 0.003) -> str | None:
    """The direction of one action: 'up', 'down', 'horizontal', or None when it barely moves."""
    if np.linalg.norm(row[:3]) < still:
        return None
    horiz = np.hypot(row[0], row[1])
    if abs(row[2]) > horiz:
        return "up" if row[2] > 0 else "down"
    return "horizontal"


def direction_runs(a, s: int, e: int, min_run: int = 3, still: float = 0.003) -> list[tuple[int, int, str]]:
    """The runs of one direction in actions ``a[s:e]``, short runs (under ``min_run``) absorbed."""
    kinds = [direction_of(a[t], still) for t in range(s, e)]
    # fill still actions with the previous direction (or the next one at the start)
    known = next((k for k in kinds if k is not None), "still")
    filled = []
    for k in kinds:
        known = k or known
        filled.append(known)
    runs = []  # [start, end, kind]
    for i, k in enumerate(filled):
        if runs and runs[-1][2] == k:
            runs[-1][1] = s + i + 1
        else:
            runs.append([s + i, s + i + 1, k])
    # absorb short runs into the preceding run (or the next, at the start): sustained changes only
    changed = True
    while changed and len(runs) > 1:
        changed = False
        for i, r in enumerate(runs):
            if r[1] - r[0] < min_run:
                j = i - 1 if i > 0 else i + 1
                lo, hi = min(r[0], runs[j][0]), max(r[1], runs[j][1])
                runs[j] = [lo, hi, runs[j][2]]
                del runs[i]
                changed = True
                break
        merged = []
        for r in runs:
            if merged and merged[-1][2] == r[2]:
                merged[-1][1] = r[1]
            else:
                merged.append(r)
        runs = merged
    return [tuple(r) for r in runs]


def segment_actions(actions: np.ndarray, min_run: int = 3, still: float = 0.003) -> list[tuple[int, int, str]]:
    """[(start, end, kind)] with kind in {'grasp', 'release', 'horizontal', 'up', 'down', 'still'}."""
    a = np.asarray(actions, dtype=np.float64)
    closed = a[:, 3] < 0.5
    bounds = [0] + [t for t in range(1, len(a)) if closed[t] != closed[t - 1]] + [len(a)]
    out = []
    for s, e in zip(bounds[:-1], bounds[1:]):
        if s > 0:  # the transition action (and any still actions after it) is the grasp/release step
            k = s + 1
            while k < e and np.linalg.norm(a[k, :3]) < still:
                k += 1
            out.append((s, k, "grasp" if closed[s] else "release"))
            s = k
        if s < e:
            out.extend(direction_runs(a, s, e, min_run, still))
    return out


#: The rule annotator's step names: (pattern, kind, phase).
STEP_NAME_PATTERNS = (
    (r"Grasp the (?P<o>.+)", "grasp", None),
    (r"Release the (?P<o>.+)", "release", "after"),
    (r"Move Above the (?P<o>.+)", "horizontal", "before"),
    (r"Move Down to the (?P<o>.+)", "down", "before"),
    (r"Move to the (?P<o>.+)", "horizontal", "before"),
    (r"Lift the (?P<o>.+)", "up", "holding"),
    (r"Lower the (?P<o>.+?) (?P<p>onto|into) the (?P<t>.+)", "down", "holding"),
    (r"Lower the (?P<o>.+)", "down", "holding"),
    (r"Move the (?P<o>.+?) to the (?P<t>.+)", "horizontal", "holding"),
    (r"Move the (?P<o>.+)", "horizontal", "holding"),
    (r"Retract", "up", "after"),
)


def name_step(
    kind: str, phase: str, obj: str, tgt: str | None, first_open_kinds, prep: str = "onto"
) -> tuple[str, str]:
    """(step description, the goal used in the reasoning text) of a segment of ``kind`` in ``phase``
    ('before' the grasp, 'holding', 'after' the release)."""
    O, T, o, t = title_case(obj), (title_case(tgt) if tgt else None), obj, tgt
    if kind == "grasp":
        return f"Grasp the {O}", f"close the gripper (0) on the {o} while it sits between the fingers"
    if kind == "release":
        return f"Release the {O}", f"open the gripper (1) to let go of the {o}" + (f" {prep[:-2]} the {t}" if t else "")
    if phase == "before":
        if kind == "down" and "horizontal" in first_open_kinds:
            return f"Move Down to the {O}", f"descend (-dz) until the open fingers surround the {o}"
        if kind == "horizontal" and "down" in first_open_kinds:
            return f"Move Above the {O}", f"bring the open gripper directly above the {o}"
        if kind == "down" and set(first_open_kinds) <= {"down", "still"}:
            return f"Move Down to the {O}", f"descend (-dz) onto the {o}, which is already below the gripper"
        return f"Move to the {O}", f"bring the open gripper to the {o} so that a grasp will succeed"
    if phase == "holding":
        if kind == "up":
            return f"Lift the {O}", f"raise the {o} (+dz) so that it clears the table"
        if kind == "down":
            return (
                (f"Lower the {O} {prep} the {T}", f"lower the {o} (-dz) {prep} the {t}")
                if T
                else (f"Lower the {O}", f"lower the {o} (-dz)")
            )
        return (
            (f"Move the {O} to the {T}", f"carry the {o} until it is above the {t}")
            if T
            else (f"Move the {O}", f"carry the {o}")
        )
    return "Retract", "move the open gripper away to a safe position"


def parse_step_name(subtask: str, instruction: str):
    """(kind, phase, object, target, preposition) of one of ``name_step``'s step names."""
    for pattern, kind, phase in STEP_NAME_PATTERNS:
        m = re.fullmatch(pattern, subtask.strip())
        if m:
            break
    else:
        raise UserInputError(
            f"{subtask!r} is not a step name of the rule annotator (Move Above / Move Down to / Grasp / Lift / "
            "Move the X to the Y / Lower the X onto the Y / Release / Retract)"
        )
    groups = m.groupdict()
    obj = (groups.get("o") or "").lower()
    tgt = (groups.get("t") or "").lower() or None
    prep = groups.get("p") or "onto"
    if tgt is None:  # the instruction says where a released (or carried) object goes
        part = next((p for p in instruction_parts(instruction) if p[0].lower() == obj and p[1]), None)
        if part is not None and kind in ("release",):
            tgt, prep = part[1], part[2] or "onto"
    return kind, phase, obj or "object", tgt, prep


def step_reasoning(goal: str, motion: str, closed: bool, gripper_changes: bool) -> str:
    """The reasoning text of a step: its goal, how it moves, and what the gripper does."""
    moves = motion.split(".")[0]
    how = (
        "This needs almost no translation."
        if moves.startswith("No significant")
        else f"This requires movement that is {moves[0].lower() + moves[1:]}."
    )
    if gripper_changes:
        grip = ""
    else:
        grip = " The gripper stays closed (0) to hold the object." if closed else " The gripper stays open (1)."
    return f"The robot must {goal}. {how}{grip}"


@dataclass
class RuleAnnotator:
    """An offline annotator that needs no LLM.

    Segments a trajectory at gripper transitions and, within a gripper phase, where a new dominant
    direction (horizontal / up / down) holds for at least ``min_run`` actions; names each step from
    the instruction ('Move to the X', 'Grasp the X', 'Lift the X', 'Move the X to the Y', 'Lower the
    X onto the Y', 'Release the X', 'Retract'); writes reasoning and main movements from the step's
    total displacement; keeps the logged actions exactly.

    Attributes:
        min_run: actions a new direction must persist to open a new step.
        still: an action whose translation norm is below this (metres) has no direction.
        threshold: primary-movement threshold for the text (App. A.2: 2.5 cm).
    """

    min_run: int = 3
    still: float = 0.003
    threshold: float = DIRECTION_THRESHOLD
    name: str = "rule"

    def segment(self, actions: np.ndarray) -> list[tuple[int, int, str]]:
        """[(start, end, kind)] with kind in {'grasp', 'release', 'horizontal', 'up', 'down', 'still'}."""
        return segment_actions(actions, self.min_run, self.still)

    def motion_plan(
        self, subtask: str, chunk, previous_gripper: float | None, instruction: str, subtasks: Sequence[str] = ()
    ) -> str:
        """The motion plan m_i this annotator writes for a step named ``subtask`` whose actions are
        ``chunk`` (the step's total displacement is what matters), in an episode of ``instruction``
        whose subtask list is ``subtasks``. For a step of ``annotate``'s output this returns exactly
        its ``motion_plan``; the policy diagnostic uses it as the oracle planner, with the
        displacement from the current state to the subtask's goal.

        Raises:
            UserInputError: ``subtask`` is not one of this annotator's step names.
        """
        kind, phase, obj, tgt, prep = parse_step_name(subtask, instruction)
        names = [s.lower() for s in subtasks]
        here = names.index(subtask.lower()) if subtask.lower() in names else len(names)
        if kind == "down" and phase == "before":
            first = ["horizontal", "down"] if f"move above the {obj}" in names[:here] else ["down"]
        else:
            first = {"Move Above": ["horizontal", "down"]}.get(subtask[:10], [])
        _, goal = name_step(kind, phase, obj, tgt, first, prep)
        rows = [list(map(float, r)) for r in np.asarray(chunk, dtype=np.float64).reshape(-1, 4)]
        main = describe_motion(rows, previous_gripper, self.threshold)
        changes = previous_gripper is not None and (previous_gripper < 0.5) != (rows[-1][3] < 0.5)
        reasoning = step_reasoning(goal, main, rows[-1][3] < 0.5, changes)
        return Step(subtask, reasoning, main, rows).motion_plan

    def annotate(self, trajectory: Trajectory) -> list[Step]:
        """Steps covering every logged action, in order (validated against the trajectory)."""
        a = trajectory.actions
        parts = instruction_parts(trajectory.instruction)
        segs = self.segment(a)
        grasps = [i for i, (_, _, k) in enumerate(segs) if k == "grasp"]
        releases = [i for i, (_, _, k) in enumerate(segs) if k == "release"]
        steps, phase, cycle = [], "before", 0
        for i, (s, e, kind) in enumerate(segs):
            if kind == "grasp":
                phase = "holding"
                cycle = grasps.index(i)
            elif kind == "release":
                phase = "after"
            nxt = next((g for g in grasps if g > i), None)
            approaching = phase == "after" and nxt is not None and kind != "release" and (i - 1) not in releases
            part = parts[min(cycle + (1 if approaching else 0), len(parts) - 1)]
            obj, tgt, prep = part
            if approaching:
                # past the retract that follows a release, the robot approaches the next object
                last_release = max(r for r in releases if r < i)
                approach = [k for _, _, k in segs[last_release + 2 : nxt]]
                name, goal = name_step(kind, "before", obj, tgt, approach, prep)
            else:
                start_kinds = [k for _, _, k in segs[: grasps[0]]] if grasps else [k for _, _, k in segs]
                name, goal = name_step(kind, phase, obj, tgt, start_kinds, prep or "onto")
            if steps and steps[-1].step_description == name:  # e.g. two retract runs
                steps[-1].actions = steps[-1].actions + a[s:e].tolist()
                continue
            steps.append(Step(name, goal, "", a[s:e].tolist(), start=s))
        for st in steps:
            rows = np.asarray(st.actions)
            before = a[st.start - 1, 3] if st.start else None
            st.main_movements = describe_motion(rows, before, self.threshold)
            changes = before is not None and (before < 0.5) != (rows[-1, 3] < 0.5)
            st.reasoning = step_reasoning(st.reasoning, st.main_movements, rows[-1, 3] < 0.5, changes)
        return validate_annotation(steps, trajectory)


Backend = Callable[[str, Sequence[np.ndarray]], str]


class GoogleGenAIBackend:
    """Gemini through ``google-genai`` (the paper used Gemini 2.5 Pro, then 2.5 Flash).

    Needs ``pip install google-genai`` and an API key (argument, ``GEMINI_API_KEY`` or
    ``GOOGLE_API_KEY``). Each call sends the prompt and the frames as JPEG parts.
    """

    def __init__(self, model: str = "gemini-2.5-flash", api_key: str | None = None, temperature: float | None = None):
        key = api_key or os.environ.get("GEMINI_API_KEY") or os.environ.get("GOOGLE_API_KEY")
        if not key:
            raise UserInputError(
                "GoogleGenAIBackend needs an API key: pass api_key=... or set GEMINI_API_KEY (or GOOGLE_API_KEY)"
            )
        try:
            from google import genai
        except ImportError:
            raise MissingDependency(
                "GoogleGenAIBackend needs the google-genai package: pip install google-genai"
            ) from None
        self._genai = genai
        self.client = genai.Client(api_key=key)
        self.model = model
        self.temperature = temperature

    def __call__(self, prompt: str, images: Sequence[np.ndarray]) -> str:
        import io

        from PIL import Image

        types = self._genai.types
        parts = []
        for im in images:
            buf = io.BytesIO()
            Image.fromarray(np.asarray(im)).save(buf, format="JPEG", quality=90)
            parts.append(types.Part.from_bytes(data=buf.getvalue(), mime_type="image/jpeg"))
        parts.append(prompt)
        config = None if self.temperature is None else types.GenerateContentConfig(temperature=self.temperature)
        return self.client.models.generate_content(model=self.model, contents=parts, config=config).text


@dataclass
class LLMAnnotator:
    """App. A.1's annotation route through a pluggable backend.

    ``backend(prompt, images) -> text``. An answer that does not parse or whose actions are not the
    logged ones is retried up to ``max_retries`` times; ``attempts`` and ``retries`` count calls.

    Attributes:
        max_images: frames sent per trajectory (evenly spaced, first and last kept); None sends all.
    """

    backend: Backend
    max_retries: int = 2
    max_images: int | None = None
    name: str = "llm"
    attempts: int = 0
    retries: int = 0
    last_errors: list[str] = field(default_factory=list)

    def frames(self, trajectory: Trajectory) -> list[np.ndarray]:
        n = len(trajectory.images)
        if self.max_images is None or n <= self.max_images:
            return list(trajectory.images)
        idx = np.unique(np.linspace(0, n - 1, self.max_images).round().astype(int))
        return [trajectory.images[i] for i in idx]

    def annotate(self, trajectory: Trajectory) -> list[Step]:
        prompt = annotator_prompt(trajectory)
        images = self.frames(trajectory)
        errors = []
        for attempt in range(self.max_retries + 1):
            self.attempts += 1
            if attempt:
                self.retries += 1
            text = self.backend(prompt, images)
            try:
                steps = validate_annotation(parse_annotation(text), trajectory)
            except AnnotationError as exc:
                errors.append(str(exc))
                continue
            self.last_errors = errors
            return steps
        self.last_errors = errors
        raise AnnotationError(f"{len(errors)} answer(s) for {trajectory.trajectory_id!r} failed; last: {errors[-1]}")


def boundary_f1(predicted_starts: Iterable[int], true_starts: Iterable[int], tolerance: int = 1) -> float:
    """F1 of step boundaries (start indices > 0), each true boundary matched at most once."""
    pred = sorted({int(s) for s in predicted_starts if s > 0})
    true = sorted({int(s) for s in true_starts if s > 0})
    if not pred and not true:
        return 1.0
    used, hits = set(), 0
    for p in pred:
        match = next((t for t in true if t not in used and abs(t - p) <= tolerance), None)
        if match is not None:
            used.add(match)
            hits += 1
    if hits == 0:
        return 0.0
    precision, recall = hits / len(pred), hits / len(true)
    return 2 * precision * recall / (precision + recall)


def name_accuracy(steps: Sequence[Step], segments: Sequence, case_sensitive: bool = False) -> float:
    """Fraction of actions whose predicted step name equals the ground-truth subtask name.

    ``segments`` are ground-truth ``[name, start, end)`` triples (``metadata['segments']``).
    """
    norm = (lambda x: x) if case_sensitive else str.lower
    truth = {}
    for name, s, e in segments:
        for t in range(s, e):
            truth[t] = norm(name)
    hits = total = 0
    for st in steps:
        for t in range(st.start, st.start + len(st.actions)):
            total += 1
            hits += truth.get(t) == norm(st.step_description)
    return hits / total if total else 0.0
