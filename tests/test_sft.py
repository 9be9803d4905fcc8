from collections import Counter

import pytest

from vlm2vla_lab.core.actions import TokenActionCodec, format_actions, merge_chunk, parse_actions
from vlm2vla_lab.core.paper_examples import (
    OPEN_POT_ANNOTATION,
    OPEN_POT_INSTRUCTION,
    PEPPER_MERGED_TEXT,
    PEPPER_RAW,
    PEPPER_SUBTASK,
    PEPPER_TOKEN_TEXT,
)
from vlm2vla_lab.core.prompts import (
    ACTION_GENERATION_PROMPT,
    MOTION_PLANNING_PROMPT,
    SUBTASK_PROMPT,
    TRAINING_ACTION_PROMPT,
)
from vlm2vla_lab.data.annotation import AnnotatedTrajectory, parse_annotation, validate_annotation
from vlm2vla_lab.data.annotators import RuleAnnotator
from vlm2vla_lab.data.relabel import annotate_trajectory
from vlm2vla_lab.data.sft import KINDS, build_examples, examples_to_dataset
from vlm2vla_lab.data.synthetic import trajectory_from_steps


@pytest.fixture()
def pot():
    steps = parse_annotation(OPEN_POT_ANNOTATION)
    traj = trajectory_from_steps([s.actions for s in steps], OPEN_POT_INSTRUCTION)
    steps = validate_annotation(steps, traj)
    return AnnotatedTrajectory(
        traj.trajectory_id, traj.instruction, steps, [traj.frame(s.start) for s in steps] + [traj.frame(29)]
    )


def text_of(row, part):
    return row[part][0]["content"][-1]["text"]


def test_three_examples_per_step_with_the_papers_prompts(pot):
    rows = build_examples([pot], kinds=("subtask", "motion", "action"))
    assert Counter(r["kind"] for r in rows) == {"subtask": 6, "motion": 6, "action": 6}
    sub = [r for r in rows if r["kind"] == "subtask"]
    assert text_of(sub[0], "prompt") == SUBTASK_PROMPT.format(task="open the silver pot")
    assert text_of(sub[0], "completion") == repr([s.step_description for s in pot.steps])
    assert text_of(sub[4], "completion") == "['Release Lid', 'Retract']"  # remaining steps from o_4
    mot = [r for r in rows if r["kind"] == "motion"][2]
    assert text_of(mot, "prompt") == MOTION_PLANNING_PROMPT.format(subtask="Lift Lid")
    assert text_of(mot, "completion").startswith("After securing the handle") and text_of(mot, "completion").endswith(
        "Gripper remains closed (0)."
    )
    act = [r for r in rows if r["kind"] == "action"][1]
    assert text_of(act, "prompt") == ACTION_GENERATION_PROMPT.format(
        subtask="Grasp Lid Handle", reasoning=pot.steps[1].motion_plan
    )
    assert text_of(act, "completion") == "[[0.002, -0.007, -0.01, 0.0]]"
    assert all(r["prompt"][0]["content"][0] == {"type": "image"} and len(r["images"]) == 1 for r in rows)


def test_action_targets_are_merged_chunks(pot):
    rows = [r for r in build_examples([pot], kinds=("action",))]
    for r, step in zip(rows, pot.steps):
        assert parse_actions(text_of(r, "completion")) == parse_actions(format_actions(merge_chunk(step.actions)))
    # 'Move to Lid Handle': 9 raw actions become fewer merged ones
    assert len(parse_actions(text_of(rows[0], "completion"))) < 9


def test_reactive_rows_are_instruction_to_chunk_and_never_in_the_default_kinds(pot):
    from vlm2vla_lab.core.prompts import REACTIVE_PROMPT

    rows = build_examples([pot], kinds=("reactive",))
    act = build_examples([pot], kinds=("action",))
    assert len(rows) == 6 and all(r["kind"] == "reactive" for r in rows)
    assert {text_of(r, "prompt") for r in rows} == {REACTIVE_PROMPT.format(instruction="open the silver pot")}
    assert [text_of(r, "completion") for r in rows] == [text_of(r, "completion") for r in act]  # the same merged chunks
    assert "reactive" not in KINDS and not any(r["kind"] == "reactive" for r in build_examples([pot]))


def test_pepper_step_with_the_appendix_prompt_in_both_representations():
    traj = trajectory_from_steps([PEPPER_RAW], "pick up the yellow pepper")
    step = validate_annotation(
        parse_annotation('[{"step_description": "%s", "actions": %s}]' % (PEPPER_SUBTASK, PEPPER_RAW)), traj
    )
    ann = AnnotatedTrajectory("pepper", traj.instruction, step, [traj.frame(0), traj.frame(10)])
    lang = build_examples([ann], kinds=("action",), action_prompt="appendix")[0]
    assert text_of(lang, "prompt") == TRAINING_ACTION_PROMPT.format(image="image", subtask=PEPPER_SUBTASK)
    assert text_of(lang, "prompt").startswith(
        "You are programming a 4-DoF robot arm. Based on the image and subtask 'Grasp the Yellow Pepper'"
    )
    assert text_of(lang, "completion") == PEPPER_MERGED_TEXT
    tok = build_examples([ann], kinds=("action",), representation="tokens", action_prompt="appendix")[0]
    assert text_of(tok, "completion") == PEPPER_TOKEN_TEXT
    custom = TokenActionCodec.from_least_likely([f"<a{i}>" for i in "ABCDEFGHIJ"])
    tok2 = build_examples([ann], kinds=("action",), representation="tokens", codec=custom)[0]
    assert custom.decode(text_of(tok2, "completion")) == PEPPER_MERGED_TEXT


def test_augmentations(pot):
    rows = build_examples([pot], kinds=("completion", "direction"), seed=3)
    comp = [r for r in rows if r["kind"] == "completion"]
    assert len(comp) == 12 and Counter(text_of(r, "completion") for r in comp) == {"yes": 6, "no": 6}
    assert all(
        len(r["images"]) == 2 and [c["type"] for c in r["prompt"][0]["content"]] == ["image", "image", "text"]
        for r in comp
    )
    import numpy as np

    obs = [np.asarray(o) for o in pot.observations]
    for r in comp:
        after = np.asarray(r["images"][1])
        i = r["step"]
        if text_of(r, "completion") == "yes":
            assert after is not None and np.array_equal(after, obs[i + 1])
    d = {
        (r["step"], text_of(r, "prompt").split("along the ")[1][0]): text_of(r, "completion")
        for r in rows
        if r["kind"] == "direction"
    }
    assert len(d) == 18
    # 'Move to Lid Handle' sums to dx = -9.8 cm, dy = -5.5 cm, dz = -2.8 cm
    assert (d[(0, "x")], d[(0, "y")], d[(0, "z")]) == ("backward", "right", "down")
    assert d[(1, "x")] == d[(1, "y")] == d[(1, "z")] == "none"  # the grasp barely moves
    assert d[(5, "z")] == "up"


def test_negatives_are_deterministic_in_the_seed(pot):
    def negatives(seed):
        import numpy as np

        return [np.asarray(r["images"][1]).sum() for r in build_examples([pot], kinds=("completion",), seed=seed)]

    assert negatives(1) == negatives(1)


def test_all_kinds_on_synthetic_data_and_dataset_export(small_trajectories):
    annotated = [annotate_trajectory(t, RuleAnnotator()) for t in small_trajectories[:3]]
    rows = build_examples(annotated)
    steps = sum(len(a.steps) for a in annotated)
    assert Counter(r["kind"] for r in rows) == {
        "subtask": steps,
        "motion": steps,
        "action": steps,
        "completion": 2 * steps,
        "direction": 3 * steps,
    }
    ds = examples_to_dataset(rows)
    assert ds.num_rows == len(rows) and set(KINDS) == set(ds["kind"])
    from trl.data_utils import is_conversational

    assert is_conversational(rows[0])


def test_bad_arguments():
    with pytest.raises(ValueError, match="representation"):
        build_examples([], representation="bits")
    with pytest.raises(ValueError, match="unknown example kinds"):
        build_examples([], kinds=("subtasks",))
