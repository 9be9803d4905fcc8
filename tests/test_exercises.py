"""The notebooks' exercises: every check fails on its stub and passes on its worked solution."""

import json
from pathlib import Path

import pytest

from vlm2vla_lab.teaching import exercises

ROOT = Path(__file__).parents[1]
NOTEBOOKS = ROOT / "notebooks"


def _cells(path, tag):
    """{exercise name: code} of the cells tagged ``tag`` and ``exercise:<name>``."""
    out = {}
    for cell in json.loads(path.read_text())["cells"]:
        tags = cell.get("metadata", {}).get("tags", [])
        if cell["cell_type"] == "code" and tag in tags:
            name = next(t.split(":", 1)[1] for t in tags if t.startswith("exercise:"))
            out[name] = "".join(cell["source"])
    return out


def _run(code, ns):
    """Execute a cell whose last line is the check; return the check's result."""
    body, last = code.rsplit("\n", 1)
    exec(body, ns)
    return eval(last, ns)


def _by_notebook():
    found = {}
    for name, (stem, level, check) in exercises.EXERCISES.items():
        found.setdefault(stem, []).append(name)
    return found


def test_every_numbered_notebook_has_two_to_four_exercises_with_stub_and_solution():
    numbered = sorted(p.stem for p in NOTEBOOKS.glob("[0-9]*.ipynb"))
    assert sorted(_by_notebook()) == numbered
    for stem, names in _by_notebook().items():
        assert 2 <= len(names) <= 4, stem
        assert sorted(_cells(NOTEBOOKS / f"{stem}.ipynb", "exercise")) == sorted(names), stem
        assert sorted(_cells(NOTEBOOKS / "solutions" / f"{stem}.ipynb", "solution")) == sorted(names), stem


@pytest.mark.parametrize("stem", sorted(_by_notebook()))
def test_stubs_fail_their_checks(stem):
    ns = {}  # the cells run in order, in one namespace, as in the notebook
    for name, code in _cells(NOTEBOOKS / f"{stem}.ipynb", "exercise").items():
        result = _run(code, ns)
        assert isinstance(result, exercises.CheckResult) and result.name == name
        assert not result, result
        assert "not implemented" in result.message or "fill in" in result.message, result


@pytest.mark.parametrize("stem", sorted(_by_notebook()))
def test_solutions_pass_their_checks(stem, monkeypatch):
    monkeypatch.chdir(NOTEBOOKS / "solutions")  # solutions read files relative to their notebook
    ns = {}
    for name, code in _cells(NOTEBOOKS / "solutions" / f"{stem}.ipynb", "solution").items():
        result = _run(code, ns)
        assert result and result.name == name, result


def test_checks_explain_specific_mistakes():
    import math

    import torch

    def wald(k, n):
        p = k / n
        h = 1.96 * math.sqrt(p * (1 - p) / n)
        return max(0, p - h), min(1, p + h)

    r = exercises.check_wilson(wald)
    assert not r and "Wald" in r.message and "0/30" in r.message
    r = exercises.check_mean_logprob(lambda logits, t: float(logits[torch.arange(len(t)), t].mean()))
    assert not r and "raw logit" in r.message
    r = exercises.check_mean_logprob(
        lambda logits, t: float(torch.log_softmax(logits, -1)[torch.arange(len(t)), t].sum())
    )
    assert not r and "sum" in r.message
    r = exercises.check_merge_counts({0.02: 6, 0.05: 4, 0.10: 4})
    assert not r and "cap 0.1" in r.message
    r = exercises.check_lowest_retention("MMMU")
    assert not r and "one benchmark is lower" in r.message
    r = exercises.check_lowest_retention("nonsense")
    assert not r and "not a column" in r.message
    r = exercises.check_decomposition_rule(
        lambda text: bool(text) and "banana" in text.lower() and "pot" in text.lower()
    )
    assert not r and "whole words" in r.message
    r = exercises.check_grad_accumulation({1: 8, 2: 4, 4: 4, 8: 1})
    assert not r and "4 GPU" in r.message
    r = exercises.check_merge_chunk(lambda raw, cap: [raw[0]])
    assert not r and "pepper" in r.message
    r = exercises.check_retention(lambda scores, base: scores)
    assert not r and "divide" in r.message


def test_a_failing_learner_function_never_raises():
    def broken(*args):
        raise KeyError("oops")

    for check in (
        exercises.check_wilson,
        exercises.check_merge_chunk,
        exercises.check_majority_baseline,
        exercises.check_retention,
    ):
        r = check(broken)
        assert not r and "KeyError" in r.message
    assert not exercises.check_wilson(42) and "function" in exercises.check_wilson(42).message
    assert "correct" not in repr(exercises.check_wilson(broken))


def test_lora_count_matches_the_shapes():
    from vlm2vla_lab.models.loader import load

    model, _ = load("micro")
    by_hand = sum(
        8 * (m.in_features + m.out_features)
        for n, m in model.named_modules()
        if ".language_model." in f".{n}." and n.endswith(("q_proj", "v_proj"))
    )
    assert exercises.lora_parameter_count(8, ("q_proj", "v_proj")) == by_hand > 0
    assert exercises.lora_parameter_count(16, ("q_proj", "v_proj")) == 2 * by_hand
