"""The transfer ladder of the out-of-distribution tasks, and the retention-against-success points."""

import matplotlib
import numpy as np
import pandas as pd
import pytest

from vlm2vla_lab.evaluation import transfer
from vlm2vla_lab.evaluation.tradeoff import retention_success_points
from vlm2vla_lab.sim.tasks import MULTILINGUAL_INSTRUCTIONS
from vlm2vla_lab.teaching import plotting
from vlm2vla_lab.training.recipes import shipped_policies

matplotlib.use("Agg")


def test_knowledge_items_ask_what_each_trial_needs_as_the_mini_internet_asks_it():
    from vlm2vla_lab.models.world import TRANSLATIONS, render_scenes, scene_questions, text_questions

    ml = transfer.knowledge_items("pick_up_carrot_multilingual", trials=2, seed=0, image_size=16)
    assert [it["language"] for it in ml] == ["es", "zh", "hi"] * 2
    assert all(it["question"] == f"Translate to English: {MULTILINGUAL_INSTRUCTIONS[it['language']]}" for it in ml)
    assert {it["answer"] for it in ml} == {"pick up the carrot"} and [it["seed"] for it in ml] == list(range(6))
    pic = transfer.knowledge_items("item_above_picture", trials=4, seed=10, image_size=16)
    assert [it["target"] for it in pic] == ["carrot", "carrot", "eggplant", "eggplant"] and all(
        it["answer"] == it["target"] for it in pic
    )
    assert {it["question"] for it in pic} == {"Which object is above Ash Ketchum?"} and pic[0]["image"].shape == (
        16,
        16,
        3,
    )
    # the same question families are what the mini-internet asks (so the base can know the answer)
    rng = np.random.default_rng(0)
    asked = {q["question"]: q["answer"] for q in text_questions(rng, 4000)}
    for lang, (src, tgt) in TRANSLATIONS.items():
        assert asked.get(f"Translate to English: {MULTILINGUAL_INSTRUCTIONS[lang]}") == "pick up the carrot", lang
    scenes = render_scenes(range(300), 16)
    above = [q for s in scenes for q in scene_questions(s, np.random.default_rng(1)) if q["family"] == "above"]
    assert any(q["question"] == "Which object is above Ash Ketchum?" for q in above)
    with pytest.raises(ValueError, match="out-of-distribution"):
        transfer.knowledge_items("pick_up_carrot", trials=1)


def _table(rates: dict, n: int = 30) -> pd.DataFrame:
    rows = []
    for (task, pol, stage), k in rates.items():
        rows.append(transfer._rate_row(task, pol, stage, [True] * k + [False] * (n - k)))
    return pd.DataFrame(rows)


def test_ladder_verdict_names_the_first_link_that_falls():
    t = "item_above_picture"
    table = _table(
        {
            (t, "base", "base knows"): 24,
            (t, "A", "policy keeps"): 20,
            (t, "A", "decomposes"): 4,
            (t, "A", "acts given the decomposition"): 0,
            (t, "A", "acts"): 0,
            (t, "B", "policy keeps"): 22,
            (t, "B", "decomposes"): 20,
            (t, "B", "acts given the decomposition"): 15,
            (t, "B", "acts"): 12,
        }
    )
    assert transfer.ladder_verdict(table) == {(t, "A"): "decomposes", (t, "B"): None}
    table = _table(
        {
            (t, "base", "base knows"): 24,
            (t, "A", "policy keeps"): 3,
            (t, "A", "decomposes"): 3,
            (t, "A", "acts given the decomposition"): 3,
            (t, "A", "acts"): 3,
        }
    )
    assert transfer.ladder_verdict(table) == {(t, "A"): "policy keeps"}


def test_the_ladder_figure_shows_its_table():
    t = "pick_up_carrot_multilingual"
    table = _table(
        {
            (t, "base", "base knows"): 27,
            (t, "VLM2VLA (constrained)", "policy keeps"): 21,
            (t, "VLM2VLA (constrained)", "decomposes"): 9,
            (t, "VLM2VLA (constrained)", "acts given the decomposition"): 3,
            (t, "VLM2VLA (constrained)", "acts"): 1,
        },
        n=90,
    )
    fig = plotting.plot_transfer_ladder(table)
    heights = [round(p.get_height(), 6) for p in fig.axes[0].patches]
    assert heights == [round(v, 6) for v in (27 / 90, 21 / 90, 9 / 90, 3 / 90, 1 / 90)]
    # the own-answer diagnostic: a hatched outline at the 'decomposes' bar, with its own height
    own = _table({(t, "VLM2VLA (constrained)", transfer.OWN_ANSWER): 88}, n=90)
    fig = plotting.plot_transfer_ladder(pd.concat([table, own], ignore_index=True))
    bars = [p for p in fig.axes[0].patches if p.get_height() > 0]
    hatched = [p for p in bars if p.get_hatch()]
    filled = [p for p in bars if not p.get_hatch()]
    assert len(hatched) == 1 and hatched[0].get_height() == pytest.approx(88 / 90)
    assert hatched[0].get_x() == pytest.approx(filled[2].get_x())  # behind the 'decomposes' bar
    assert transfer.ladder_verdict(pd.concat([table, own])) == transfer.ladder_verdict(table)  # not a link of the chain
    assert "n = 90" in fig.axes[0].get_title()


def test_retention_success_points_pool_the_splits_and_the_figure_shows_them():
    long = pd.DataFrame(
        [
            {"model": "base", "category": "overall", "accuracy": 0.8, "n": 10},
            {"model": "a", "category": "overall", "accuracy": 0.6, "n": 10},
            {"model": "b", "category": "overall", "accuracy": 0.2, "n": 10},
        ]
    )
    eps = pd.DataFrame(
        [
            {"policy": "A", "task": "pick_up_carrot", "success": True},
            {"policy": "A", "task": "carrot_on_plate", "success": False},
            {"policy": "A", "task": "item_above_picture", "success": False},
            {"policy": "A", "task": "pick_up_carrot_multilingual", "success": True},
            {"policy": "A", "task": "pick_up_carrot_multilingual", "success": True},
            {"policy": "B", "task": "pick_up_carrot", "success": False},
            {"policy": "B", "task": "item_above_picture", "success": False},
        ]
    )
    pts = retention_success_points(long, eps, {"a": "A", "b": "B", "missing": "C"})
    a = pts[pts.policy == "A"].set_index("split")
    assert a.loc["in distribution", "success"] == 0.5 and a.loc["out of distribution", "success"] == pytest.approx(
        2 / 3
    )
    assert a.loc["in distribution", "retention"] == pytest.approx(0.75) and set(pts.policy) == {"A", "B"}
    fig = plotting.plot_retention_success(pts)
    xy = [tuple(np.round(line.get_xydata()[0], 6)) for line in fig.axes[1].lines if len(line.get_xydata()) == 1]
    assert (75.0, round(100 * 2 / 3, 6)) in xy and (25.0, 0.0) in xy
    with pytest.raises(ValueError, match="base"):
        retention_success_points(long[long.model != "base"], eps, {"a": "A"})


@pytest.mark.skipif("vlm2vla" not in shipped_policies(), reason="needs the shipped policy")
def test_the_ladder_of_the_shipped_policy_measures_every_link():
    run = shipped_policies()["vlm2vla"]
    table = transfer.transfer_ladder({"VLM2VLA": run}, trials=1, seed=0, max_steps=4, batch_size=4, progress=False)
    assert set(table.stage) == set(transfer.STAGES)
    for task in transfer.OOD_TASKS:
        mine = table[table.task == task]
        assert list(mine.stage) == list(transfer.STAGES) and set(mine.n) == {3 if "multilingual" in task else 1}
        assert mine.rate.between(0, 1).all() and (mine.ci_low <= mine.rate).all() and (mine.rate <= mine.ci_high).all()
        dec = mine[mine.stage == "decomposes"].iloc[0]
        assert dec.well_formed == 1.0  # constrained decoding writes step names only
    sweep = transfer.decomposition_sweep(run, ["item_above_picture"], trials=2, seed=0, temperatures={"greedy": 0.0})
    again = transfer.decomposition_sweep(run, ["item_above_picture"], trials=2, seed=0, temperatures={"greedy": 0.0})
    assert sweep.equals(again) and sweep.iloc[0].n == 2 and sweep.iloc[0].well_formed == 1.0


def test_own_answer_decompositions_plan_from_the_policys_own_translation():
    assert transfer.own_answer_instruction("pick_up_carrot_multilingual", "Pick up the carrot.") == "pick up the carrot"
    assert transfer.own_answer_instruction("item_above_picture", "the Eggplant") == "pick up the eggplant"
    run = shipped_policies()["vlm2vla"]
    table, trials = transfer.own_answer_decompositions(run, trials=1, seed=0, per_trial=True)
    assert table.equals(transfer.own_answer_decompositions(run, trials=1, seed=0))  # the same seeds, the same lists
    assert list(table.task) == list(transfer.OOD_TASKS) and list(table.n) == [3, 1]
    ml = trials[trials.task == "pick_up_carrot_multilingual"]
    assert list(ml.language) == ["es", "zh", "hi"] and list(ml.instruction) == [
        MULTILINGUAL_INSTRUCTIONS[k] for k in ("es", "zh", "hi")
    ]
    # the shipped policy keeps the translations (docs/transfer.md: 90/90), so it plans for 'pick up the carrot'
    assert set(ml.rewritten) == {"pick up the carrot"} and table.iloc[0].kept == 1.0
    assert all(r.rewritten == transfer.own_answer_instruction(r.task, r.answer) for r in trials.itertuples())
    from vlm2vla_lab.evaluation.tables import decomposition_success

    assert list(trials.decomposed) == [
        decomposition_success(r.task, r.plan_text, "carrot") for r in trials.itertuples()
    ]
    assert table.successes.tolist() == [
        int(ml.decomposed.sum()),
        int(trials[trials.task == "item_above_picture"].decomposed.sum()),
    ]
    assert pd.concat([table, table]).shape == (4, table.shape[1])  # a plain table: the ladder concatenates it


def test_the_figures_draw_rates_of_zero_and_one_whose_intervals_end_there():
    t = "item_above_picture"
    table = _table(
        {
            (t, "base", "base knows"): 30,
            (t, "A", "policy keeps"): 30,
            (t, "A", "decomposes"): 0,
            (t, "A", "acts given the decomposition"): 0,
            (t, "A", "acts"): 0,
        }
    )
    table.loc[0, "ci_high"] = 1 - 1e-16  # float noise, as wilson_interval gives it
    fig = plotting.plot_transfer_ladder(table)

    def interval_ends(ax):  # (low, high) of every error bar drawn, in the order drawn
        ends = []
        for coll in ax.collections:
            for seg in getattr(coll, "get_segments", lambda: [])():
                ys = sorted(np.asarray(seg)[:, 1])
                ends.append((ys[0], ys[-1]))
        return ends

    drawn = interval_ends(fig.axes[0])
    want = [(r.ci_low, r.ci_high) for r in table.itertuples()]  # the base's bar, then the policy's links in order
    assert len(drawn) == len(want)
    for (lo, hi), (w_lo, w_hi) in zip(drawn, want):
        assert lo == pytest.approx(w_lo, abs=1e-9) and hi == pytest.approx(w_hi, abs=1e-9)
    assert drawn[0][1] == pytest.approx(1.0) and all(lo == 0.0 for lo, _ in drawn[2:])  # they end at 1 and at 0
    pts = pd.DataFrame(
        [
            {
                "policy": "A",
                "retention": 0.5,
                "split": "in distribution",
                "n": 30,
                "successes": 30,
                "success": 1.0,
                "ci_low": 0.88,
                "ci_high": 1 - 1e-16,
            }
        ]
    )
    fig = plotting.plot_retention_success(pts)
    drawn = [end for ax in fig.axes for end in interval_ends(ax)]
    # drawn in percent: 88% to 100%, not past it
    assert drawn and all(lo == pytest.approx(88.0) and hi == pytest.approx(100.0) for lo, hi in drawn), drawn


def test_the_lockstep_speed_figure_shows_its_table():
    table = pd.DataFrame(
        {"policy": ["VLM2VLA (paper sampling)"] * 3, "batch_size": [1, 6, 18], "episodes_per_s": [0.075, 0.181, 0.371]}
    )
    table["speedup"] = table.episodes_per_s / 0.075
    fig = plotting.plot_batch_speed(table)
    line = fig.axes[0].lines[0]
    assert list(line.get_xdata()) == [1, 6, 18] and list(np.round(line.get_ydata(), 3)) == [0.075, 0.181, 0.371]
    assert [t.get_text() for t in fig.axes[0].texts] == ["1.0x", "2.4x", "4.9x"]
