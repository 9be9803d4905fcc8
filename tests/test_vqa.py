"""The mini-internet, MiniBench, both evaluation engines, the lmms-eval plugin, Table 1."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from vlm2vla_lab.evaluation import vqa
from vlm2vla_lab.models import world
from vlm2vla_lab.models.world import BENCH_SEED_OFFSET, CATEGORIES


@pytest.fixture(scope="module")
def bench():
    return vqa.load_benchmark()


@pytest.fixture(scope="module")
def micro():
    from vlm2vla_lab.models.loader import load

    return load("micro")


def test_minibench_is_shipped_with_every_category(bench):
    assert bench.num_rows >= 1200
    assert {"image", "question", "answer", "category"} <= set(bench.column_names)
    counts = pd.Series(bench["category"]).value_counts()
    # the pointing category joins the shipped file with the base that learns it (build_minibench(pointing=True))
    assert set(counts.index) == set(CATEGORIES) - {"pointing"} and counts.min() >= 40
    assert min(bench["scene_seed"]) >= BENCH_SEED_OFFSET  # held out from the pretraining corpus
    assert bench[0]["image"].size == (96, 96)


def test_pretraining_corpus_never_uses_minibench_seeds():
    with pytest.raises(ValueError, match="below"):
        world.corpus_items(10, seed=BENCH_SEED_OFFSET - 5)
    items = world.corpus_items(5, seed=0, image_size=32)
    assert {i["scene_seed"] for i in items} == set(range(5))


def test_answers_are_true_of_the_scene():
    rng = np.random.default_rng(0)
    for scene in world.render_scenes(range(30), image_size=16):
        lay = scene.layout
        for q in world.scene_questions(scene, rng):
            if q["family"] == "objects":
                assert q["answer"] == str(len(lay.objects))
            if q["family"] == "colour":
                obj = q["question"].split("the ")[1].rstrip("?")
                assert q["answer"] == lay.colours[obj]
            if q["family"] == "left_of":
                a, b = q["question"][len("Is the ") : -1].split(" to the left of the ")
                assert q["answer"] == ("yes" if lay.objects[a][1] > lay.objects[b][1] else "no")
            if q["family"] == "above":
                card = q["question"][len("Which object is above ") : -1]
                assert (
                    np.linalg.norm(np.array(lay.objects[q["answer"]]) - (np.array(lay.cards[card]) + [0.09, 0])) < 0.03
                )
            if q["family"] == "word":
                assert q["answer"] == world.CARD_WORDS[next(iter(lay.cards))]


def test_object_colours_vary_per_instance_and_are_rendered():
    """'What colour is the X?' cannot be answered from the name: each instance has one of its
    colours, and the pixels of the object show the colour the answer names."""
    from vlm2vla_lab.sim.env import SEGMENT_CLASSES, KitchenEnv
    from vlm2vla_lab.sim.scene import COLOUR_RGBA, OBJECT_COLOURS

    env = KitchenEnv(world.RandomScene(), image_size=64)
    seen, checked = {}, 0
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        labels = env.render_labels()
        for obj, colour in env.trial.layout.colours.items():
            assert colour in OBJECT_COLOURS[obj]
            seen.setdefault(obj, set()).add(colour)
            pixels = obs["image"][labels == SEGMENT_CLASSES.index(obj)]
            if len(pixels) < 4:
                continue
            mean = pixels.reshape(-1, 3).mean(0) / 255
            # the nearest of the object's own variants by hue direction (lighting scales brightness)
            score = {
                c: np.dot(
                    mean / np.linalg.norm(mean), np.array(COLOUR_RGBA[c][:3]) / np.linalg.norm(COLOUR_RGBA[c][:3])
                )
                for c in OBJECT_COLOURS[obj]
            }
            assert max(score, key=score.get) == colour, (seed, obj, colour, mean)
            checked += 1
    env.close()
    assert checked > 60
    assert all(len(v) == 2 for k, v in seen.items() if k != "green pepper")
    answers = [
        q["answer"] for it in world.build_items(range(60), image_size=16) for q in [it] if it["family"] == "colour"
    ]
    assert max(answers.count(a) for a in set(answers)) / len(answers) < 0.3


def test_corpus_has_no_robot_actions_or_plans():
    text = " ".join(world.text_corpus()) + " ".join(
        q["question"] + q["answer"] for q in world.text_questions(np.random.default_rng(0), 300)
    )
    assert "[[" not in text and "Move Above" not in text and "Grasp the" not in text
    assert "recoger la zanahoria" in text and "pick up the carrot" in text
    internet = " ".join(world.mini_internet_text(n_scenes=50, n_text=200))
    assert "[[" not in internet and "Grasp the" not in internet and "Move Above" not in internet
    assert (
        "Translate to English" in internet and "'zanahoria' is Spanish for carrot." in internet
    )  # text questions and facts


@pytest.mark.parametrize(
    "pred, answer, ok",
    [
        ("Carrot.", "carrot", True),
        ("the carrot", "carrot", True),
        ("  YES ", "yes", True),
        ("没有。", "没有", True),
        ("carrots", "carrot", False),
        ("0.045", "0.045", True),
        ("'NASA'", "nasa", True),
    ],
)
def test_normalisation(pred, answer, ok):
    assert world.exact_match(pred, answer) is ok


def test_both_engines_give_the_same_answers_with_micro(micro, bench):
    model, processor = micro
    items = bench.select(range(0, 140, 10))  # 14 items across categories
    a = vqa.evaluate_vqa(model, processor, items, engine="builtin", progress=False)
    b = vqa.evaluate_vqa(model, processor, items, engine="lmms-eval")
    assert a["overall"]["n"] == b["overall"]["n"] == 14
    assert [p["prediction"] for p in a["predictions"]] == [p["prediction"] for p in b["predictions"]]
    assert a["categories"] == b["categories"]


def test_both_engines_score_alike_when_half_the_answers_are_right(micro, bench, monkeypatch):
    """A stand-in model that answers about half the items right (decided by the question and the
    image, so the order in which an engine asks does not matter): both engines must count the same."""
    answers = {
        (q, int(np.asarray(im).sum())): a for q, im, a in zip(bench["question"], bench["image"], bench["answer"])
    }

    def half_right(model, processor, texts, images=None, **kw):
        keys = [(t, int(np.asarray(im[0]).sum())) for t, im in zip(texts, images)]
        return [answers[k].upper() + "." if k[1] % 2 else "no idea" for k in keys]

    import vlm2vla_lab.evaluation.lmms_plugin as plugin
    import vlm2vla_lab.models.loader as models

    monkeypatch.setattr(models, "generate", half_right)
    monkeypatch.setattr(plugin, "generate", half_right)
    items = bench.filter(lambda c: c in ("counting", "reading"), input_columns="category").select(range(20))
    model, processor = micro
    a = vqa.evaluate_vqa(model, processor, items, engine="builtin", progress=False, batch_size=1)
    b = vqa.evaluate_vqa(model, processor, items, engine="lmms-eval")
    assert 0.2 < a["overall"]["accuracy"] < 0.9  # some right, some wrong (measured: 0.8)
    assert a["overall"] == b["overall"]
    assert [p["correct"] for p in a["predictions"]] == [p["correct"] for p in b["predictions"]]


def test_lmms_eval_finds_the_plugin_through_its_entry_point(tmp_path):
    from lmms_eval.evaluator import simple_evaluate
    from lmms_eval.tasks import TaskManager

    tasks = vqa.lmms_task_dir(tmp_path / "tasks")
    assert (tasks / "minibench.yaml").exists() and (tasks / "minibench_text.yaml").exists()
    out = simple_evaluate(
        model="vlm2vla_lab",
        model_args="pretrained=micro",
        tasks=["minibench_counting"],
        limit=4,
        task_manager=TaskManager(include_path=str(tasks)),
        bootstrap_iters=0,
        verbosity="WARNING",
    )
    res = out["results"]["minibench_counting"]
    assert 0.0 <= res["exact_match,none"] <= 1.0
    assert len(out["samples"]["minibench_counting"]) == 4


def test_retention_table_reproduces_the_papers_table_1():
    from vlm2vla_lab.models.micro import REPO_ROOT

    scores = pd.read_csv(REPO_ROOT / "data_samples" / "paper_table1.csv", index_col="model").drop(columns="params")
    marks = pd.read_csv(REPO_ROOT / "data_samples" / "paper_table1_marks.csv", index_col="model").fillna("")
    table = vqa.retention_table(scores, base="Gemma-3-12B-IT")
    pd.testing.assert_frame_equal(table.marks, marks, check_dtype=False)  # the paper's bold and underline, every column
    assert table.min_retention("VLM2VLA") == pytest.approx(63.9 / 75.0)  # OCRBench: 'over 85%'
    assert table.min_retention("VLM2VLA") > 0.85 and table.retention.loc["VLM2VLA"].idxmin() == "OCRBench"
    md = table.to_markdown()
    assert "| VLM2VLA | 42.7 | **48.0** | <u>1391.7</u> |" in md
    assert "\\textbf{46.0}" in table.to_latex() and "\\underline{45.9}" in table.to_latex()
    with pytest.raises(KeyError, match="base model"):
        vqa.retention_table(scores, base="GPT-9")


class _Req:
    def __init__(self, *args):
        self.args = args


def test_plugin_loglikelihood_and_multi_round(micro, bench):
    import torch

    from vlm2vla_lab.evaluation.lmms_plugin import VLM2VLALab
    from vlm2vla_lab.models.loader import chat_prompt, encode, generate

    model, processor = micro
    lm = VLM2VLALab(model=model, processor=processor)
    doc = bench[1]
    lm.task_dict = {"t": {"test": {0: doc}}}
    visual = lambda d: [d["image"].convert("RGB")]
    # an independent computation: the model's next-token distribution after the formatted prompt
    enc = encode(processor, [chat_prompt(processor, doc["question"], 1)], [[doc["image"].convert("RGB")]])
    with torch.no_grad():
        logp = torch.log_softmax(model(**enc).logits[0, -1].float(), -1)
    top = int(logp.argmax())
    tok = processor.tokenizer
    # an unlikely token that survives decode -> encode on its own (so the continuation is that one token)
    other = next(
        i
        for i in torch.argsort(logp).tolist()
        if not tok.convert_ids_to_tokens(i).startswith(("<", "Ġ"))
        and tok(tok.decode([i]), add_special_tokens=False)["input_ids"] == [i]
    )
    (lp_top, top_greedy), (lp_other, other_greedy) = lm.loglikelihood(
        [
            _Req(doc["question"], tok.decode([top]), visual, 0, "t", "test"),
            _Req(doc["question"], tok.decode([other]), visual, 0, "t", "test"),
        ]
    )
    assert lp_top == pytest.approx(float(logp[top]), abs=1e-4) and top_greedy
    assert lp_other == pytest.approx(float(logp[other]), abs=1e-4) and not other_greedy
    greedy = generate(model, processor, [doc["question"]], [[doc["image"]]], max_new_tokens=3)[0]
    # multi-round: round 0 answers the question; doc_to_text asks a second one, then ends
    asked = []

    def doc_to_text(d, previous_output=None, round_idx=None, previous_round_info=None):
        asked.append((round_idx, list(previous_output)))
        if round_idx == 1:
            return [d["image"].convert("RGB")], "How many objects are on the counter?", False, previous_output, {"k": 1}
        return None, None, True, previous_output, previous_round_info

    out = lm.generate_until_multi_round(
        [_Req(doc["question"], {"max_new_tokens": 3}, visual, doc_to_text, 0, "t", "test")]
    )
    assert len(out[0]) == 2 and out[0][0] == greedy
    assert [r for r, _ in asked] == [1, 2] and len(asked[1][1]) == 2


def test_the_minibench_group_runs_in_lmms_eval(micro, tmp_path):
    from lmms_eval.evaluator import simple_evaluate
    from lmms_eval.tasks import TaskManager

    from vlm2vla_lab.evaluation.lmms_plugin import VLM2VLALab

    model, processor = micro
    out = simple_evaluate(
        model=VLM2VLALab(model=model, processor=processor),
        tasks=["minibench"],
        limit=1,
        task_manager=TaskManager(include_path=str(vqa.lmms_task_dir(tmp_path))),
        bootstrap_iters=0,
        verbosity="WARNING",
    )
    held = set(vqa.load_benchmark()["category"])
    assert {f"minibench_{c}" for c in CATEGORIES if c in held} <= set(out["results"])
    assert not any(k.startswith("minibench_pointing") for k in out["results"])  # not in the shipped file


def test_minibench_report_and_the_eval_vqa_command(tmp_path):
    import subprocess
    import sys

    from vlm2vla_lab.pretraining.minibench import minibench_report

    table = minibench_report("micro-untrained", limit=14, n_train_scenes=20, progress=False)
    assert list(table.columns) == ["model", "blank_image", "untrained", "majority", "n"]
    assert (
        table.loc["overall", "n"] == 14 and table[["model", "blank_image", "untrained", "majority"]].max().max() <= 1.0
    )
    assert (table["model"] == table["untrained"]).all()  # the untrained model is its own untrained baseline
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlm2vla_lab.cli",
            "eval-vqa",
            "micro-untrained",
            "--limit",
            "7",
            "--out",
            str(tmp_path / "r.csv"),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "| overall" in out.stdout and (tmp_path / "r.csv").exists()


def test_policy_retention_scores_the_deployed_policy_beside_its_base(bench, tmp_path, capsys):
    from vlm2vla_lab.cli import main
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.training.recipes import shipped_policies
    from vlm2vla_lab.training.runs import load_run

    run = shipped_policies()["vlm2vla"]
    small = bench.select(range(0, len(bench), 48))  # every category, 30 items
    table, long = vqa.policy_retention({"vlm2vla": run}, benchmark=small)
    assert list(table.scores.index) == ["base", "vlm2vla"]
    model, processor, _ = load_run(run)
    direct = vqa.evaluate_vqa(model, processor, small, progress=False)
    assert table.scores.loc["vlm2vla", "overall"] == pytest.approx(100 * direct["overall"]["accuracy"])
    base = vqa.evaluate_vqa(*load("micro"), small, progress=False)
    assert table.retention.loc["vlm2vla", "overall"] == pytest.approx(
        direct["overall"]["accuracy"] / base["overall"]["accuracy"]
    )
    assert set(long.category) == {*direct["categories"], "overall"} and set(long.model) == {"base", "vlm2vla"}
    assert main(["retention", "no-such-policy"]) == 2
    assert "neither a policy name" in capsys.readouterr().err


def test_policy_retention_reuses_given_base_scores_and_merged_adapters_answer_alike(bench, monkeypatch):
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.training.recipes import shipped_policies

    run = shipped_policies()["vlm2vla"]
    small = bench.select(range(0, len(bench), 48))
    from vlm2vla_lab.training import runs

    base_long = vqa.minibench_scores({"micro base": load("micro")}, small)
    plain, long_plain = vqa.policy_retention({"vlm2vla": run}, benchmark=small)
    merged, real = [], runs.load_run

    def spy(run, merge=False):
        model, processor, codec = real(run, merge=merge)
        merged.append(not hasattr(model, "peft_config"))  # merge_and_unload returns the plain model
        return model, processor, codec

    monkeypatch.setattr(runs, "load_run", spy)
    reused, long_reused = vqa.policy_retention({"vlm2vla": run}, benchmark=small, base_scores=base_long, merge=True)
    assert merged == [True]  # one policy loaded, its adapter folded in
    assert list(reused.scores.index) == ["base", "vlm2vla"] and set(long_reused.model) == {"base", "vlm2vla"}
    pd.testing.assert_frame_equal(plain.scores, reused.scores)  # merging the adapter changes no answer here
    with pytest.raises(ValueError, match="one model's rows"):
        vqa.policy_retention({"vlm2vla": run}, benchmark=small, base_scores=long_plain)


def test_continuation_items_cut_a_window_of_a_text_into_question_and_answer():
    import types

    texts = ["one two three four five six seven eight nine ten eleven twelve", "alpha beta gamma", "solo"]
    scenes = [types.SimpleNamespace(image=np.zeros((2, 2, 3), np.uint8), seed=s) for s in (10, 11)]
    items = world.continuation_items(texts, 60, scenes, seed=3, min_words=2, max_words=5)
    assert items == world.continuation_items(
        texts, 60, scenes, seed=3, min_words=2, max_words=5
    )  # same seed, same items
    assert items != world.continuation_items(texts, 60, scenes, seed=4, min_words=2, max_words=5)
    for k, it in enumerate(items):
        assert it["question"].startswith("Continue the text: ") and it["answer"]
        assert (it["category"], it["family"], it["scene_seed"]) == ("web", "continue", 10 + k % 2)
        window = it["question"][len("Continue the text: ") :] + " " + it["answer"]
        source = next(t for t in texts if window in t or t == "solo")
        assert len(window.split()) <= 5 or source == "solo"
        if source != "solo":
            assert f" {window} " in f" {source} "  # whole words, in the text's order
    assert {it["answer"] for it in items if it["question"] == "Continue the text: solo"} <= {
        "solo"
    }  # a one-word text repeats itself
    with pytest.raises(ValueError, match="at least one scene"):
        world.continuation_items(texts, 1, [])
    with pytest.raises(ValueError, match="min_words"):
        world.continuation_items(texts, 1, scenes, min_words=6, max_words=5)
    assert world.continuation_items([], 0, scenes) == []


def test_pretraining_takes_extra_items_into_its_corpus(tmp_path):
    """``pretrain(extra_items=)``: the items join the corpus, so a continued run trains on them."""
    from vlm2vla_lab.pretraining.pretrain import PRESETS, pretrain, read_metrics

    cfg = dataclasses.replace(
        PRESETS["quick"], out_root=str(tmp_path), steps=6, eval_every=100, log_every=3, n_scenes=4
    )
    scenes = world.render_scenes(range(4), 64)
    extra = world.continuation_items(
        ["the cat sat on the mat and looked at the dog for a long time"], 400, scenes, seed=0
    )
    plain_run = pretrain(dataclasses.replace(cfg, name="plain"), seed=0, progress=False)
    more_run = pretrain(dataclasses.replace(cfg, name="more"), seed=0, progress=False, extra_items=extra)
    assert read_metrics(plain_run)[0].loss.tolist() != read_metrics(more_run)[0].loss.tolist()
    # the extra items are most of this small corpus: the run that read them fits their answers better
    import torch

    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.pretraining.pretrain import QADataset

    def loss_on_extra(run):
        model, processor = load(str(run / "final"))
        data = QADataset(extra[:16], processor)
        with torch.no_grad():
            return float(model(**data.batch(list(range(16)))).loss)

    assert loss_on_extra(more_run) < loss_on_extra(plain_run) - 0.1
