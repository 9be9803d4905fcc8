"""The diagnostic ladder: its questions, its rungs' inputs, its errors, and a tiny run of every rung."""

import numpy as np
import pytest

from vlm2vla_lab.models import world
from vlm2vla_lab.models.loader import load
from vlm2vla_lab.pretraining import ladder


def test_ladder_questions_are_balanced_and_true():
    rng = np.random.default_rng(0)
    answers = []
    for sc in world.render_scenes(range(40), 16):
        for fam, q, a in ladder.ladder_questions(sc.layout, rng):
            if fam == "presence":
                obj = q[len("Is there a") : -len(" on the counter?")].strip().removeprefix("n ").strip()
                assert a == ("yes" if obj in sc.layout.objects else "no")
                answers.append(a)
            else:
                x, y = q[len("Is the ") : -1].split(" to the left of the ")
                assert a == ("yes" if sc.layout.objects[x][1] > sc.layout.objects[y][1] else "no")
    assert 0.35 < answers.count("yes") / len(answers) < 0.65
    with pytest.raises(ValueError, match="binary-answer families"):
        ladder.ladder_questions(sc.layout, rng, ("colour",))


def test_token_classes_pick_the_foreground():
    lab = np.zeros((8, 8), int)
    lab[0, 0] = 5  # one object pixel in the top-left 4x4 cell, the rest background
    lab[4:, 4:] = 1
    assert ladder.token_classes(lab, 2).tolist() == [5, 0, 0, 1]


def test_every_rung_runs_and_scores_both_families():
    df = ladder.diagnostic_ladder(
        families=("presence", "left_of"),
        steps=2,
        eval_every=2,
        n_scenes=24,
        n_heldout=12,
        tower=load("micro-untrained")[0],
        progress=False,
    )
    assert set(df.rung) == set(ladder.RUNGS) and set(df.family) == {"presence", "left_of"}
    assert sorted(df.step.unique()) == [0, 2]
    assert df.accuracy.between(0, 1).all() and (df.n > 0).all()
    # same seed, same numbers
    again = ladder.diagnostic_ladder(
        ("oracle",), ("presence", "left_of"), steps=2, eval_every=2, n_scenes=24, n_heldout=12, progress=False
    )
    first = df[df.rung == "oracle"].reset_index(drop=True)
    assert np.allclose(again.accuracy, first.accuracy) and np.allclose(again.loss, first.loss, equal_nan=True)


def test_ladder_errors_are_specific():
    with pytest.raises(ValueError, match="needs tower="):
        ladder.diagnostic_ladder(("tower",), steps=1, progress=False)
    with pytest.raises(ValueError, match="unknown rungs"):
        ladder.diagnostic_ladder(("vibes",), steps=1, progress=False)
