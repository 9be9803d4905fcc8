"""Action quality on held-out trajectories while a run trains: generate each validation action
row's chunk (greedy) and score it against the demonstration's (format-valid rate, displacement
error, gripper). ``finetune`` writes it to ``metrics.jsonl`` (``event: 'actions'``) every
``TrainConfig.eval_every`` steps and at the end; it is training's own check, as the validation loss
is (the closed-loop success of a policy is ``evaluation``'s)."""

from __future__ import annotations

import numpy as np

from ..core.actions import ActionParseError, TokenActionCodec, chunk_displacement, parse_actions


def score_chunks(outputs, targets, codec: TokenActionCodec | None = None) -> dict:
    """Generated action texts against the demonstrations' chunk texts (both decoded with ``codec``
    for the token representation): ``valid`` (fraction that parse as a chunk), ``mae`` (mean absolute
    error of the chunk's total [dx, dy, dz] displacement in metres, over the valid ones), ``gripper``
    (fraction of valid chunks whose final gripper value is right), ``n``."""
    errors, grip, valid = [], [], 0
    for out, target_text in zip(outputs, targets, strict=True):
        if codec is not None:
            out, target_text = codec.decode(out), codec.decode(target_text)
        target = parse_actions(target_text)
        try:
            pred = parse_actions(out)
        except ActionParseError:
            continue
        valid += 1
        errors.append(float(np.abs(np.subtract(chunk_displacement(pred), chunk_displacement(target))).mean()))
        grip.append(float(round(pred[-1][3]) == round(target[-1][3])))
    n = len(targets)
    return {
        "valid": valid / n if n else float("nan"),
        "mae": float(np.mean(errors)) if errors else float("nan"),
        "gripper": float(np.mean(grip)) if grip else float("nan"),
        "n": n,
    }


def action_quality(
    model, processor, rows, codec: TokenActionCodec | None = None, max_new_tokens: int = 320, batch_size: int = 8
) -> dict:
    """Generate (greedy) the action chunk of each held-out ``action`` row and ``score_chunks`` it."""
    from ..data.sft import completion_text, prompt_text
    from ..models.loader import generate

    rows = [r for r in rows if r["kind"] in ("action", "reactive")]
    texts = [prompt_text(r) for r in rows]
    images = [r["images"] for r in rows]
    outs = []
    for s in range(0, len(rows), batch_size):
        outs += generate(
            model, processor, texts[s : s + batch_size], images[s : s + batch_size], max_new_tokens=max_new_tokens
        )
    return score_chunks(outs, [completion_text(r) for r in rows], codec)
