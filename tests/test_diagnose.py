"""The policy diagnostic: its oracles are right (they succeed, and reproduce what D_lan holds), its
metrics measure what they say, and it runs end to end on a model."""

import ast

import numpy as np
import pandas as pd
import pytest

from vlm2vla_lab.data.annotators import RuleAnnotator
from vlm2vla_lab.data.relabel import annotate_trajectory
from vlm2vla_lab.evaluation import diagnose
from vlm2vla_lab.policy.verifiers import OracleVerifier
from vlm2vla_lab.sim import KitchenEnv, run_expert
from vlm2vla_lab.sim.tasks import TASKS


@pytest.mark.parametrize("style", ["crisp", "teleop"])
def test_rule_annotator_motion_plan_reproduces_every_step(style):
    ann = RuleAnnotator()
    env = KitchenEnv("training", image_size=8, render=False)
    n = 0
    for s in range(100_000, 100_012):
        t = run_expert(env, seed=s, style=style)
        at = annotate_trajectory(t, ann)
        names = [x.step_description for x in at.steps]
        for st in at.steps:
            prev = t.actions[st.start - 1, 3] if st.start else None
            assert ann.motion_plan(st.step_description, st.actions, prev, t.instruction, names) == st.motion_plan
            n += 1
    assert n > 60
    with pytest.raises(ValueError, match="not a step name"):
        ann.motion_plan("Dance with the Carrot", [[0, 0, 0, 1]], 1.0, "pick up the carrot")


def test_plan_directions_reads_the_primary_axes_only():
    text = "The robot must go. Primarily forward (+dx) and downward (-dz) and slightly left (+dy). Gripper remains open (1)."
    assert diagnose.plan_directions(text) == {"x": "forward", "y": "none", "z": "down"}
    assert diagnose.plan_directions("Slightly right (-dy). Gripper remains open (1).") == {
        "x": "none",
        "y": "none",
        "z": "none",
    }
    assert diagnose.plan_directions("") == {"x": "none", "y": "none", "z": "none"}


def test_english_instruction_names_what_the_plan_does():
    rng = np.random.default_rng(0)
    assert diagnose.english_instruction(TASKS["pick_up_carrot_multilingual"].sample(rng, 1)) == "pick up the carrot"
    assert diagnose.english_instruction(TASKS["item_above_picture"].sample(rng, 2)) == "pick up the eggplant"
    egg = TASKS["eggplant_in_pan_then_fish"].sample(rng, 0)
    assert diagnose.english_instruction(egg) == egg.instruction  # already English
    assert diagnose.english_instruction(TASKS["carrot_on_plate"].sample(rng, 0)) == "put the carrot on the yellow plate"


def test_limiting_stage_is_the_largest_gain():
    rate = {
        "policy": 0.1,
        "oracle subtasks": 0.2,
        "oracle subtasks + plans": 0.7,
        "all stages oracle": 0.9,
        "expert": 1.0,
    }
    assert diagnose.limiting_stage(rate) == "motion plans"
    assert diagnose.limiting_stage({"policy": 0.0, "oracle subtasks": 0.0, "all stages oracle": 0.0}) == "none"
    assert diagnose.limiting_stage({**rate, "policy": 0.0, "oracle subtasks": 0.6}) == "subtasks"


def _oracle_only(**kw):
    # every stage an oracle: the model is never called, so none is needed
    return diagnose.OracleStagesPolicy(None, None, verifier=OracleVerifier(), reuse_prefix=False, **kw)


@pytest.mark.parametrize(
    "task", ["pick_up_carrot", "carrot_on_plate", "eggplant_in_pan_then_fish", "item_above_picture"]
)
def test_all_oracle_stages_solve_the_task_in_the_policy_harness(task):
    """The oracles are meaningful: with all three, the hierarchical loop succeeds where the expert does."""
    from vlm2vla_lab.evaluation.closed_loop import run_episode

    pol = _oracle_only(
        subtask_oracle=diagnose.OracleSubtasks(),
        plan_oracle=diagnose.OraclePlanner(),
        chunk_oracle=diagnose.oracle_chunk,
    )
    rows = [
        run_episode(pol, task, i, 7000 + i, image_size=8)
        for i in range(4 if task != "eggplant_in_pan_then_fish" else 2)
    ]
    assert all(r["success"] for r in rows), [(r["variant"], r["subtasks"], r["steps"]) for r in rows]


def test_oracle_subtasks_are_the_relabeled_expert_demo():
    env = KitchenEnv("carrot_on_plate", image_size=8)
    env.reset(seed=5001, options={"trial": 1})
    got = diagnose.OracleSubtasks()(env)
    _, annotated = diagnose.expert_demo("carrot_on_plate", 5001, 1, image_size=8)
    assert got == [s.step_description for s in annotated.steps]
    assert got[:2] == ["Move Above the Carrot", "Move Down to the Carrot"] and "Release the Carrot" in got


def test_oracle_plan_describes_the_way_to_the_goal():
    env = KitchenEnv("pick_up_carrot", image_size=8)
    obs, info = env.reset(seed=1, options={"trial": 1})  # 'front': the carrot 14 cm ahead
    goal = diagnose.subtask_goal("Move Above the Carrot", obs, info)
    assert goal[0] == pytest.approx(0.14, abs=0.012) and abs(goal[1]) < 0.012 and goal[3] == 1.0
    plan = diagnose.OraclePlanner()(
        "Move Above the Carrot", obs, info, ["Move Above the Carrot", "Move Down to the Carrot"], 1.0
    )
    assert (
        plan.startswith("The robot must bring the open gripper directly above the carrot") and "forward (+dx)" in plan
    )
    assert diagnose.plan_directions(plan)["x"] == "forward"
    assert diagnose.subtask_goal("Grasp the Carrot", obs, info)[3] == 0.0


def test_policy_diagnostic_end_to_end_on_the_micro_base(tmp_path):
    from vlm2vla_lab.models import loader
    from vlm2vla_lab.policy.generation import GREEDY

    model, processor = loader.load("micro")[:2]

    def factory(**kw):
        return diagnose.OracleStagesPolicy(
            model,
            processor,
            sampling=GREEDY,
            verifier=OracleVerifier(),
            constrained=True,
            max_new_tokens={"motion": 16},
            **kw,
        )

    d = diagnose.policy_diagnostic(
        policy_factory=factory,
        tasks=["pick_up_carrot"],
        episodes=1,
        image_size=32,
        max_steps=8,
        rungs=("policy", "all stages oracle"),
        progress=False,
        work_dir=tmp_path / "work",
    )
    stages = d.items.stage.value_counts().to_dict()
    assert stages["subtasks"] == 1 and stages["motion"] == stages["action"] >= 3
    for m in ("subtasks_exact", "subtasks_prefix", "plan_direction", "plan_axis", "chunk_parsed", "chunk_gripper"):
        assert 0.0 <= d.table[m].iloc[0] <= 1.0, m
    assert d.table["chunk_parsed"].iloc[0] == 1.0  # constrained decoding always parses
    # the chunk error is the distance (cm) between each predicted chunk's total displacement and the true one's
    from vlm2vla_lab.core.actions import parse_actions

    chunks = d.items[d.items.stage == "action"]
    errors = [
        100
        * np.linalg.norm(
            np.asarray(parse_actions(r.predicted))[:, :3].sum(0) - np.asarray(ast.literal_eval(r.expected))
        )
        for r in chunks.itertuples()
    ]
    assert d.table["chunk_error_cm"].iloc[0] == pytest.approx(np.mean(errors), abs=0.2)  # expected is rounded to 1 mm
    assert all(0 < d.table[m].iloc[0] <= 1 for m in ("subtasks_p", "plan_p", "chunk_p"))
    assert list(d.episodes.rung) == ["policy", "all stages oracle"]
    assert d.table["limiting"].iloc[0] in ("none", *diagnose.RUNG_STAGES.values())
    paths = d.save(tmp_path)
    assert [p.name for p in paths] == [
        "05_policy_diagnostic.csv",
        "05_policy_diagnostic_items.csv",
        "05_policy_diagnostic_episodes.csv",
    ]
    back = pd.read_csv(paths[0])
    assert back.loc[0, "task"] == "pick_up_carrot" and back.loc[0, "episodes"] == 1
    # the same seed gives the same numbers
    again = diagnose.policy_diagnostic(
        policy_factory=factory,
        tasks=["pick_up_carrot"],
        episodes=1,
        image_size=32,
        max_steps=8,
        rungs=("policy",),
        progress=False,
    )
    pd.testing.assert_frame_equal(again.items, d.items)

    # resumed from its work folder: nothing is generated or simulated again
    class Exploding(diagnose.OracleStagesPolicy):
        def run_episode(self, *a, **k):
            raise AssertionError("an episode ran again")

        def predict_subtasks(self, *a, **k):
            raise AssertionError("a teacher-forced item ran again")

    resumed = diagnose.policy_diagnostic(
        policy_factory=lambda **kw: Exploding(None, None, **kw),
        tasks=["pick_up_carrot"],
        episodes=1,
        image_size=32,
        max_steps=8,
        rungs=("policy", "all stages oracle"),
        progress=False,
        work_dir=tmp_path / "work",
    )
    pd.testing.assert_frame_equal(resumed.table, d.table)
    with pytest.raises(ValueError, match="other settings"):
        diagnose.policy_diagnostic(
            policy_factory=factory,
            tasks=["pick_up_carrot"],
            episodes=1,
            image_size=16,
            max_steps=8,
            rungs=("policy",),
            progress=False,
            work_dir=tmp_path / "work",
        )


def test_diagnostic_figure_shows_its_table():
    import matplotlib

    matplotlib.use("Agg")
    from vlm2vla_lab.teaching.plotting import DIAGNOSTIC_BARS, plot_policy_diagnostic

    rng = np.random.default_rng(0)
    table = pd.DataFrame(
        [
            {
                "task": t,
                **{m: rng.random() for m in diagnose.METRICS},
                "chunk_error_cm": 3.0 + k,
                **{f"success: {r}": rng.random() for r in diagnose.RUNGS},
                "episodes": 8,
                "limiting": "subtasks",
            }
            for k, t in enumerate(["pick_up_carrot", "carrot_on_plate"])
        ]
    )
    fig = plot_policy_diagnostic(table)
    bars, lines = fig.axes
    heights = [p.get_height() for p in bars.patches]
    want = [table[m].iloc[k] for m in DIAGNOSTIC_BARS for k in range(len(table))]
    np.testing.assert_allclose(heights, want)
    for k, line in enumerate(lines.get_lines()):
        np.testing.assert_allclose(line.get_ydata(), [table[f"success: {r}"].iloc[k] for r in diagnose.RUNGS])
    assert "chunk error 3.0 cm" in bars.get_xticklabels()[0].get_text()
    assert "limits: subtasks" in lines.get_legend().get_texts()[0].get_text()


def test_chunk_breakdown_measures_direction_and_length_per_kind_of_step():
    import pandas as pd

    from vlm2vla_lab.evaluation.diagnose import chunk_breakdown

    items = pd.DataFrame(
        [
            {
                "stage": "action",
                "subtask": "Move Down to the Carrot",
                "predicted": "[[0.0, 0.0, -0.02, 1.0], [0.0, 0.0, -0.02, 1.0]]",
                "expected": "[0.0, 0.0, -0.08]",
            },
            {
                "stage": "action",
                "subtask": "Lower the Carrot onto the Plate",
                "predicted": "[[0.0, 0.0, 0.03, 0.0]]",
                "expected": "[0.0, 0.0, -0.03]",
            },
            {
                "stage": "action",
                "subtask": "Lift the Carrot",
                "predicted": "not a chunk",
                "expected": "[0.0, 0.0, 0.05]",
            },
            {
                "stage": "motion",
                "subtask": "Move Down to the Carrot",
                "predicted": "Primarily downward (-dz).",
                "expected": "Primarily downward (-dz).",
            },
        ]
    )
    got = chunk_breakdown(items).set_index("step")
    assert list(got.index) == ["Move Down", "Lower"]  # the unparsable chunk and the motion plan are left out
    assert got.loc["Move Down", "predicted_cm"] == pytest.approx(4.0) and got.loc[
        "Move Down", "expert_cm"
    ] == pytest.approx(8.0)
    assert got.loc["Move Down", "cosine"] == pytest.approx(1.0) and got.loc["Move Down", "error_cm"] == pytest.approx(
        4.0
    )
    assert got.loc["Lower", "cosine"] == pytest.approx(-1.0) and got.loc["Lower", "error_cm"] == pytest.approx(6.0)
    assert np.isnan(got.loc["Lower", "blind_error_cm"])  # one item: no other item of its kind to average


def test_blind_baseline_is_the_leave_one_out_mean_of_the_kind():
    import pandas as pd

    from vlm2vla_lab.evaluation.diagnose import chunk_breakdown, step_kind

    assert [
        step_kind(s)
        for s in (
            "Move Above the Carrot",
            "Move Down to the Fish",
            "Move the Carrot to the Yellow Plate",
            "Retract",
            "Grasp the Fish",
        )
    ] == ["Move Above", "Move Down", "Move to", "Retract", "Grasp"]
    items = pd.DataFrame(
        [
            {"stage": "action", "subtask": f"Move Above the {o}", "predicted": "[[0.0, 0.0, 0.0, 1.0]]", "expected": e}
            for o, e in (
                ("Carrot", "[0.10, 0.0, 0.0]"),
                ("Fish", "[0.0, 0.10, 0.0]"),
                ("Eggplant", "[0.0, -0.10, 0.0]"),
            )
        ]
    )
    got = chunk_breakdown(items).set_index("step").loc["Move Above"]
    # leave one out: for the carrot the others average (0, 0, 0), 10 cm off; for the fish they average (0.05, -0.05, 0), 15.8 cm off
    want = np.mean([10.0, 100 * np.hypot(0.05, 0.15), 100 * np.hypot(0.05, 0.15)])
    assert got.blind_error_cm == pytest.approx(want) and got.error_cm == pytest.approx(10.0) and got.n == 3


def test_summary_of_closed_loop_rungs_alone_or_of_teacher_forcing_alone():
    """``teacher=False`` (no items) or ``rungs=()`` (no episodes) leave one part empty, without columns."""
    eps = pd.DataFrame(
        [
            {"task": "pick_up_carrot", "rung": "oracle subtasks + plans", "seed": 5000 + i, "success": i < 2}
            for i in range(8)
        ]
    )
    table = diagnose.summarise(pd.DataFrame(), eps)
    assert list(table.task) == ["pick_up_carrot"] and table.episodes[0] == 8
    assert table["success: oracle subtasks + plans"][0] == 0.25 and np.isnan(table.chunk_error_cm[0])
    items = pd.DataFrame([{"task": "carrot_on_plate", "stage": "action", "chunk_error_cm": 3.0}])
    table = diagnose.summarise(items, pd.DataFrame())
    assert list(table.task) == ["carrot_on_plate"] and table.chunk_error_cm[0] == 3.0 and table.episodes[0] == 0
