"""The evaluation harness: App. C.3's decomposition rules, Wilson intervals, resume, workers, tables."""

import json

import numpy as np
import pandas as pd
import pytest

from vlm2vla_lab.core.errors import SettingsMismatch
from vlm2vla_lab.evaluation.closed_loop import run_episode, run_suite, trials_for
from vlm2vla_lab.evaluation.rollouts import save_rollout_gif
from vlm2vla_lab.evaluation.tables import (
    counts_pivot,
    decomposition_success,
    decomposition_table,
    fisher_comparisons,
    language_table,
    latency_rows,
    latency_stats,
    success_table,
    verifier_agreement,
    wilson_interval,
)
from vlm2vla_lab.policy.policies import ExpertPolicy, RandomPolicy


def test_decomposition_rules_for_every_task():
    egg = "eggplant_in_pan_then_fish"
    assert decomposition_success(
        egg, "['Move to the Eggplant', 'Grasp the Eggplant', 'Move the Eggplant to the Pan', 'Lift the Fish']"
    )
    assert decomposition_success(egg, "grab the PURPLE thing, put it in the pan, then the fish")
    assert decomposition_success(egg, "aubergine -> pan; fish")
    assert not decomposition_success(egg, "['Grasp the Eggplant', 'Lift the Fish']")  # no pan
    assert not decomposition_success(egg, "eggplants in the pans and fishes")  # whole words only
    ml = "pick_up_carrot_multilingual"
    assert decomposition_success(ml, "['Move to the Carrot', 'Grasp the Carrot']")
    assert decomposition_success(ml, "['Move to the Gajar', 'Lift the Gajar']")  # App. C.3's Hindi case
    assert decomposition_success(ml, "pick up the ORANGE object")
    assert not decomposition_success(ml, "['Move to the Zanahoria']") and not decomposition_success(ml, None)
    above = "item_above_picture"
    assert decomposition_success(above, "['Grasp the Carrot']", target="carrot")
    assert not decomposition_success(above, "['Grasp the Carrot']", target="eggplant")
    assert decomposition_success(above, "lift the purple vegetable", target="eggplant")
    with pytest.raises(ValueError, match="target"):
        decomposition_success(above, "carrot")
    assert decomposition_success("pick_up_carrot", "Grasp the carrot") and not decomposition_success(
        "carrot_on_plate", "Grasp the banana"
    )


def test_wilson_interval():
    lo, hi = wilson_interval(15, 30)
    assert lo == pytest.approx(0.3315, abs=1e-3) and hi == pytest.approx(0.6685, abs=1e-3)
    lo, hi = wilson_interval(0, 30)
    assert lo == 0.0 and hi == pytest.approx(0.1135, abs=1e-3)
    assert trials_for("pick_up_carrot_multilingual", 30) == 90 and trials_for("pick_up_carrot", 30) == 30


class Counting(RandomPolicy):
    """A random policy that counts the episodes it starts (``reset``, as the harness's loop calls it)."""

    calls = 0

    def reset(self, *a, **k):
        Counting.calls += 1
        return super().reset(*a, **k)


def test_suite_resumes_after_an_interruption(tmp_path):
    tasks = ["pick_up_carrot", "item_above_picture"]
    full = run_suite(
        {"random": RandomPolicy(), "expert": ExpertPolicy()},
        tasks,
        trials=2,
        seed=7,
        out=tmp_path / "a.jsonl",
        progress=False,
    )
    assert len(full) == 8 and set(full["seed"]) == {7, 8}
    assert full[full.policy == "expert"]["success"].all() and not full[full.policy == "random"]["success"].any()
    path = tmp_path / "b.jsonl"
    lines = (tmp_path / "a.jsonl").read_text().splitlines()
    path.write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])  # one whole row, one cut short
    Counting.calls = 0
    again = run_suite(
        {"random": Counting(), "expert": ExpertPolicy()}, tasks, trials=2, seed=7, out=path, progress=False
    )
    assert Counting.calls == 3  # the finished random episode was not run again
    cols = ["task", "policy", "seed", "score", "success", "steps"]
    pd.testing.assert_frame_equal(full[cols], again[cols])
    assert len(path.read_text().splitlines()) == 8 and all(json.loads(line) for line in path.read_text().splitlines())
    with pytest.raises(SettingsMismatch, match="image_size=64"):  # rows made at 64 px are not reused for a 32 px suite
        run_suite({"random": RandomPolicy()}, tasks, trials=2, seed=7, out=path, image_size=32, progress=False)
    with pytest.raises(SettingsMismatch, match="max_steps=None"):
        run_suite({"random": RandomPolicy()}, tasks, trials=2, seed=7, out=path, max_steps=10, progress=False)


def test_two_workers_give_the_same_rows(tmp_path):
    one = run_suite({"random": RandomPolicy()}, ["carrot_on_plate"], trials=3, seed=0, workers=1, progress=False)
    two = run_suite({"random": RandomPolicy}, ["carrot_on_plate"], trials=3, seed=0, workers=2, progress=False)
    cols = ["task", "policy", "seed", "score", "success", "steps"]
    pd.testing.assert_frame_equal(one[cols], two[cols])


def test_tables_from_rows():
    df = run_suite(
        {"expert": ExpertPolicy(), "random": RandomPolicy()}, ["pick_up_carrot"], trials=3, seed=0, progress=False
    )
    t = success_table(df).set_index("policy")
    assert t.loc["expert", "success_rate"] == 1.0 and t.loc["random", "success_rate"] == 0.0
    assert t.loc["expert", "ci_low"] == pytest.approx(wilson_interval(3, 3)[0])
    fake = pd.DataFrame(
        [
            {
                "task": "pick_up_carrot_multilingual",
                "policy": "p",
                "seed": i,
                "target": "carrot",
                "variant": f"{l}/front",
                "planning": True,
                "plan_text": "['Grasp the Gajar']" if l == "hi" else "['Grasp it']",
                "constrained": c,
                "cycle_log": [
                    {
                        "cycle_s": 1.0 + i,
                        "motion_s": 0.5,
                        "action_s": 0.5 + i,
                        "retries": i % 2,
                        "fallback": False,
                        "verified": True,
                        "oracle": i % 3 == 0,
                    }
                ],
            }
            for i, (l, c) in enumerate([("es", False), ("zh", False), ("hi", True)])
        ]
    )
    d = decomposition_table(fake)
    assert d.loc[0, "decomposed"] == 1 and d.loc[0, "n"] == 3
    lat = latency_stats(latency_rows(fake)).set_index("constrained")
    assert lat.loc[False, "N"] == 2 and lat.loc[False, "median_s"] == 1.5 and lat.loc[False, "retry_share"] == 0.5
    assert verifier_agreement(fake)["p"]["agreement"] == pytest.approx(1 / 3)


def _rows(policy, task, successes, n, language="es", planned=None):
    planned = successes if planned is None else planned
    return [
        {
            "task": task,
            "policy": policy,
            "seed": i,
            "target": "carrot",
            "variant": f"{language}/below",
            "planning": True,
            "plan_text": "['Grasp the Carrot']" if i < planned else "['Grasp the Banana']",
            "success": i < successes,
            "score": float(i < successes),
        }
        for i in range(n)
    ]


def test_fisher_comparisons_are_one_sided_and_match_the_hypergeometric_tail():
    from math import comb

    ml, pic = "pick_up_carrot_multilingual", "item_above_picture"
    df = pd.DataFrame(
        _rows("a", ml, 15, 30)
        + _rows("b", ml, 5, 30, planned=25)
        + _rows("a", pic, 3, 30)
        + _rows("b", pic, 3, 30)
        + _rows("c", pic, 20, 30)
    )
    t = fisher_comparisons(df, "a", ["b", "c", "nobody"]).set_index(["task", "other"])
    assert len(t) == 3  # 'c' has no multilingual rows, 'nobody' none at all
    # P(X >= 15) for X ~ hypergeometric(60 balls, 20 successes, 30 drawn): the one-sided p by hand
    tail = sum(comb(20, x) * comb(40, 30 - x) for x in range(15, 21)) / comb(60, 30)
    assert t.loc[(ml, "b"), "p_one_sided"] == pytest.approx(tail) and t.loc[(ml, "b"), "beats"]
    assert t.loc[(pic, "b"), "p_one_sided"] > 0.5 and not t.loc[(pic, "b"), "beats"]  # equal counts
    assert t.loc[(pic, "c"), "p_one_sided"] > 0.99  # worse than the other: one-sided, so no 'beats'
    # on the subtask lists instead: 'b' names the carrot more often, so 'a' does not beat it
    d = fisher_comparisons(df, "a", ["b"], tasks=[ml], measure="decomposed").iloc[0]
    assert (d.successes, d.other_successes) == (15, 25) and not d.beats
    with pytest.raises(ValueError, match="reference"):
        fisher_comparisons(df, "nobody", ["a"])
    with pytest.raises(ValueError, match="measure"):
        fisher_comparisons(df, "a", ["b"], measure="score")


def test_language_table_splits_the_multilingual_pool():
    ml = "pick_up_carrot_multilingual"
    df = pd.DataFrame(
        _rows("a", ml, 2, 10, "es")
        + _rows("a", ml, 0, 10, "zh")
        + _rows("a", ml, 5, 10, "hi")
        + _rows("a", "pick_up_carrot", 9, 10)
    )
    t = language_table(df).set_index("language")
    assert t["successes"].to_dict() == {"es": 2, "zh": 0, "hi": 5} and set(t.n) == {10}
    assert t.loc["zh", "ci_low"] == 0.0 and t.loc["zh", "ci_high"] == pytest.approx(wilson_interval(0, 10)[1])
    assert counts_pivot(language_table(df), columns="language").loc["a"].to_dict() == {
        "es": "2/10",
        "zh": "0/10",
        "hi": "5/10",
    }
    both = pd.concat([df, pd.DataFrame(_rows("b", "pick_up_carrot", 1, 4))])
    pivot = counts_pivot(success_table(both))
    assert (
        list(pivot.index) == ["a", "b"]
        and pivot.loc["a", "pick_up_carrot"] == "9/10"
        and pivot.loc["b", "pick_up_carrot"] == "1/4"
    )
    assert pivot.loc["b", ml] == ""  # no rows, no number


def test_rollout_gif(tmp_path):
    row = run_episode(RandomPolicy(), "pick_up_carrot", 0, 0, record=True)
    assert len(row["frames"]) == row["steps"] + 1
    path = save_rollout_gif(row["frames"][:5], row["overlays"][:5], tmp_path / "r.gif")
    from PIL import Image

    assert Image.open(path).n_frames == 5


def test_rollout_table_holds_what_each_gif_frame_shows():
    from vlm2vla_lab.evaluation.rollouts import rollout_table
    from vlm2vla_lab.policy.policies import ExpertPolicy

    row = run_episode(ExpertPolicy(), "pick_up_carrot", 0, 0, record=True)
    table = rollout_table(row)
    assert list(table.frame) == list(range(len(row["overlays"]))) and len(table) == len(row["frames"])
    assert table.score.unique().tolist() == [row["score"]] and table.policy.unique().tolist() == [row["policy"]]
    first = next(o for o in row["overlays"] if o[2] is not None)
    got = table.loc[table.action.notna()].iloc[0]
    assert (got.subtask, got.plan, got.action) == (first[0], first[1], first[2])
    with pytest.raises(ValueError, match="record=True"):
        rollout_table({k: v for k, v in row.items() if k != "overlays"})


def test_evaluate_command_scores_a_policy_on_seeds_of_ones_own(tmp_path, capsys):
    from vlm2vla_lab.cli import main

    out = tmp_path / "rows.jsonl"
    assert (
        main(
            [
                "evaluate",
                "expert",
                "--task",
                "pick_up_carrot",
                "--trials",
                "4",
                "--seed",
                "1000",
                "--out",
                str(out),
                "--image-size",
                "16",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["seed"] for r in rows] == [1000, 1001, 1002, 1003] and all(r["success"] for r in rows)
    assert "pick_up_carrot" in printed and "by start layout" in printed
    assert {"below", "front", "front_left", "front_right"} <= set(printed.split())
    from vlm2vla_lab.evaluation.tables import layout_table

    table = layout_table(pd.DataFrame(rows))
    assert list(table.n) == [1, 1, 1, 1] and (table.success_rate == 1.0).all() and (table.ci_low > 0.2).all()


def test_cached_rows_are_reused_only_for_the_same_policy(tmp_path):
    import functools

    from vlm2vla_lab.evaluation.closed_loop import make_policy, policy_fingerprint

    out = tmp_path / "rows.jsonl"
    expert = functools.partial(make_policy, "expert")
    first = run_suite({"p": expert}, ["pick_up_carrot"], trials=2, seed=3, out=out, image_size=16, progress=False)
    assert first.success.all() and set(first.fingerprint) == {policy_fingerprint(expert)}
    assert policy_fingerprint(functools.partial(make_policy, "expert")) == policy_fingerprint(expert)
    again = run_suite(
        {"p": functools.partial(make_policy, "expert")},
        ["pick_up_carrot"],
        trials=2,
        seed=3,
        out=out,
        image_size=16,
        progress=False,
    )
    pd.testing.assert_frame_equal(first, again)  # reused
    other = run_suite(
        {"p": functools.partial(make_policy, "random")},
        ["pick_up_carrot"],
        trials=2,
        seed=3,
        out=out,
        image_size=16,
        progress=False,
    )
    assert not other.success.any()  # another policy under the same name: run again, not read from the cache
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == 2 and {r["fingerprint"] for r in rows} == {
        policy_fingerprint(functools.partial(make_policy, "random"))
    }


def test_choose_setting_keeps_the_base_first_then_acts():
    from vlm2vla_lab.evaluation.tradeoff import choose_setting

    points = pd.DataFrame(
        [
            {"setting": "lr 3e-3", "retention": 0.30, "min_category_retention": 0.10, "success": 0.90},
            {"setting": "lr 1e-3", "retention": 0.88, "min_category_retention": 0.75, "success": 0.40},
            {"setting": "lr 3e-4", "retention": 0.95, "min_category_retention": 0.90, "success": 0.10},
        ]
    )
    assert choose_setting(points) == "lr 1e-3"  # the most success among those that keep the base
    assert choose_setting(points.iloc[[0]]) == "lr 3e-3"
    weak = points.assign(min_category_retention=0.5)  # none keeps every category: the one that keeps most
    assert choose_setting(weak) == "lr 3e-4"


def test_a_new_rate_adds_a_tradeoff_point_and_a_rerun_replaces_its_own():
    from vlm2vla_lab.evaluation.tradeoff import merge_points

    earlier = pd.DataFrame([{"lr": 3e-3, "setting": "a", "success": 0.1}, {"lr": 3e-4, "setting": "b", "success": 0.0}])
    added = merge_points(earlier, pd.DataFrame([{"lr": 1e-4, "setting": "c", "success": 0.2}]))
    assert list(added.setting) == ["a", "b", "c"] and list(added.lr) == [3e-3, 3e-4, 1e-4]
    rerun = merge_points(added, pd.DataFrame([{"lr": 3e-4, "setting": "b2", "success": 0.5}]))
    assert list(rerun.setting) == ["a", "b2", "c"]
    with pytest.raises(ValueError, match="'lr' column"):
        merge_points(pd.DataFrame({"x": [1]}), added)


def test_tradeoff_figure_puts_each_setting_where_its_data_says():
    from vlm2vla_lab.teaching.plotting import plot_tradeoff

    points = pd.DataFrame(
        [
            {"setting": "a", "retention": 0.3, "success": 0.9, "ci_low": 0.8, "ci_high": 0.95},
            {"setting": "b", "retention": 0.9, "success": 0.4, "ci_low": 0.3, "ci_high": 0.5},
        ]
    )
    fig = plot_tradeoff(points, y_target=0.8)
    ax = fig.axes[0]
    centres = sorted((round(t.xy[0]), round(t.xy[1]), t.get_text()) for t in ax.texts)  # each label sits on its point
    assert centres == [(30, 90, "a"), (90, 40, "b")]
    bars = sorted(tuple(np.round(seg[:, 1]).astype(int)) for c in ax.collections for seg in c.get_segments())
    assert bars == [(30, 50), (80, 95)]  # the Wilson intervals, in percent
    assert ax.get_xlabel().startswith("MiniBench retention")


def test_tradeoff_point_measures_retention_and_success_of_one_run(tmp_path):
    from vlm2vla_lab.evaluation import vqa
    from vlm2vla_lab.evaluation.tradeoff import tradeoff_point
    from vlm2vla_lab.training.recipes import shipped_policies

    run = shipped_policies()["vlm2vla"]
    small = vqa.load_benchmark().select(range(0, 1423, 71))  # 21 items, every category
    point = tradeoff_point(
        "shipped", run, tasks=["pick_up_carrot"], trials=1, seed=1000, out_dir=tmp_path, benchmark=small, progress=False
    )
    table, _ = vqa.policy_retention({"shipped": run}, benchmark=small)
    assert point["retention"] == pytest.approx(table.retention.loc["shipped", "overall"])
    assert point["min_category_retention"] == pytest.approx(table.retention.loc["shipped"].drop("overall").min())
    rows = [json.loads(line) for line in (tmp_path / "shipped.jsonl").read_text().splitlines()]
    assert (
        len(rows) == 1
        and point["n"] == 1
        and point["success"] == float(rows[0]["success"]) == point["success: pick_up_carrot"]
    )
    assert 0 <= point["ci_low"] <= point["success"] <= point["ci_high"] <= 1


def test_the_command_lines_in_distribution_tasks_are_the_evaluations():
    from vlm2vla_lab import cli
    from vlm2vla_lab.evaluation.closed_loop import TASK_NAMES
    from vlm2vla_lab.sim.tasks import ID_TASKS

    assert cli.ID_TASKS == ID_TASKS and set(ID_TASKS) <= set(TASK_NAMES)
    assert not set(ID_TASKS) & {
        "pick_up_carrot_multilingual",
        "item_above_picture",
    }  # out of distribution by language or knowledge


def test_notebook_05s_suite_is_the_one_its_cached_rows_were_run_with():
    """``suite_policies`` of the shipped runs gives every policy the fingerprint its committed episode
    rows carry (so ``make figures`` reuses them), in the tables' names and order."""
    import json
    from pathlib import Path

    from vlm2vla_lab.evaluation.closed_loop import policy_fingerprint
    from vlm2vla_lab.teaching.notebook_runs import SUITE_NAMES, suite_policies
    from vlm2vla_lab.training.recipes import POLICY_RECIPES, shipped_policies

    shipped = shipped_policies()
    constrained, free = suite_policies({name: shipped[name] for name in POLICY_RECIPES})
    assert list(constrained) == [*SUITE_NAMES.values(), "expert", "random"]
    rows = Path(__file__).resolve().parents[1] / "figures" / "data" / "05_episodes.jsonl"
    committed = {}
    for line in rows.read_text().splitlines():
        row = json.loads(line)
        committed[row["policy"]] = row["fingerprint"]
    for name, factory in {**constrained, **free}.items():
        assert policy_fingerprint(factory) == committed[name], name


def test_a_policy_spec_fingerprint_is_the_one_scheme_over_its_arguments_and_run_files(tmp_path):
    """``policy_fingerprint`` of a ``make_policy`` factory is ``core.fingerprint.fingerprint`` of its
    description (with the grammars' revision when constrained) and of its run folder's files; a
    changed byte of the adapter changes it."""
    import functools
    import shutil

    from vlm2vla_lab.core.fingerprint import fingerprint
    from vlm2vla_lab.evaluation.closed_loop import make_policy, policy_fingerprint
    from vlm2vla_lab.policy.constrained import GRAMMAR_REVISION
    from vlm2vla_lab.training.recipes import shipped_policies

    run = tmp_path / "vlm2vla"
    shutil.copytree(shipped_policies()["vlm2vla"], run)
    spec = functools.partial(make_policy, "hierarchical", run=str(run), constrained=True)
    names = [n for n in ("config.json", "codec.json", "adapter/adapter_model.safetensors") if (run / n).exists()]
    settings = sorted([("constrained", "True"), ("grammar_revision", repr(GRAMMAR_REVISION))])
    expected = fingerprint(("make_policy", ("hierarchical",), settings), [(n, (run / n).read_bytes()) for n in names])
    assert policy_fingerprint(spec) == expected and len(expected) == 16
    weights = run / "adapter" / "adapter_model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1
    weights.write_bytes(bytes(data))
    assert policy_fingerprint(spec) != expected
