"""SFT examples from D_lan (paper Eq. 1, App. A.2).

For every step i of an annotated trajectory, three examples follow the factorisation
p(a_i, m_i, l_i | o_i, L) = p(l_i | o_i, L) p(m_i | l_i, o_i) p(a_i | m_i, l_i, o_i):

1. ``subtask``: o_i and L -> the list of remaining subtasks [l_i, ..., l_{N-1}] (App. C.4's
   subtask prompt; at i = 0 this is the full list the policy predicts from o_0 at test time);
2. ``motion``: o_i and l_i -> the motion plan m_i (App. C.4's motion-planning prompt);
3. ``action``: o_i, l_i and m_i -> the merged action chunk (App. C.4's action prompt, or App.
   A.2's training prompt with ``action_prompt='appendix'``), written as language or as tokens.

and App. A.2's two augmentations:

4. ``completion``: (o_i, o_j, l_i) -> 'yes' iff j = i + 1 (one positive and one negative per step);
5. ``direction``: o_i and l_i -> 'left' / 'right' / 'none' (etc.) per axis, at the 2.5 cm threshold.

Rows are in TRL's conversational vision format: ``images`` (list of PIL images), ``prompt`` (a user
turn whose content holds one ``{'type': 'image'}`` per image, then the text) and ``completion``
(an assistant turn), plus ``kind``, ``trajectory_id`` and ``step`` for bookkeeping.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..core.actions import (
    AXES,
    AXIS_WORDS,
    DIRECTION_THRESHOLD,
    MERGE_CAP,
    TokenActionCodec,
    check_representation,
    direction_label,
    format_actions,
    merge_chunk,
)
from ..core.errors import UnknownName
from ..core.prompts import (
    ACTION_GENERATION_PROMPT,
    DIRECTION_PROMPT,
    MOTION_PLANNING_PROMPT,
    REACTIVE_PROMPT,
    SUBTASK_COMPLETION_PROMPT,
    SUBTASK_PROMPT,
    TRAINING_ACTION_PROMPT,
)
from .annotation import AnnotatedTrajectory

KINDS = ("subtask", "motion", "action", "completion", "direction")
#: Also buildable, never part of VLM2VLA's data: ``reactive`` (o_i and L -> the step's action chunk,
#: no subtask or plan), the training data of the reactive baseline (``policies.ReactivePolicy``).
EXTRA_KINDS = ("reactive",)


def _row(kind, traj_id, step, images, text, answer):
    return {
        "kind": kind,
        "trajectory_id": traj_id,
        "step": step,
        "images": images,
        "prompt": [{"role": "user", "content": [{"type": "image"} for _ in images] + [{"type": "text", "text": text}]}],
        "completion": [{"role": "assistant", "content": [{"type": "text", "text": answer}]}],
    }


def prompt_text(row: dict) -> str:
    """The user turn's text of an SFT row (after its image placeholders)."""
    return row["prompt"][0]["content"][-1]["text"]


def completion_text(row: dict) -> str:
    """The assistant turn's text of an SFT row: the training target."""
    return row["completion"][0]["content"][0]["text"]


def action_target(
    actions, representation: str = "language", codec: TokenActionCodec | None = None, cap: float = MERGE_CAP
) -> str:
    """The training target of one step's action chunk: merged (App. A.2), then written as text or tokens."""
    text = format_actions(merge_chunk(actions, cap=cap))
    if representation == "language":
        return text
    if representation == "tokens":
        return (codec or TokenActionCodec.gemma3()).encode(text)
    raise ValueError(f"representation must be 'language' or 'tokens', got {representation!r}")


def build_examples(
    annotated: Iterable[AnnotatedTrajectory],
    representation: str = "language",
    codec: TokenActionCodec | None = None,
    kinds: Iterable[str] = KINDS,
    action_prompt: str = "inference",
    merge_cap: float = MERGE_CAP,
    direction_threshold: float = DIRECTION_THRESHOLD,
    seed: int = 0,
    pil: bool = True,
) -> list[dict]:
    """SFT rows for every step of every annotated trajectory.

    Args:
        annotated: D_lan elements (``load_dlan`` or ``annotate_trajectory``).
        representation: 'language' (actions as text) or 'tokens' (digits -> ``codec`` tokens;
            App. A.3; default codec: the paper's Gemma-3 table).
        kinds: which of ``KINDS`` (or ``EXTRA_KINDS``) to emit.
        action_prompt: 'inference' (App. C.4's prompt, with the motion plan, as at test time) or
            'appendix' (App. A.2's training prompt, subtask only).
        seed: picks the negative frame j of each subtask-completion pair.
        pil: images as PIL (TRL's format); False keeps (H, W, 3) uint8 arrays.
    Returns:
        A list of row dicts (see the module docstring).
    """
    kinds = set(kinds)
    unknown = kinds - set(KINDS) - set(EXTRA_KINDS)
    if unknown:
        raise UnknownName(f"unknown example kinds {sorted(unknown)}; choose from {KINDS + EXTRA_KINDS}")
    check_representation(representation)
    if action_prompt not in ("inference", "appendix"):
        raise ValueError(f"action_prompt must be 'inference' or 'appendix', got {action_prompt!r}")
    if representation == "tokens" and codec is None:
        codec = TokenActionCodec.gemma3()
    rng = np.random.default_rng(seed)
    if pil:
        from PIL import Image

        to_image = Image.fromarray
    else:
        to_image = np.asarray
    rows: list[dict] = []
    for traj in annotated:
        tid, steps = traj.trajectory_id, traj.steps
        obs = [to_image(o) for o in traj.observations]
        names = [s.step_description for s in steps]
        n = len(steps)
        for i, step in enumerate(steps):
            o_i, l_i, m_i = obs[i], step.step_description, step.motion_plan
            if "subtask" in kinds:
                rows.append(
                    _row("subtask", tid, i, [o_i], SUBTASK_PROMPT.format(task=traj.instruction), repr(names[i:]))
                )
            if "motion" in kinds:
                rows.append(_row("motion", tid, i, [o_i], MOTION_PLANNING_PROMPT.format(subtask=l_i), m_i))
            if "action" in kinds:
                if action_prompt == "inference":
                    text = ACTION_GENERATION_PROMPT.format(subtask=l_i, reasoning=m_i)
                else:
                    text = TRAINING_ACTION_PROMPT.format(image="image", subtask=l_i)
                rows.append(
                    _row("action", tid, i, [o_i], text, action_target(step.actions, representation, codec, merge_cap))
                )
            if "reactive" in kinds:
                rows.append(
                    _row(
                        "reactive",
                        tid,
                        i,
                        [o_i],
                        REACTIVE_PROMPT.format(instruction=traj.instruction),
                        action_target(step.actions, representation, codec, merge_cap),
                    )
                )
            if "completion" in kinds:
                prompt = SUBTASK_COMPLETION_PROMPT.format(subtask=l_i)
                rows.append(_row("completion", tid, i, [o_i, obs[i + 1]], prompt, "yes"))
                others = [j for j in range(n + 1) if j != i + 1]
                j = int(others[rng.integers(len(others))])
                rows.append(_row("completion", tid, i, [o_i, obs[j]], prompt, "no"))
            if "direction" in kinds:
                for axis in AXES:
                    pos, neg = AXIS_WORDS[axis]
                    text = DIRECTION_PROMPT.format(subtask=l_i, axis=axis, positive=pos, negative=neg)
                    rows.append(
                        _row("direction", tid, i, [o_i], text, direction_label(step.actions, axis, direction_threshold))
                    )
    return rows


def examples_to_dataset(rows: list[dict]):
    """A ``datasets.Dataset`` of SFT rows (images stored with the Image feature), e.g. to push or save."""
    import datasets

    message = [
        {
            "role": datasets.Value("string"),
            "content": [{"type": datasets.Value("string"), "text": datasets.Value("string")}],
        }
    ]
    features = datasets.Features(
        {
            "kind": datasets.Value("string"),
            "trajectory_id": datasets.Value("string"),
            "step": datasets.Value("int64"),
            "images": datasets.Sequence(datasets.Image()),
            "prompt": message,
            "completion": message,
        }
    )
    clean = [
        dict(
            r,
            prompt=[
                {"role": m["role"], "content": [{"type": c["type"], "text": c.get("text")} for c in m["content"]]}
                for m in r["prompt"]
            ],
        )
        for r in rows
    ]
    return datasets.Dataset.from_list(clean, features=features)
