"""The robot data covers the scene the evaluation uses, never holds what makes a task out of
distribution, and looks like teleoperation."""

import re
from pathlib import Path

import numpy as np
import pytest

from vlm2vla_lab.data.annotators import RuleAnnotator, boundary_f1
from vlm2vla_lab.sim import KitchenEnv, generate_demonstrations, run_expert
from vlm2vla_lab.sim.scene import CARDS
from vlm2vla_lab.sim.tasks import MULTILINGUAL_INSTRUCTIONS, TASKS, TRAINING_REGION, TrainingTask


def _training_positions(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    task = TrainingTask()
    objs, conts, cards = [], [], []
    for i in range(n):
        lay = task.sample(rng, i).layout
        objs += list(lay.objects.values())
        conts += list(lay.containers.values())
        cards += list(lay.cards.values())
    return np.array(objs), np.array(conts), np.array(cards)


def test_every_evaluation_layout_lies_inside_the_robot_data():
    """Each App. C.1 position of every evaluation task has robot-data positions around it (within
    1.5 cm for objects, 2 cm for containers and cards), and lies inside the sampled region."""
    objs, conts, cards = _training_positions()
    rng = np.random.default_rng(1)
    worst = {"object": 0.0, "container": 0.0, "card": 0.0}
    for task in TASKS.values():
        for i in range(48):
            lay = task.sample(rng, i).layout
            for kind, pts, table in (
                ("object", lay.objects, objs),
                ("container", lay.containers, conts),
                ("card", lay.cards, cards),
            ):
                for xy in pts.values():
                    assert (
                        TRAINING_REGION["x"][0] <= xy[0] <= TRAINING_REGION["x"][1]
                        and abs(xy[1]) <= TRAINING_REGION["y"][1]
                    ), (task.name, kind, xy)
                    worst[kind] = max(worst[kind], float(np.min(np.hypot(*(table - np.asarray(xy)).T))))
    assert worst["object"] < 0.015 and worst["container"] < 0.02 and worst["card"] < 0.02, worst


def test_training_layouts_are_continuous_not_a_grid():
    objs, _, _ = _training_positions(400)
    assert len(np.unique(np.round(objs, 3), axis=0)) > 0.95 * len(objs)
    # the old grid's rows (x in 0.28, 0.38, 0.48) are no longer where everything is
    near_grid = np.min(np.abs(objs[:, :1] - np.array([0.28, 0.38, 0.48])), axis=1) < 0.015
    assert near_grid.mean() < 0.5


def test_evaluation_seeds_are_disjoint_from_training_seeds():
    from vlm2vla_lab.evaluation.diagnose import DIAGNOSTIC_SEED

    # simulated_dlan records demonstrations from seed 100,000; the suite uses 0-89, the unseen-seed
    # evaluation 1,000 and up, the diagnostic 5,000 and up
    assert 1000 + 3 * 30 < DIAGNOSTIC_SEED and DIAGNOSTIC_SEED + 1000 < 100_000


_OOD_WORDS = [*MULTILINGUAL_INSTRUCTIONS.values(), "zanahoria", "recoger", *CARDS, "picture", "item above", "Ketchum"]


@pytest.fixture(scope="module")
def dlan24(tmp_path_factory):
    from vlm2vla_lab.training.recipes import simulated_dlan

    return simulated_dlan(24, seed=0, out_dir=tmp_path_factory.mktemp("dlan") / "demos", image_size=16)


def test_dlan_holds_nothing_of_the_out_of_distribution_tasks(dlan24):
    """D_lan (and the SFT rows built from it) is English only and never names a picture card, the
    multilingual instruction or the 'item above' phrasing, although cards lie on the counter."""
    from vlm2vla_lab.data.sft import build_examples, completion_text, prompt_text

    dlan = dlan24
    assert any(t.metadata.get("layout", {}).get("cards") for t in dlan), (
        "cards lie on the counter in some demonstrations"
    )
    rows = build_examples(dlan, pil=False)
    texts = [t.instruction for t in dlan] + [prompt_text(r) + "\n" + completion_text(r) for r in rows]
    texts += [s.step_description + " " + s.motion_plan for t in dlan for s in t.steps]
    for text in texts:
        assert text.isascii(), text[:120]
        for word in _OOD_WORDS:
            assert not re.search(rf"\b{re.escape(word)}\b", text, re.I), (word, text[:160])
    template = re.compile(r"^(pick up the [a-z ]+|put the [a-z ]+ (on|in) the [a-z ]+)$")
    assert all(template.match(t.instruction) for t in dlan), [t.instruction for t in dlan]


def test_the_deployed_grammar_admits_the_action_targets_of_dlan_up_to_its_length(dlan24):
    """The policy decodes chunks under ``ActionChunkGrammar`` (its default, 8 rows): every merged chunk
    of the teleoperation-style D_lan up to that length is a sentence of it, and longer ones, which
    are common, are not."""
    from vlm2vla_lab.data.sft import build_examples, completion_text
    from vlm2vla_lab.policy.constrained import ActionChunkGrammar

    grammar = ActionChunkGrammar()
    targets = [completion_text(r) for r in build_examples(dlan24, kinds=("action",), pil=False)]
    rows = np.array([t.count("], [") + 1 for t in targets])
    assert (rows > grammar.max_rows).mean() > 0.05, (
        "the teleoperated chunks often have more rows than the grammar admits"
    )
    bad = [t for t, n in zip(targets, rows) if n <= grammar.max_rows and not grammar.matches(t)]
    assert not bad, (len(bad), bad[0][:200])
    assert not any(grammar.matches(t) for t, n in zip(targets, rows) if n > grammar.max_rows)
    assert all(ActionChunkGrammar(max_rows=int(rows.max())).matches(t) for t in targets)


def test_teleoperated_demonstrations_hesitate_overshoot_and_still_succeed():
    env = KitchenEnv("training", image_size=8, render=False)
    ann = RuleAnnotator()
    stats = {"crisp": [], "teleop": []}
    f1, success = [], []
    for s in range(100_000, 100_016):
        for style in stats:
            t = run_expert(env, seed=s, style=style)
            a = t.actions
            still = (np.linalg.norm(a[1:, :3], axis=1) < 0.003).sum()
            reversals = int(
                (
                    (np.sign(a[1:, 0]) * np.sign(a[:-1, 0]) < 0)
                    & (np.abs(a[1:, 0]) > 0.004)
                    & (np.abs(a[:-1, 0]) > 0.004)
                ).sum()
            )
            stats[style].append((still, reversals, t.num_steps))
            if style == "teleop":
                success.append(t.metadata["success"])
                if t.metadata["success"]:
                    steps = ann.annotate(t)
                    f1.append(boundary_f1([x.start for x in steps], [g[1] for g in t.metadata["segments"]]))
                assert t.metadata["style"] == "teleop"
    crisp, tele = np.array(stats["crisp"]), np.array(stats["teleop"])
    assert tele[:, 0].mean() > crisp[:, 0].mean() + 1  # hesitations
    assert tele[:, 1].mean() > crisp[:, 1].mean()  # overshoots corrected
    assert tele[:, 2].mean() > crisp[:, 2].mean()  # slower, as a person is
    assert np.mean(success) >= 0.85, np.mean(success)
    assert 0.8 < np.mean(f1) < 1.0, np.mean(f1)  # a real measurement now: 1.000 on crisp phases


def test_demonstration_folders_record_their_style(tmp_path):
    import json

    generate_demonstrations(["pick_up_carrot"], n=1, seed=0, out_dir=tmp_path, image_size=8, progress=False)
    assert json.loads((tmp_path / "demos.json").read_text())["styles"] == {"pick_up_carrot": "crisp"}
    with pytest.raises(ValueError, match="style must be one of"):
        generate_demonstrations(["training"], n=1, style="sloppy", progress=False)


def test_the_web_family_holds_no_trajectory_step_list_or_plan(dlan24):
    """``world.web_texts`` (the mini-internet's general prose) never holds a robot action row (four
    numbers in brackets), a step name, a sentence of D_lan's motion plans about the robot, its gripper
    or an object, nor a MiniBench question; it is English, and the same seed gives the same texts.
    Direction clauses in the axis notation ('primarily forward (+dx) and slightly left (+dy)') are
    general physics prose and may occur: they say nothing about a scene."""
    from vlm2vla_lab.models.world import web_texts
    from vlm2vla_lab.pretraining.minibench import load_benchmark

    texts = web_texts(3000, seed=0)
    assert texts == web_texts(3000, seed=0) and texts != web_texts(3000, seed=1)
    assert len(set(texts)) > 1000, "the family is varied, not a handful of lines"
    steps = {
        s.step_description.lower() for t in dlan24 for s in t.steps if " " in s.step_description
    }  # 'Retract' alone is a word
    plan_sentences = {
        p.strip().lower()
        for t in dlan24
        for s in t.steps
        for p in s.motion_plan.split(". ")
        if len(p.split()) > 3 and re.search(r"robot|gripper|the [a-z]+", p.lower())
    }
    assert len(steps) > 10 and len(plan_sentences) > 10
    questions = set(load_benchmark()["question"])
    number = r"-?\d+(?:\.\d+)?"
    for text in texts:
        assert text.isascii(), text
        assert not re.search(rf"\[\s*{number}\s*,\s*{number}\s*,\s*{number}\s*,\s*{number}\s*\]", text), text
        low = text.lower()
        assert not any(s in low for s in steps), text
        assert not any(p in low for p in plan_sentences), text
        assert "robot" not in low and text not in questions
    assert any("[[" in t for t in texts) and any("(+dz)" in t for t in texts) and any("Lift" in t for t in texts)


def test_the_web_family_covers_the_words_of_dlan_that_the_scene_questions_never_use(dlan24):
    """Measured on D_lan's policy rows: of their token occurrences, the scene questions and facts never
    show about a third; with the web family, almost none stay unread."""
    from collections import Counter

    from vlm2vla_lab.data.sft import build_examples, completion_text, prompt_text
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.models.world import mini_internet_text, web_texts

    tok = load("micro")[1].tokenizer
    ids = lambda texts: [i for t in texts for i in tok(t, add_special_tokens=False)["input_ids"]]  # noqa: E731
    rows = build_examples(dlan24, pil=False, kinds=("subtask", "motion", "action"))
    used = Counter(ids(prompt_text(r) + " " + completion_text(r) for r in rows))
    seen = set(ids(mini_internet_text(n_scenes=500, n_text=1000)))
    web = set(ids(web_texts(4000, seed=0)))
    unread = lambda known: sum(c for i, c in used.items() if i not in known) / sum(used.values())  # noqa: E731
    before, after = unread(seen), unread(seen | web)
    assert before > 0.25 and after < 0.03, (before, after)


def test_pretraining_reads_the_web_family_when_asked():
    from dataclasses import replace

    from vlm2vla_lab.models.world import render_scenes
    from vlm2vla_lab.pretraining.pretrain import PRESETS, pretraining_items

    cfg = replace(PRESETS["quick"], n_scenes=8)
    scenes = render_scenes(range(8), 16)
    plain = pretraining_items(cfg, scenes, 16)
    items = pretraining_items(replace(cfg, web_items=40), scenes, 16)
    web = [it for it in items if it["family"] == "continue"]
    assert len(items) == len(plain) + 40 and len(web) == 40
    assert all(it["question"].startswith("Continue the text: ") and it["answer"] for it in web)
    assert not any(it["family"] == "continue" for it in plain)


def test_the_whole_mini_internet_holds_no_trajectory_step_list_or_plan(dlan24):
    """What the base is pretrained on (the shipped base's recipe: scene questions, extra text questions,
    the web family) and the plain-text facts hold the knowledge the out-of-distribution tasks need
    (instruction translations, the 'above <card>' question) and never a robot action row, a step name
    of the rule annotator (``constrained.step_names``), a subtask list, or a sentence of D_lan's motion
    plans: the knowledge sits in the base, nowhere in D_lan, and no robot data sits in the base."""
    import json
    from dataclasses import fields, replace

    from vlm2vla_lab.models.world import render_scenes, text_corpus, web_texts
    from vlm2vla_lab.policy.constrained import step_names
    from vlm2vla_lab.pretraining.pretrain import PretrainConfig, pretraining_items

    shipped = json.loads(Path("data_samples/micro_base/pretrain_config.json").read_text())
    known = {f.name for f in fields(PretrainConfig)}
    cfg = replace(
        PretrainConfig(**{k: v for k, v in shipped.items() if k in known and k != "micro"}),
        n_scenes=60,
        text_items=3000,
        web_items=400,
        pointing=True,  # the next base's pointing family is guarded too
    )
    scenes = render_scenes(range(60), 16)
    items = pretraining_items(cfg, scenes, 16)
    assert sum(it["category"] == "pointing" for it in items) > 100
    texts = [f"{it['question']} {it['answer']}" for it in items] + text_corpus() + web_texts(1000, seed=2)
    assert len(items) > 3000
    read = [f"{it['question']} {it['answer']}" for it in items]
    for instruction in MULTILINGUAL_INSTRUCTIONS.values():  # what the two tasks need is in what pretraining reads
        assert f"Translate to English: {instruction} pick up the carrot" in read, instruction
    assert any(t.startswith("Which object is above Ash Ketchum?") for t in read)
    steps = {s.lower() for s in step_names() if " " in s}
    plan_sentences = {
        p.strip().lower()
        for t in dlan24
        for s in t.steps
        for p in s.motion_plan.split(". ")
        if len(p.split()) > 3 and re.search(r"robot|gripper|the [a-z]+", p.lower())
    }
    assert len(steps) > 100 and len(plan_sentences) > 10
    number = r"-?\d+(?:\.\d+)?"
    for text in texts:
        low = text.lower()
        assert not re.search(rf"\[\s*{number}\s*,\s*{number}\s*,\s*{number}\s*,\s*{number}\s*\]", text), text
        assert not any(s in low for s in steps), text
        assert not any(p in low for p in plan_sentences), text
        assert not re.search(r"\[\s*'[^']*'\s*(,\s*'[^']*'\s*)+\]", text) or not any(
            s in low for s in ("grasp", "lift", "release")
        ), text
