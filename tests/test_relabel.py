import json

import numpy as np
import pytest

from vlm2vla_lab.core.errors import UserInputError
from vlm2vla_lab.core.paper_examples import OPEN_POT_ANNOTATION, OPEN_POT_INSTRUCTION
from vlm2vla_lab.core.prompts import ANNOTATOR_PROMPT
from vlm2vla_lab.data.annotation import AnnotationError, AnnotationMismatch, parse_annotation, validate_annotation
from vlm2vla_lab.data.annotators import (
    GoogleGenAIBackend,
    LLMAnnotator,
    RuleAnnotator,
    annotator_prompt,
    boundary_f1,
    parse_instruction,
)
from vlm2vla_lab.data.relabel import annotate_trajectory, annotator_settings, load_dlan, relabel
from vlm2vla_lab.data.synthetic import synthetic_trajectories, trajectory_from_steps


def pot_trajectory():
    steps = parse_annotation(OPEN_POT_ANNOTATION)
    return trajectory_from_steps([s.actions for s in steps], OPEN_POT_INSTRUCTION)


# --- the paper's annotation example -----------------------------------------------------------


def test_paper_annotation_example_parses_into_6_steps_and_29_actions():
    steps = parse_annotation(OPEN_POT_ANNOTATION)
    assert [s.step_description for s in steps] == [
        "Move to Lid Handle",
        "Grasp Lid Handle",
        "Lift Lid",
        "Move Lid to Placement Spot & Lower",
        "Release Lid",
        "Retract",
    ]
    assert [len(s.actions) for s in steps] == [9, 1, 7, 5, 1, 6]
    assert steps[1].actions == [[0.002, -0.007, -0.010, 0.0]]
    assert (
        steps[0].main_movements
        == "Primarily backward (-dx), right (-dy), and downward (-dz) movements. Gripper remains open (1)."
    )
    assert "\n" not in steps[0].reasoning  # the paper's wrapped lines are joined


def test_paper_annotation_validates_against_a_trajectory_built_from_it():
    traj = pot_trajectory()
    assert traj.num_steps == 29
    steps = validate_annotation(parse_annotation(OPEN_POT_ANNOTATION), traj)
    assert [s.start for s in steps] == [0, 9, 10, 17, 22, 23]
    assert steps[-1].end == 29


def test_prompt_format_with_lower_case_keys_in_a_code_fence():
    text = (
        "Here is my analysis.\n```json\n"
        + json.dumps(
            [{"step_description": "Grasp the Pepper", "actions": [[0.01, 0.026, 0.002, 1.0], [0.003, 0.002, 0.001, 0]]}]
        )
        + "\n```\nDone."
    )
    steps = parse_annotation(text)
    assert steps[0].step_description == "Grasp the Pepper" and steps[0].reasoning == ""
    assert steps[0].actions[1] == [0.003, 0.002, 0.001, 0.0]


def test_single_object_and_steps_wrapper_are_accepted():
    one = '{"step_description": "Release", "actions": [[0, 0, 0, 1]]}'
    assert len(parse_annotation(one)) == 1
    wrapped = '{"steps": [' + one + ", " + one + "]}"
    assert len(parse_annotation(wrapped)) == 2


def test_annotator_prompt_is_the_papers_with_the_log_filled_in():
    traj = pot_trajectory()
    prompt = annotator_prompt(traj)
    head = ANNOTATOR_PROMPT.split("{trajectory_log_content}")[0].replace("{{", "{").replace("}}", "}")
    assert prompt.startswith(head)
    assert '{\n"step_description": "Grasp the Pepper",' in prompt  # the example has single braces
    assert "Instruction: open the silver pot" in prompt
    assert "9: [0.002, -0.007, -0.01, 0.0]" in prompt
    assert prompt.count("\n28: ") == 1 and "\n29: " not in prompt


MALFORMED = [
    ("I could not do it.", "no JSON list of steps"),
    ('[{"step_description": "Move", "actions": [[0, 0, 0, 1]]', "not valid JSON"),
    ("[]", "has no steps"),
    ('{"foo": 1}', "object with keys ['foo']"),
    ('"just a string"', "no JSON list"),
    ("[1, 2]", "step 0 is a int"),
    ('[{"actions": [[0, 0, 0, 1]]}]', "step 0: field 'step_description' is missing"),
    ('[{"step_description": "", "actions": [[0, 0, 0, 1]]}]', "step 0: field 'step_description' is missing or empty"),
    ('[{"step_description": "Move"}]', "step 0 ('Move'): field 'actions' is missing"),
    ('[{"step_description": "Move", "actions": []}]', "field 'actions' must be a non-empty list"),
    ('[{"step_description": "Move", "actions": "[[0,0,0,1]]"}]', "field 'actions' must be a non-empty list"),
    (
        '[{"step_description": "A", "actions": [[0,0,0,1]]}, {"step_description": "Lift", "actions": [[0, 0, 1]]}]',
        "step 1 ('Lift'): field 'actions' row 0",
    ),
    ('[{"step_description": "Lift", "actions": [[0, 0, "up", 1]]}]', "row 0 value 2 is 'up'"),
    ('[{"step_description": "Lift", "actions": [[0, 0, true, 1]]}]', "row 0 value 2 is True"),
    ('[{"step_description": "Lift", "actions": [[0, 0, NaN, 1]]}]', "not a finite number"),
    ('[{"step_description": "Lift", "reasoning": 5, "actions": [[0, 0, 0, 1]]}]', "field 'reasoning' must be a string"),
]


@pytest.mark.parametrize("text, message", MALFORMED)
def test_malformed_annotations_name_the_step_and_field(text, message):
    with pytest.raises(AnnotationError) as err:
        parse_annotation(text)
    assert message in str(err.value)


def test_validation_says_where_actions_differ():
    traj = pot_trajectory()
    steps = parse_annotation(OPEN_POT_ANNOTATION)
    steps[2].actions[3] = [0.5, 0.0, 0.0, 0.0]
    with pytest.raises(
        AnnotationMismatch,
        match=r"step 2 \('Lift Lid'\) action 3 is \[0.5, 0.0, 0.0, 0.0\], but logged action 13 is \[-0.004, 0.0, 0.002, 0.0\]",
    ):
        validate_annotation(steps, traj)
    steps = parse_annotation(OPEN_POT_ANNOTATION)[:-1]
    with pytest.raises(AnnotationMismatch, match="covers 23 of 29 logged actions; actions 23..28 are missing"):
        validate_annotation(steps, traj)
    steps = parse_annotation(OPEN_POT_ANNOTATION)
    steps[-1].actions.append([0.0, 0.0, 0.0, 1.0])
    with pytest.raises(AnnotationMismatch, match="goes past the end"):
        validate_annotation(steps, traj)


def test_validation_compares_at_the_logs_precision():
    traj = pot_trajectory()
    steps = parse_annotation(OPEN_POT_ANNOTATION)
    steps[0].actions[1] = [-0.0021, -0.0019, -0.0131, 1.0]  # same at 3 decimals
    assert validate_annotation(steps, traj)[0].start == 0


# --- the rule-based annotator ------------------------------------------------------------------


def test_instruction_parsing():
    assert parse_instruction("put the carrot on the yellow plate") == ("carrot", "yellow plate")
    assert parse_instruction("Place the eggplant into the pan.") == ("eggplant", "pan")
    assert parse_instruction("pick up the carrot") == ("carrot", None)
    assert parse_instruction("open the silver pot") == ("silver pot", None)


def test_rule_annotator_recovers_the_ground_truth_segmentation():
    trajs = synthetic_trajectories(60, seed=500)
    ann = RuleAnnotator()
    scores, names = [], []
    for t in trajs:
        steps = ann.annotate(t)
        assert sum(len(s.actions) for s in steps) == t.num_steps
        scores.append(boundary_f1([s.start for s in steps], [seg[1] for seg in t.metadata["segments"]], tolerance=1))
        names.append([s.step_description for s in steps])
    assert np.mean(scores) > 0.9, np.mean(scores)  # measured: about 0.98 on these seeds
    place = next(n for n, t in zip(names, trajs) if t.metadata["target"] == "yellow plate")
    assert (
        place[0].startswith("Move")
        and "Grasp the" in place[place.index(next(x for x in place if x.startswith("Grasp")))]
    )
    assert place[-1] == "Retract" and any(x.startswith("Release the") for x in place)
    assert any(
        x == f"Move the {trajs[names.index(place)].metadata['object'].title()} to the Yellow Plate" for x in place
    )


def test_rule_annotator_on_the_papers_pot_trajectory_keeps_every_action():
    traj = pot_trajectory()
    steps = RuleAnnotator().annotate(traj)
    assert [s.step_description for s in steps][:2] == ["Move to the Silver Pot", "Grasp the Silver Pot"]
    # the annotator splits at the same gripper transitions as Gemini did (actions 9 and 22)
    starts = [s.start for s in steps]
    assert 9 in starts and 22 in starts


def test_boundary_f1():
    assert boundary_f1([0, 5, 10], [0, 5, 10]) == 1.0
    assert boundary_f1([0, 6, 10], [0, 5, 10], tolerance=1) == 1.0
    assert boundary_f1([0, 7], [0, 5, 10], tolerance=1) == 0.0
    assert boundary_f1([0, 5], [0, 5, 10]) == pytest.approx(2 / 3)


# --- the LLM annotator with a fake backend ------------------------------------------------------


class FakeBackend:
    """Returns the scripted answers in turn and records what it was sent."""

    def __init__(self, answers):
        self.answers = list(answers)
        self.calls = []

    def __call__(self, prompt, images):
        self.calls.append((prompt, len(images)))
        return self.answers.pop(0)


def test_llm_annotator_parses_a_good_answer():
    backend = FakeBackend([OPEN_POT_ANNOTATION])
    ann = LLMAnnotator(backend, max_images=4)
    steps = ann.annotate(pot_trajectory())
    assert len(steps) == 6 and ann.attempts == 1 and ann.retries == 0
    assert backend.calls[0][1] == 4 and "trajectory log content" in backend.calls[0][0]


def test_llm_annotator_retries_malformed_and_mismatching_answers():
    wrong = OPEN_POT_ANNOTATION.replace("[ 0.002,  -0.007,  -0.010,  0.0 ]", "[ 0.002,  -0.007,  -0.011,  0.0 ]")
    backend = FakeBackend(["Sorry, here you go: [{", wrong, OPEN_POT_ANNOTATION])
    ann = LLMAnnotator(backend, max_retries=2)
    steps = ann.annotate(pot_trajectory())
    assert len(steps) == 6 and ann.attempts == 3 and ann.retries == 2
    assert "not valid JSON" in ann.last_errors[0] and "logged action 9" in ann.last_errors[1]


def test_llm_annotator_gives_up_after_the_last_retry():
    ann = LLMAnnotator(FakeBackend(["nope", "nope"]), max_retries=1)
    with pytest.raises(AnnotationError, match="2 answer"):
        ann.annotate(pot_trajectory())


def test_gemini_backend_without_a_key_says_what_to_do(monkeypatch):
    monkeypatch.delenv("GEMINI_API_KEY", raising=False)
    monkeypatch.delenv("GOOGLE_API_KEY", raising=False)
    with pytest.raises(UserInputError, match="GEMINI_API_KEY"):
        GoogleGenAIBackend()


# --- relabel: incremental, resumable, failures recorded ----------------------------------------


class Interrupting:
    """RuleAnnotator that raises KeyboardInterrupt on the n-th call (a user pressing Ctrl-C)."""

    name = "rule"

    def __init__(self, n):
        self.n, self.calls, self.inner = n, 0, RuleAnnotator()

    def annotate(self, t):
        self.calls += 1
        if self.calls == self.n:
            raise KeyboardInterrupt
        return self.inner.annotate(t)

    def settings(self):  # it writes what the rule annotator writes
        return annotator_settings(self.inner)


class FailingOn:
    name = "rule"

    def __init__(self, bad_ids):
        self.bad, self.inner = set(bad_ids), RuleAnnotator()

    def annotate(self, t):
        if t.trajectory_id in self.bad:
            raise AnnotationError(f"the annotator could not segment {t.trajectory_id}")
        return self.inner.annotate(t)

    def settings(self):
        return annotator_settings(self.inner)


def test_interrupted_relabel_resumes_without_loss_or_duplicates(tmp_path, small_trajectories):
    out = tmp_path / "dlan"
    with pytest.raises(KeyboardInterrupt):
        relabel(small_trajectories, Interrupting(8), out, shard_size=3, progress=False)
    first = load_dlan(out)
    assert len(first) == 6  # two whole shards; the 7th annotation is staged, not lost
    assert len(list((out / "staging").glob("*.pkl"))) == 1
    (out / "data" / "shard-00009.parquet.tmp").write_bytes(b"half a shard")  # a hard kill mid-write
    counting = Interrupting(10**9)
    report = relabel(small_trajectories, counting, out, shard_size=3, progress=False)
    assert report.skipped == 6 and report.written == 6 and report.failed == 0
    assert counting.calls == 5  # the staged one was not annotated again
    ids = [a.trajectory_id for a in load_dlan(out)]
    assert ids == [t.trajectory_id for t in small_trajectories]  # input order, no duplicates
    assert not list((out / "data").glob("*.tmp")) and not list((out / "staging").glob("*.pkl"))
    clean = tmp_path / "clean"
    relabel(small_trajectories, RuleAnnotator(), clean, shard_size=3, progress=False)
    for a, b in zip(sorted((out / "data").iterdir()), sorted((clean / "data").iterdir()), strict=True):
        assert a.name == b.name and a.read_bytes() == b.read_bytes()  # as if never interrupted
    again = relabel(small_trajectories, RuleAnnotator(), out, shard_size=3, progress=False)
    assert again.written == 0 and again.skipped == 12


def test_relabel_records_failures_and_goes_on(tmp_path, small_trajectories):
    out = tmp_path / "dlan"
    bad = [small_trajectories[2].trajectory_id, small_trajectories[5].trajectory_id]
    report = relabel(small_trajectories, FailingOn(bad), out, shard_size=4, progress=False)
    assert report.written == 10 and report.failed == 2
    lines = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    assert [x["trajectory_id"] for x in lines] == bad
    assert "could not segment" in lines[0]["reason"]
    with open(out / "failures.jsonl", "a") as fh:
        fh.write('{"trajectory_id": "cut sh')  # a line cut short by an interruption
    skipped = relabel(small_trajectories, RuleAnnotator(), out, progress=False)
    assert skipped.written == 0 and skipped.skipped == 12
    retried = relabel(small_trajectories, RuleAnnotator(), out, retry_failed=True, progress=False)
    assert retried.written == 2 and len(load_dlan(out)) == 12


def test_relabel_rejects_duplicate_ids(tmp_path, small_trajectories):
    with pytest.raises(ValueError, match="appears twice"):
        relabel([small_trajectories[0], small_trajectories[0]], RuleAnnotator(), tmp_path / "d", progress=False)


def test_dlan_round_trip_keeps_logged_actions_and_step_frames(tmp_path, small_trajectories):
    relabel(small_trajectories[:2], RuleAnnotator(), tmp_path / "d", progress=False)
    loaded = {a.trajectory_id: a for a in load_dlan(tmp_path / "d")}
    for t in small_trajectories[:2]:
        mem = annotate_trajectory(t, RuleAnnotator())
        disk = loaded[t.trajectory_id]
        assert [s.step_description for s in disk.steps] == [s.step_description for s in mem.steps]
        np.testing.assert_allclose(np.concatenate([s.actions for s in disk.steps]), t.actions)
        for s, o in zip(disk.steps, disk.observations):
            np.testing.assert_array_equal(o, t.images[s.start])
        np.testing.assert_array_equal(disk.observations[-1], t.images[-1])
    import datasets

    ds = datasets.load_dataset("parquet", data_files=str(tmp_path / "d" / "data" / "*.parquet"), split="train")
    assert ds.num_rows == 2 and "observations" in ds.column_names


def test_gemini_backend_sends_frames_and_prompt_through_google_genai(monkeypatch):
    """The real google-genai client, with its network call replaced: what would be sent, and the text back."""
    backend = GoogleGenAIBackend(model="gemini-2.5-flash", api_key="offline-test-key", temperature=0.2)
    sent = {}

    def fake_generate_content(model, contents, config=None):
        sent.update(model=model, contents=contents, config=config)
        return type("Response", (), {"text": OPEN_POT_ANNOTATION})()

    monkeypatch.setattr(backend.client.models, "generate_content", fake_generate_content)
    steps = LLMAnnotator(backend, max_images=3).annotate(pot_trajectory())
    assert len(steps) == 6
    assert sent["model"] == "gemini-2.5-flash" and sent["config"].temperature == 0.2
    images, prompt = sent["contents"][:-1], sent["contents"][-1]
    assert len(images) == 3 and all(p.inline_data.mime_type == "image/jpeg" for p in images)
    assert prompt.startswith("Attached are images of a robot performing a task")


def test_relabel_reads_bridge_folders_lazily_and_records_broken_ones(tmp_path, small_trajectories):
    from vlm2vla_lab.data.trajectories import bridge_folders, write_bridge_trajectory

    for i, t in enumerate(small_trajectories[:4]):
        write_bridge_trajectory(t, tmp_path / "raw" / f"scene{i % 2}" / f"traj{i}")
    (tmp_path / "raw" / "scene1" / "traj3" / "lang.txt").unlink()
    folders = bridge_folders(tmp_path / "raw")
    assert [f.trajectory_id for f in folders] == ["scene0__traj0", "scene0__traj2", "scene1__traj1", "scene1__traj3"]
    report = relabel(folders, RuleAnnotator(), tmp_path / "dlan", progress=False)
    assert report.written == 3 and report.failed == 1
    assert "lang.txt is missing" in report.failures["scene1__traj3"]
    # a resumed run skips finished folders without reading them
    (tmp_path / "raw" / "scene0" / "traj0" / "policy_out.pkl").write_bytes(b"garbage")
    again = relabel(bridge_folders(tmp_path / "raw"), RuleAnnotator(), tmp_path / "dlan", progress=False)
    assert again.skipped == 4 and again.failed == 0
