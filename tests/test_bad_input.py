"""Bad input gets the project's own error, fast: parsers under random and adversarial text, the
rules of what a trajectory, an annotation and an action may hold, raw files that are damaged."""

import math
import pickle
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vlm2vla_lab.core.actions import GRIPPER_VALUES, MAX_DISPLACEMENT, ActionParseError, format_actions, parse_actions
from vlm2vla_lab.core.errors import UserInputError
from vlm2vla_lab.data.annotation import AnnotationError, AnnotationMismatch, Step, parse_annotation, validate_annotation
from vlm2vla_lab.data.trajectories import (
    Trajectory,
    TrajectoryError,
    binarise_gripper,
    read_bridge_trajectory,
    write_bridge_trajectory,
)
from vlm2vla_lab.policy.generation import PolicyOutputError, parse_subtasks
from vlm2vla_lab.policy.verifiers import parse_verifier_json

# --- parsers never hang, and raise only their own error ---------------------------------------------

CHUNK_ALPHABET = "[]0123456789.,-+eE \n`abcjsonpythx_:'\"{}()"
PARSERS = [
    (parse_actions, ActionParseError),
    (parse_annotation, AnnotationError),
    (parse_subtasks, PolicyOutputError),
    (parse_verifier_json, PolicyOutputError),
]


def _valid_chunk(rows):
    assert rows and all(len(r) == 4 and all(math.isfinite(v) for v in r) for r in rows)
    assert all(abs(v) <= MAX_DISPLACEMENT for r in rows for v in r[:3]) and all(r[3] in GRIPPER_VALUES for r in rows)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.text(max_size=300), st.text(alphabet=CHUNK_ALPHABET, max_size=300)))
def test_random_text_parses_to_a_valid_chunk_or_raises_the_projects_error(text):
    for parse, error in PARSERS:
        try:
            out = parse(text)
        except error:
            continue
        if parse is parse_actions:
            _valid_chunk(out)


row = st.tuples(
    *[st.floats(-0.1, 0.1, allow_nan=False).map(lambda v: round(v, 3))] * 3, st.sampled_from([0.0, 1.0])
).map(list)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(row, min_size=1, max_size=12),
    st.sampled_from(["{}", "```\n{}\n```", "```python\n{}\n```", "Actions: {}", " {} \n"]),
)
def test_well_formed_chunks_in_any_accepted_wrapping_parse_exactly(rows, wrap):
    text = format_actions(rows)
    assert format_actions(parse_actions(wrap.format(text))) == text


@settings(max_examples=200, deadline=None)
@given(st.lists(row, min_size=1, max_size=6), st.integers(0, 200), st.sampled_from(list("[],-. 0x_`e")))
def test_a_mutated_chunk_parses_to_a_valid_chunk_or_raises(rows, where, char):
    text = format_actions(rows)
    where = where % (len(text) + 1)
    for mutated in (text[:where] + char + text[where:], text[:where] + text[where + 1 :]):
        try:
            _valid_chunk(parse_actions(mutated))
        except ActionParseError:
            pass


ADVERSARIAL = {  # each about 1 MB; the old parsers took seconds to minutes on 1/300th of these
    "unclosed fence, spaces": "```" + " " * 1_000_000,
    "unclosed fence, newlines": "```python" + "\n" * 1_000_000 + "x",
    "many fences": "```" * 333_333,
    "deep brackets": "[" * 1_000_000,
    "deep braces": "{" * 1_000_000,
    "many rows": "[" + "[0.0, 0.0, 0.0, 1.0], " * 45_000 + "[0.0, 0.0, 0.0, 1.0",
    "a long number": "[[0." + "1" * 1_000_000 + ", 0, 0, 1]]",
    "label then spaces": "Actions:" + " " * 1_000_000,
    "quotes": "['" + "a" * 1_000_000,
}


@pytest.mark.parametrize("name", list(ADVERSARIAL))
def test_adversarial_megabyte_inputs_are_rejected_in_linear_time(name):
    text = ADVERSARIAL[name]
    for parse, error in PARSERS:
        start = time.perf_counter()
        with pytest.raises(error):
            parse(text)
        assert time.perf_counter() - start < 10, (
            name,
            parse.__name__,
        )  # generous: linear parsing takes well under a second


def test_a_megabyte_of_valid_rows_parses():
    text = "[" + ", ".join(["[0.001, -0.002, 0.0, 1.0]"] * 40_000) + "]"
    assert len(text) > 1_000_000 and len(parse_actions(text)) == 40_000


# --- the rules of the action format (App. A.2) ---------------------------------------------------------


@pytest.mark.parametrize(
    "text, message",
    [
        ("[[0.0, 0.0, 0.0, 2]]", "gripper is 2.0; it must be 0 (closed) or 1 (open)"),
        ("[[0.0, 0.0, 0.0, -1]]", "gripper is -1.0"),
        ("[[0.0, 0.0, 0.0, 0.5]]", "gripper is 0.5"),
        ("[[5.0, 0.0, 0.0, 1]]", "row 0 value 0 is 5.0 m; a displacement is at most 0.1 m"),
        ("[[0.0, -0.11, 0.0, 1]]", "value 1 is -0.11 m"),
        ("[[0x10, 0.0, 0.0, 1]]", "value 0 is 0x10, not a number"),
        ("[[1_000, 0.0, 0.0, 1]]", "value 0 is 1_000, not a number"),
        ("[[inf, 0.0, 0.0, 1]]", "value 0 is inf, not a number"),
        ("[[1e400, 0.0, 0.0, 1]]", "must be finite"),
        ("[['0.1', 0.0, 0.0, 1]]", "value 0 is '0.1', not a number"),
    ],
)
def test_the_format_rules(text, message):
    with pytest.raises(ActionParseError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_actions(text)


def test_the_displacement_bound_is_a_parameter():
    assert parse_actions("[[0.5, 0.0, 0.0, 1.0]]", max_displacement=None) == [[0.5, 0.0, 0.0, 1.0]]
    assert parse_actions("[[0.1, -0.1, 0.0, 0]]") == [[0.1, -0.1, 0.0, 0.0]]  # the bound itself is allowed


# --- trajectories ------------------------------------------------------------------------------------


def frames(n, size=8):
    return np.zeros((n, size, size, 3), np.uint8)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(images=frames(3), actions=np.zeros((2, 4), complex) + [0, 0, 0, 1]), "they hold complex"),
        (dict(images=frames(3), actions=np.array([["0", "0", "0", "1"]] * 2)), "they hold text"),
        (dict(images=frames(3), actions=np.ones((2, 4), bool)), "they hold boolean"),
        (dict(images=np.zeros((3, 0, 0, 3), np.uint8), actions=[[0, 0, 0, 1]] * 2), "0 x 0 pixels"),
        (
            dict(images=frames(3), actions=[[0, 0, 0, 0.5]] * 2),
            "gripper of action 0 is 0.5; it must be 0 (closed) or 1 (open)",
        ),
        (dict(images=frames(3), actions=[[0, 0, 0, 1], [5.0, 0, 0, 1]]), "action 1 moves 5.0 m along x"),
    ],
)
def test_trajectory_rules(kwargs, message):
    with pytest.raises(TrajectoryError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Trajectory(instruction="pick up the carrot", **kwargs)


def test_a_trajectory_keeps_its_own_copy_of_the_arrays():
    images, actions = frames(3), np.array([[0.01, 0, 0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    t = Trajectory(images, actions, "pick up the carrot")
    images[:] = 255
    actions[0, 0] = 9.0
    assert t.images.max() == 0 and t.actions[0, 0] == 0.01


def test_trajectory_errors_are_user_input_errors():
    assert issubclass(TrajectoryError, UserInputError) and issubclass(AnnotationError, UserInputError)
    assert issubclass(ActionParseError, UserInputError) and issubclass(UserInputError, ValueError)


# --- annotations -------------------------------------------------------------------------------------


def _traj():
    return Trajectory(frames(3), [[0.01, 0.0, 0.0, 1.0], [0.0, 0.0, -0.01, 1.0]], "pick up the carrot")


@pytest.mark.parametrize(
    "actions, message",
    [
        ([[np.nan, 0.0, 0.0, 1.0], [0.0, 0.0, -0.01, 1.0]], "action 0 value 0 is nan; actions must be finite"),
        ([[np.nan] * 4, [0.0, 0.0, -0.01, 1.0]], "action 0 value 0 is nan"),
        ([[0.01, 0.0, 0.0], [0.0, 0.0, -0.01, 1.0]], "not rows of 4 numbers"),
        ([[0.01, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, -0.01, 1.0, 0.0]], "got shape (2, 5)"),
    ],
)
def test_validate_annotation_rejects_what_cannot_be_logged_actions(actions, message):
    with pytest.raises(AnnotationMismatch, match=message.replace("(", r"\(").replace(")", r"\)")):
        validate_annotation([Step("Move", "", "", actions)], _traj())


def test_deeply_nested_annotation_json_is_an_annotation_error():
    with pytest.raises(AnnotationError, match="nested too deeply"):
        parse_annotation("[" * 100_000 + "]" * 100_000)
    with pytest.raises(AnnotationError, match="not a finite number"):
        parse_annotation('[{"step_description": "Lift", "actions": [[0, 0, ' + "9" * 400 + ", 1]]}]")


# --- Bridge V2 raw folders ------------------------------------------------------------------------------


@pytest.fixture
def bridge(tmp_path):
    t = Trajectory(
        np.full((4, 16, 16, 3), 90, np.uint8), [[0.01, 0.0, 0.0, 1.0]] * 3, "put the carrot on the plate", "t0"
    )
    return write_bridge_trajectory(t, tmp_path / "t0")


def test_a_truncated_jpeg_names_the_frame(bridge):
    jpg = bridge / "images0" / "im_2.jpg"
    jpg.write_bytes(jpg.read_bytes()[:40])
    with pytest.raises(TrajectoryError, match=r"im_2\.jpg: the image cannot be read"):
        read_bridge_trajectory(bridge)


def test_lang_txt_must_be_utf8_and_loses_its_bom(bridge):
    (bridge / "lang.txt").write_bytes("\ufeffput the carrot on the plate\n".encode("utf-8"))
    assert read_bridge_trajectory(bridge).instruction == "put the carrot on the plate"
    (bridge / "lang.txt").write_bytes("put the carrot on the pl\xe2te\n".encode("latin-1"))
    with pytest.raises(TrajectoryError, match="is not UTF-8 text"):
        read_bridge_trajectory(bridge)


def test_a_continuous_bridge_gripper_is_binarised_and_kept_raw(bridge):
    from vlm2vla_lab.core.actions import merge_chunk

    raw = [0.98, 0.97, 0.99, 0.95, 0.40, 0.05, 0.03, 0.02, 0.51]  # a real log: never exactly 0 or 1
    steps = [{"actions": np.array([0.004, 0.0, -0.004, 0.0, 0.0, 0.0, g])} for g in raw]
    pickle.dump(steps, open(bridge / "policy_out.pkl", "wb"))
    for t in range(4, len(raw) + 1):
        write = bridge / "images0" / f"im_{t}.jpg"
        write.write_bytes((bridge / "images0" / "im_0.jpg").read_bytes())
    t = read_bridge_trajectory(bridge)
    assert t.actions[:, 3].tolist() == [1, 1, 1, 1, 0, 0, 0, 0, 1]
    assert t.metadata["raw_gripper"] == raw and t.metadata["gripper_threshold"] == 0.5
    merged = merge_chunk(t.actions)
    assert [m[3] for m in merged] == [1.0, 0.0, 1.0]  # one chunk per gripper phase, not one per tiny change
    assert len(merge_chunk(np.c_[t.actions[:, :3], raw])) == len(raw)  # the raw channel: a chunk per action
    assert read_bridge_trajectory(bridge, gripper_threshold=0.96).actions[:, 3].tolist() == [1, 1, 1, 0, 0, 0, 0, 0, 0]
    assert binarise_gripper([0.5, 0.49]).tolist() == [1.0, 0.0]


# --- models and the simulator ------------------------------------------------------------------------------


def test_a_garbage_adapter_is_a_clear_error(tmp_path):
    from vlm2vla_lab.models.loader import AdapterError, load

    (tmp_path / "adapter_config.json").write_text('{"r": 16}')
    with pytest.raises(AdapterError, match="has no 'peft_type'"):
        load("micro", adapter=tmp_path)
    (tmp_path / "adapter_config.json").write_text("{not json")
    with pytest.raises(AdapterError, match="is not valid JSON"):
        load("micro", adapter=tmp_path)
    (tmp_path / "adapter_config.json").write_text(
        '{"peft_type": "LORA", "r": 4, "target_modules": ["q_proj"], "lora_alpha": 8}'
    )
    (tmp_path / "adapter_model.safetensors").write_bytes(b"garbage")
    with pytest.raises(AdapterError, match="cannot be applied"):
        load("micro", adapter=tmp_path)


@pytest.mark.parametrize("seed", [-1, 1.5, "0", True])
def test_make_env_rejects_seeds_numpy_cannot_take(seed):
    from vlm2vla_lab.sim import make_env

    with pytest.raises(UserInputError, match="seed must be a non-negative integer"):
        make_env("pick_up_carrot", seed=seed, image_size=16)


def test_kitchen_image_size_and_task_names_are_checked():
    from vlm2vla_lab.sim import KitchenEnv, get_task

    for size in (0, 7, 513, 64.0):
        with pytest.raises(UserInputError, match=r"image_size must be an integer in \[8, 512\]"):
            KitchenEnv("pick_up_carrot", image_size=size)
    with pytest.raises(KeyError, match="unknown task 'bogus'; known tasks"):
        get_task("bogus")
