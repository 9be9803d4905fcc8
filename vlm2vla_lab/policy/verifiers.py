"""Verifiers: is the current subtask done? (paper Sec. 3.1.1, App. C.5.)

``OracleVerifier`` reads the simulator's state; ``LLMVerifier`` asks any backend App. C.5's question
and parses its JSON answer; ``ModelVerifier`` asks the fine-tuned model the subtask-completion
question it was trained on (App. A.2). The oracle's verdict is recorded beside any other's, so their
agreement is measured.
"""

from __future__ import annotations

import functools
import json
import re
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core.prompts import (
    SUBTASK_COMPLETION_PROMPT,
    VERIFIER_INSTRUCTIONS,
    VERIFIER_OUTPUT_EXAMPLE,
)
from .generation import (
    MAX_NEW_TOKENS,
    Generator,
    PolicyOutputError,
)


class VerifierParseError(PolicyOutputError):
    """A verifier's answer that is not App. C.5's JSON."""


def parse_verifier_json(text: str) -> dict:
    """App. C.5's verifier answer (``{"success": true, "confidence": "High", "reasoning": "..."}``),
    also inside a Markdown fence or surrounding prose.

    Raises:
        VerifierParseError: no JSON object, invalid JSON, or ``success`` missing or not a boolean.
    """
    text = text if isinstance(text, str) else ""
    quoted = text[:200]
    first, last = text.find("{"), text.rfind("}")  # the outermost braces (linear, unlike a greedy regex)
    if first < 0 or last < first:
        raise VerifierParseError(f"the verifier's answer holds no JSON object: {quoted!r}")
    try:
        value = json.loads(text[first : last + 1])
    except json.JSONDecodeError as exc:
        raise VerifierParseError(
            f"the verifier's JSON is invalid ({exc.msg} at character {exc.pos}): {quoted!r}"
        ) from None
    except RecursionError:
        raise VerifierParseError(f"the verifier's JSON is nested too deeply: {quoted!r}") from None
    if not isinstance(value, dict) or "success" not in value:
        raise VerifierParseError(f"the verifier's JSON has no 'success' field: {quoted!r}")
    if not isinstance(value["success"], bool):
        raise VerifierParseError(f"'success' must be true or false, got {value['success']!r}: {quoted!r}")
    return {"success": value["success"], "confidence": value.get("confidence"), "reasoning": value.get("reasoning")}


@functools.lru_cache(maxsize=1)
def _names():
    from ..sim.scene import CONTAINERS, OBJECTS

    return sorted(OBJECTS, key=len, reverse=True), sorted(CONTAINERS, key=len, reverse=True)


def subtask_targets(subtask: str) -> tuple[str | None, str | None]:
    """The object and the container a subtask names (``'Move the Carrot to the Yellow Plate'`` ->
    ``('carrot', 'yellow plate')``), each None when absent."""
    s = subtask.lower()
    objects, containers = _names()
    hits = [(s.find(o), o) for o in objects if re.search(rf"\b{re.escape(o)}\b", s)]
    obj = min(hits)[1] if hits else None
    cont = next((c for c in containers if re.search(rf"\b{re.escape(c)}\b", s)), None)
    return obj, cont


@dataclass
class OracleVerifier:
    """Ground truth from the simulator's ``info``: 'move above X' succeeds when the fingers are
    centred above X within ``xy_tol``; 'move to' / 'move down to X' when they also reach X's grasp
    height within ``z_tol``; 'grasp X' when X is held; 'lift X' when X is held and lifted; 'move X to
    Y' when X is above Y; 'lower X onto Y' when X is above Y and near its surface; 'release X' when
    nothing is held; 'retract' always. A subtask that names no object of the scene cannot be judged:
    the verdict is None (the policy moves on, and agreement statistics leave it out)."""

    xy_tol: float = 0.015
    z_tol: float = 0.015
    name: str = "oracle"
    #: it reads the simulator's state, not the image: its verdict is the oracle's (``Cycle.oracle``)
    reads_state = True

    def __call__(self, subtask: str, next_subtask: str | None, before: dict, after: dict, info: dict) -> bool | None:
        from ..sim.expert import grasp_height
        from ..sim.scene import CONTAINERS, OBJECTS

        s = subtask.lower()
        obj, cont = subtask_targets(subtask)
        ee = np.asarray(after["ee_pos"], float)
        held = info.get("grasped")
        if "retract" in s:
            return True
        if obj is None or obj not in info["objects"]:
            return None
        p = np.asarray(info["objects"][obj], float)
        if "release" in s:
            return held is None
        if "grasp" in s:
            return held == obj
        if "lift" in s:
            return held == obj and obj in info["episode"].lifted
        if cont is not None and cont in info["containers"]:
            c = np.asarray(info["containers"][cont], float)
            above = held == obj and np.hypot(*(p[:2] - c)) <= CONTAINERS[cont].radius
            if "lower" in s:
                return above and p[2] <= OBJECTS[obj].rest_z + CONTAINERS[cont].height + 0.05
            return above
        aligned = np.hypot(*(ee[:2] - p[:2])) <= self.xy_tol
        if "above" in s:
            return bool(aligned)
        return bool(aligned and abs(ee[2] - grasp_height(obj, p[2])) <= self.z_tol)


class LLMVerifier:
    """App. C.5's verifier: ``backend(prompt, [before, after]) -> text`` (e.g.
    ``annotators.GoogleGenAIBackend('gemini-2.5-pro')``), answered in the paper's JSON format.
    An answer that does not parse raises ``VerifierParseError`` (the policy counts it and retries the subtask)."""

    name = "llm"

    def __init__(self, backend: Callable):
        self.backend = backend

    @staticmethod
    def prompt(subtask: str, next_subtask: str | None) -> str:
        text = VERIFIER_INSTRUCTIONS.format(
            before="image 1, before",
            after="image 2, after",
            current=subtask,
            next=next_subtask or "none: this is the last subtask",
        )
        return f"{text}\n\nExpected Model Output (JSON):\n{VERIFIER_OUTPUT_EXAMPLE}"

    def __call__(self, subtask, next_subtask, before, after, info) -> bool:
        answer = self.backend(self.prompt(subtask, next_subtask), [before["image"], after["image"]])
        return parse_verifier_json(answer)["success"]


class ModelVerifier:
    """The fine-tuned model answering the subtask-completion question of its training data (App. A.2:
    the frames before and after, 'yes' or 'no'). Anything but yes/no raises ``VerifierParseError``."""

    name = "model"

    def __init__(self, model, processor, seed: int = 0):
        self.generate = Generator(model, processor)
        self.seed = seed

    def __call__(self, subtask, next_subtask, before, after, info) -> bool:
        answer = (
            self.generate(
                SUBTASK_COMPLETION_PROMPT.format(subtask=subtask),
                [before["image"], after["image"]],
                0.0,
                1.0,
                self.seed,
                MAX_NEW_TOKENS["verifier"],
            )
            .strip()
            .lower()
            .rstrip(".")
        )
        if answer not in ("yes", "no"):
            raise VerifierParseError(f"expected 'yes' or 'no' from the model verifier, got {answer!r}")
        return answer == "yes"
