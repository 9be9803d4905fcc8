"""The hierarchical policy: grammars, constrained decoding, retries, prefix caching, verifiers, determinism."""

import json

import numpy as np
import pytest
from tiny import TINY

from vlm2vla_lab.core.actions import TokenActionCodec, format_actions, parse_actions
from vlm2vla_lab.models.loader import load
from vlm2vla_lab.models.micro import build_micro
from vlm2vla_lab.policy.constrained import ActionChunkGrammar, SubtaskListGrammar, sample_sentence, token_texts
from vlm2vla_lab.policy.generation import GREEDY, PAPER_SAMPLING, PolicyOutputError, parse_subtasks
from vlm2vla_lab.policy.policies import ExpertPolicy, HierarchicalPolicy, RandomPolicy, ReactivePolicy, expand_chunk
from vlm2vla_lab.policy.verifiers import (
    LLMVerifier,
    ModelVerifier,
    OracleVerifier,
    VerifierParseError,
    parse_verifier_json,
    subtask_targets,
)
from vlm2vla_lab.sim.env import KitchenEnv


@pytest.fixture(scope="module")
def tiny():
    """A randomly initialised micro VLM: its unconstrained output is garbage."""
    _, processor = load("micro-untrained")
    return build_micro(processor.tokenizer, TINY, seed=0)


@pytest.fixture(scope="module")
def codec(tiny):
    tok = tiny[1].tokenizer
    names = [f"<unused{i}>" for i in range(10)]
    return TokenActionCodec.from_least_likely(names, [tok.convert_tokens_to_ids(n) for n in names])


def _env(task="pick_up_carrot", seed=0, max_steps=12):
    env = KitchenEnv(task, image_size=64, max_steps=max_steps)
    obs, info = env.reset(seed=seed, options={"trial": seed})
    return env, obs, info


# --- grammars ------------------------------------------------------------------------------------


def test_action_grammar_accepts_the_format_and_only_parseable_text():
    g = ActionChunkGrammar(max_rows=8)
    rng = np.random.default_rng(0)
    for _ in range(50):
        n = rng.integers(1, 9)
        chunk = np.c_[rng.uniform(-0.05, 0.05, (n, 3)), rng.integers(0, 2, n)]
        assert g.matches(format_actions(chunk))
    for bad in (
        "[[0.1, 0.2]]",
        "[0.1, 0.2, 0.3, 1.0]",
        "[[0.1, 0.2, 0.3, 1.0]",
        "[[0.1,0.2,0.3,1.0]]",
        "[[0.1, 0.2, 0.3, 2.0]]",
        "[[0.0, 0.0, 0.0, 0.5]]",
        "[[0.12, 0.0, 0.0, 1.0]]",
        "[[1.0, 0.0, 0.0, 1.0]]",
        "hello",
    ):
        assert not g.matches(bad), bad
    assert g.is_prefix("[[-0.0") and not g.is_prefix("[[--")
    for _ in range(200):  # every complete sentence parses, and none is longer than max_length
        s = sample_sentence(g, rng, "0123456789.-[], ")
        assert len(s) <= g.max_length
        rows = parse_actions(s)
        assert 1 <= len(rows) <= 8 and all(r[3] in (0.0, 1.0) and max(map(abs, r[:3])) < 0.1 for r in rows)


def test_subtask_grammar_accepts_only_well_formed_step_lists():
    """The default grammar allows the rule annotator's step names only: fragments (the 'ld' that free
    decoding once produced), the bare instruction and unknown verbs cannot be decoded; every sentence
    it can produce parses and names steps the annotator knows."""
    from vlm2vla_lab.data.annotators import parse_step_name
    from vlm2vla_lab.policy.constrained import step_names

    g = SubtaskListGrammar()
    good = ["Move Above the Carrot", "Move Down to the Carrot", "Grasp the Carrot", "Lift the Carrot"]
    assert g.matches(repr(good)) and g.well_formed(good)
    assert g.matches(
        repr(["Move the Eggplant to the Pan", "Lower the Eggplant into the Pan", "Release the Eggplant", "Retract"])
    )
    for bad in (
        ["ld"],
        ["Move Above the Carrot", "ld"],
        ["recoger la zanahoria"],
        ["pick up the carrot"],
        ["Move Above the"],
        ["Move Above the Zanahoria"],
        ["Grasp the carrot"],
        ["Lift the Carrot "],
        ["Ld the Carrot"],
    ):
        assert not g.matches(repr(bad)) and not g.well_formed(bad), bad
    assert g.is_prefix("['Move Ab") and not g.is_prefix("['ld")
    assert len(step_names()) == 137 and "Lower the Green Pepper onto the Yellow Plate" in step_names()
    rng = np.random.default_rng(2)
    alphabet = "".join(sorted(set("".join(step_names())) | set("'[], ")))
    for _ in range(30):
        s = sample_sentence(g, rng, alphabet)
        names = parse_subtasks(s)
        assert len(s) <= g.max_length and 1 <= len(names) <= g.max_items and set(names) <= set(step_names())
        for name in names:
            parse_step_name(name, "put the carrot on the yellow plate")  # raises for a name it does not know
    with pytest.raises(ValueError, match="step names"):
        SubtaskListGrammar(names=["Grasp the 'Carrot'"])


def test_subtask_grammar_with_free_names_accepts_lists_that_parse():
    g = SubtaskListGrammar(max_items=6, max_chars=30, names=None)
    names = ["Move to the Carrot", "Grasp the Carrot", "Lift the Carrot"]
    assert g.matches(repr(names)) and parse_subtasks(repr(names)) == names
    assert not g.matches("['']") and not g.matches("[Move]") and not g.matches('["Move"]')
    rng = np.random.default_rng(1)
    for _ in range(100):
        s = sample_sentence(g, rng, "ab C'[], ")
        assert len(s) <= g.max_length
        assert len(parse_subtasks(s)) <= 6


def test_parse_subtasks_errors_are_specific():
    with pytest.raises(PolicyOutputError, match="must start with"):
        parse_subtasks("Move to the carrot")
    with pytest.raises(PolicyOutputError, match="not a Python list"):
        parse_subtasks("['Move to the carrot'")
    with pytest.raises(PolicyOutputError, match="non-empty string"):
        parse_subtasks("['Move', 3]")


def test_token_texts_read_codec_tokens_as_digits(tiny, codec):
    tok = tiny[1].tokenizer
    texts = token_texts(tok, codec)
    assert [texts[i] for i in codec.token_ids] == list("0123456789")
    plain = token_texts(tok)
    ids = tok.encode("[[0.012, -0.5]]", add_special_tokens=False)
    assert "".join(plain[i] for i in ids) == "[[0.012, -0.5]]"


# --- generation ------------------------------------------------------------------------------------


def test_constrained_decoding_never_fails_to_parse(tiny, codec):
    model, processor = tiny
    env, obs, _ = _env()
    for rep, c in (("language", None), ("tokens", codec)):
        pol = HierarchicalPolicy(
            model, processor, representation=rep, codec=c, sampling=PAPER_SAMPLING, constrained=True
        )
        for seed in range(6):
            cyc = pol.cycle(obs["image"], "Move to the Carrot", seed)
            assert cyc.retries == 0 and not cyc.fallback, cyc.error
            assert all(len(r) == 4 for r in cyc.actions)
        subtasks, retries, raw = pol.predict_subtasks(obs["image"], "pick up the carrot", seed=3)
        assert retries == 0 and parse_subtasks(raw) == subtasks
    env.close()


def test_grammar_masks_are_kept_between_generations(tiny):
    model, processor = tiny
    env, obs, _ = _env()
    pol = HierarchicalPolicy(model, processor, sampling=PAPER_SAMPLING, constrained=True, max_new_tokens={"motion": 4})
    pol.cycle(obs["image"], "Move to the Carrot", 0)
    (proc,) = pol.generate._grammars.values()
    seen = len(proc._masks)
    assert seen > 0
    cyc = pol.cycle(obs["image"], "Move to the Carrot", 1)  # a second generation reuses the processor after reset()
    assert pol.generate._grammars[("actions", None)] is proc and len(proc._masks) >= seen and not cyc.fallback
    env.close()


def test_garbage_output_is_retried_counted_and_falls_back_to_a_zero_action(tiny):
    model, processor = tiny
    env, obs, info = _env(max_steps=6)
    pol = HierarchicalPolicy(
        model,
        processor,
        sampling=PAPER_SAMPLING,
        max_retries=2,
        verifier=OracleVerifier(),
        max_attempts=50,
        max_new_tokens={"actions": 24, "motion": 8, "subtasks": 24},
    )
    cyc = pol.cycle(obs["image"], "Move to the Carrot", seed=0, gripper=1.0)
    assert cyc.retries == 2 and cyc.fallback and cyc.actions == [[0.0, 0.0, 0.0, 1.0]] and cyc.error
    log = pol.run_episode(env, obs, info, seed=0)  # the oracle says 'not done': it retries to the end of the budget
    assert log.subtasks == ["pick up the carrot"] and log.subtask_retries == 2
    assert (
        env.episode.steps == 6
        and len(log.cycles) == 6
        and all(c.fallback and c.retries == 2 and c.oracle is False for c in log.cycles)
    )
    env.close()


def test_the_oracle_verdict_is_kept_only_when_asked_or_when_the_verifier_is_the_oracle(tiny):
    """``Cycle.oracle``: the verdict itself under the oracle verifier; beside a model verifier (or
    none) only with ``shadow_oracle=True``, and then the one ``OracleVerifier`` gives."""
    model, processor = tiny
    kw = dict(sampling=GREEDY, max_new_tokens={"actions": 24, "motion": 8, "subtasks": 24})

    def cycles(**more):
        env, obs, info = _env(max_steps=6)
        log = HierarchicalPolicy(model, processor, **kw, **more).run_episode(env, obs, info, seed=0)
        env.close()
        return log.cycles

    assert all(c.oracle is None for c in cycles())  # open loop, no shadow: nothing read from the simulator
    shadow = cycles(shadow_oracle=True)
    judged = cycles(verifier=OracleVerifier())
    assert [c.oracle for c in shadow] == [False] * len(shadow)  # the expert's goal is never reached here
    assert [c.oracle for c in judged] == [c.verified for c in judged] and all(c.verified is False for c in judged)
    assert all(c.verified is None for c in shadow)  # no verifier: advanced after every chunk, unjudged


def test_prefix_cache_reuse_gives_the_same_greedy_output(tiny):
    model, processor = tiny
    env, obs, _ = _env()
    a = HierarchicalPolicy(
        model, processor, sampling=GREEDY, reuse_prefix=True, max_new_tokens={"actions": 16, "motion": 16}
    )
    b = HierarchicalPolicy(
        model, processor, sampling=GREEDY, reuse_prefix=False, max_new_tokens={"actions": 16, "motion": 16}
    )
    n, _, ids = a.generate.shared_prefix([obs["image"]])
    assert (
        n > 16 and ids.count(processor.tokenizer.convert_tokens_to_ids("<image_soft_token>")) == 16
    )  # the header and all image tokens
    ca, cb = a.cycle(obs["image"], "Grasp the Carrot", 0), b.cycle(obs["image"], "Grasp the Carrot", 0)
    assert ca.plan == cb.plan and ca.plan
    env.close()


def test_an_episode_is_deterministic_under_its_seed(tiny):
    model, processor = tiny
    rows = []
    for _ in range(2):
        env, obs, info = _env(max_steps=10)
        pol = HierarchicalPolicy(
            model,
            processor,
            sampling=PAPER_SAMPLING,
            constrained=True,
            verifier=OracleVerifier(),
            max_new_tokens={"motion": 12},
        )
        log = pol.run_episode(env, obs, info, seed=5)
        rows.append((log.plan_text, [(c.plan, c.actions, c.verified) for c in log.cycles], env._ee().round(6).tolist()))
        env.close()
    assert rows[0] == rows[1]
    env, obs, info = _env(max_steps=10)
    other = HierarchicalPolicy(
        model, processor, sampling=PAPER_SAMPLING, constrained=True, max_new_tokens={"motion": 12}
    ).run_episode(env, obs, info, seed=6)
    assert other.plan_text != rows[0][0] or [c.actions for c in other.cycles] != [c[1] for c in rows[0][1]]


def test_reactive_policy_runs_until_the_budget(tiny):
    model, processor = tiny
    env, obs, info = _env(max_steps=5)
    log = ReactivePolicy(model, processor, constrained=True, sampling=PAPER_SAMPLING).run_episode(
        env, obs, info, seed=0, record=True
    )
    assert env.episode.steps == 5 and log.plan_text is None and len(log.frames) == 6 and len(log.overlays) == 6
    env.close()


def test_expand_chunk_splits_merged_actions_into_env_steps():
    steps = expand_chunk([[0.05, 0.0, -0.01, 1.0], [0.0, 0.0, 0.0, 0.0]])
    assert (
        len(steps) == 3
        and np.allclose(np.sum(steps[:2], 0)[:3], [0.05, 0.0, -0.01])
        and steps[-1] == [0.0, 0.0, 0.0, 0.0]
    )


# --- verifiers ------------------------------------------------------------------------------------


def test_subtask_targets():
    assert subtask_targets("Move the Carrot to the Yellow Plate") == ("carrot", "yellow plate")
    assert subtask_targets("Grasp the Green Pepper") == ("green pepper", None)
    assert subtask_targets("Retract") == (None, None)


def test_oracle_verifier_follows_the_expert():
    env, obs, info = _env("carrot_on_plate", seed=0, max_steps=200)
    ov = OracleVerifier()
    assert not ov("Grasp the Carrot", None, obs, obs, info) and not ov("Move Down to the Carrot", None, obs, obs, info)
    assert ov("Release the Carrot", None, obs, obs, info) and ov("Retract", None, obs, obs, info)
    assert (
        ov("Grasp the Banana", None, obs, obs, info) is None and ov("Open the door", None, obs, obs, info) is None
    )  # not judgeable
    log = ExpertPolicy().run_episode(env, obs, info, seed=0)
    assert "Grasp the Carrot" in log.subtasks and env.episode.placed_in.get("carrot") == "yellow plate"
    o2, info2 = env._observe()
    assert ov("Release the Carrot", None, obs, o2, info2) and not ov("Grasp the Carrot", None, obs, o2, info2)
    env.close()
    env, obs, info = _env("pick_up_carrot", seed=0, max_steps=200)  # 'below': the expert lifts it
    ExpertPolicy().run_episode(env, obs, info, seed=0)
    o2, info2 = env._observe()
    assert ov("Grasp the Carrot", None, obs, o2, info2) and ov("Lift the Carrot", None, obs, o2, info2)
    env.close()


def test_verifier_json_parsing():
    ok = parse_verifier_json('```json\n{"success": true, "confidence": "High", "reasoning": "held"}\n```')
    assert ok == {"success": True, "confidence": "High", "reasoning": "held"}
    for text, msg in (
        ("no json here", "no JSON object"),
        ('{"success": tru}', "invalid"),
        ('{"confidence": "Low"}', "no 'success'"),
        ('{"success": "yes"}', "true or false"),
    ):
        with pytest.raises(VerifierParseError, match=msg):
            parse_verifier_json(text)


def test_llm_verifier_uses_the_paper_prompt_and_its_errors_are_counted(tiny):
    seen = []

    def backend(prompt, images):
        seen.append((prompt, len(images)))
        return '{"success": false, "confidence": "High", "reasoning": "misaligned"}'

    v = LLMVerifier(backend)
    env, obs, info = _env()
    assert v("Move to the Carrot", "Grasp the Carrot", obs, obs, info) is False
    assert "precision-oriented robot inspector" in seen[0][0] and "Grasp the Carrot" in seen[0][0] and seen[0][1] == 2
    model, processor = tiny
    pol = HierarchicalPolicy(
        model,
        processor,
        constrained=True,
        verifier=LLMVerifier(lambda p, i: "I think so"),
        max_attempts=2,
        max_new_tokens={"motion": 8},
    )
    env2, obs2, info2 = _env(max_steps=8)
    log = pol.run_episode(env2, obs2, info2, seed=0)
    assert log.cycles and all(c.verified is None and c.error.startswith("verifier:") for c in log.cycles)
    env.close(), env2.close()


def test_model_verifier_rejects_non_answers(tiny):
    model, processor = tiny
    env, obs, info = _env()
    with pytest.raises(VerifierParseError, match="yes' or 'no"):
        ModelVerifier(model, processor)("Grasp the Carrot", None, obs, obs, info)
    env.close()


def test_random_policy_is_seeded():
    a, b = [], []
    for out in (a, b):
        env, obs, info = _env(max_steps=15)
        RandomPolicy().run_episode(env, obs, info, seed=3)
        out.append(env._ee().tolist())
        env.close()
    assert a == b


def test_a_model_policy_fingerprint_follows_its_weights_and_settings(tiny, tmp_path):
    import copy

    import torch

    from vlm2vla_lab.evaluation.closed_loop import policy_fingerprint, run_suite

    model, processor = tiny
    first = HierarchicalPolicy(model, processor, constrained=True, verifier=OracleVerifier(), name="p")
    assert (
        policy_fingerprint(first)
        == first.fingerprint
        == HierarchicalPolicy(model, processor, constrained=True, verifier=OracleVerifier(), name="p").fingerprint
    )
    assert (
        HierarchicalPolicy(model, processor, constrained=False, verifier=OracleVerifier(), name="p").fingerprint
        != first.fingerprint
    )
    assert (
        HierarchicalPolicy(
            model, processor, constrained=True, verifier=ModelVerifier(model, processor), name="p"
        ).fingerprint
        != first.fingerprint
    )
    other = copy.deepcopy(model)
    with torch.no_grad():
        next(other.parameters()).add_(1e-3)  # another model: the same settings, other weights
    changed = HierarchicalPolicy(other, processor, constrained=True, verifier=OracleVerifier(), name="p")
    assert changed.fingerprint != first.fingerprint

    out = tmp_path / "rows.jsonl"
    rows = run_suite({"p": first}, ["pick_up_carrot"], trials=1, out=out, image_size=16, max_steps=3, progress=False)
    assert list(rows.fingerprint) == [first.fingerprint]
    run_suite({"p": changed}, ["pick_up_carrot"], trials=1, out=out, image_size=16, max_steps=3, progress=False)
    cached = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["fingerprint"] for r in cached] == [
        changed.fingerprint
    ]  # run again for the other model, the stale row dropped


# --- lockstep (batched) evaluation -----------------------------------------------------------------


def _comparable(df):
    keep = ["task", "seed", "trial", "success", "score", "steps", "cycles", "retries", "fallbacks", "subtask_retries"]
    rows = df[keep].to_dict("records")
    for r, plan, subtasks, log in zip(rows, df["plan_text"], df["subtasks"], df["cycle_log"]):
        r.update(plan=plan, subtasks=list(subtasks), plans=[c["plan"] for c in log], oracle=[c["oracle"] for c in log])
    return rows


@pytest.mark.parametrize("kind", ["hierarchical", "reactive", "tokens"])
def test_lockstep_episodes_under_greedy_decoding_are_the_one_at_a_time_episodes(tiny, codec, kind):
    from vlm2vla_lab.evaluation.closed_loop import run_suite

    model, processor = tiny
    if kind == "reactive":
        pol = ReactivePolicy(model, processor, sampling=GREEDY, constrained=True)
    else:
        pol = HierarchicalPolicy(
            model,
            processor,
            sampling=GREEDY,
            verifier=OracleVerifier(),
            constrained=True,
            max_new_tokens={"motion": 12},
            representation="tokens" if kind == "tokens" else "language",
            codec=codec if kind == "tokens" else None,
        )
    tasks = ["pick_up_carrot", "pick_up_carrot_multilingual", "item_above_picture"]
    one = run_suite({"p": pol}, tasks, trials=1, seed=3, max_steps=10, progress=False)
    batched = run_suite({"p": pol}, tasks, trials=1, seed=3, max_steps=10, progress=False, batch_size=4)
    assert len(one) == len(batched) == 5
    assert _comparable(one) == _comparable(batched)
    assert one["cycles"].sum() >= 5


def test_lockstep_sampled_episodes_are_complete_and_seeded(tiny):
    from vlm2vla_lab.evaluation.closed_loop import run_suite

    model, processor = tiny
    pol = HierarchicalPolicy(
        model,
        processor,
        sampling=PAPER_SAMPLING,
        verifier=OracleVerifier(),
        constrained=True,
        max_new_tokens={"motion": 12},
    )
    a = run_suite(
        {"p": pol},
        ["pick_up_carrot", "item_above_picture"],
        trials=2,
        seed=0,
        max_steps=8,
        progress=False,
        batch_size=4,
    )
    b = run_suite(
        {"p": pol},
        ["pick_up_carrot", "item_above_picture"],
        trials=2,
        seed=0,
        max_steps=8,
        progress=False,
        batch_size=4,
    )
    assert _comparable(a) == _comparable(b)  # the same seeds, the same batches: the same episodes
    assert a["steps"].between(1, 8).all() and (a["fallbacks"] == 0).all() and a["cycles"].min() >= 1
    assert all(parse_subtasks(p) for p in a["plan_text"])


def test_lockstep_runs_policies_that_do_not_generate_and_refuses_workers(tiny):
    from vlm2vla_lab.evaluation.closed_loop import run_suite
    from vlm2vla_lab.policy.generation import GenRequest

    one = run_suite(
        {"expert": ExpertPolicy(), "random": RandomPolicy()}, ["pick_up_carrot"], trials=3, seed=0, progress=False
    )
    batched = run_suite(
        {"expert": ExpertPolicy(), "random": RandomPolicy()},
        ["pick_up_carrot"],
        trials=3,
        seed=0,
        progress=False,
        batch_size=3,
    )
    assert list(one["success"]) == list(batched["success"]) == [True] * 3 + [False] * 3
    assert list(one["steps"]) == list(batched["steps"])
    with pytest.raises(ValueError, match="workers=1"):
        run_suite({"expert": ExpertPolicy()}, ["pick_up_carrot"], trials=1, progress=False, batch_size=2, workers=2)
    model, processor = tiny
    gen = HierarchicalPolicy(model, processor).generate
    img = np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="one kind"):
        gen.batch([GenRequest("a", (img,), 0.0, 1.0, 1, 4), GenRequest("b", (img,), 0.5, 1.0, 1, 4)])
    assert gen.batch([]) == []


def test_batched_generation_of_a_smolvlm_is_its_one_at_a_time_generation(tiny_smolvlm_dir):
    """The real checkpoints' path: a tiny random SmolVLM (Idefics3), whose tokenizer pads on the right
    by default, generates greedily in one left-padded batch what it generates one prompt at a time."""
    from vlm2vla_lab.models.loader import load, tokenizer_of
    from vlm2vla_lab.policy.generation import Generator, GenRequest

    model, processor = load(str(tiny_smolvlm_dir))
    tokenizer_of(processor).padding_side = "right"
    gen = Generator(model, processor)
    rng = np.random.default_rng(0)
    reqs = [
        GenRequest(text, (rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),), 0.0, 1.0, k, 6)
        for k, text in enumerate(["what colour is the carrot", "hello", "what is the world hello colour carrot"])
    ]
    assert gen.batch(reqs) == [gen.request(r) for r in reqs]
    assert tokenizer_of(processor).padding_side == "right"  # restored


def test_lockstep_keeps_at_most_its_width_of_episodes_open_and_refills(tiny, monkeypatch):
    from vlm2vla_lab.evaluation import closed_loop

    model, processor = tiny
    pol = HierarchicalPolicy(
        model, processor, sampling=GREEDY, verifier=OracleVerifier(), constrained=True, max_new_tokens={"motion": 8}
    )
    opened, open_now, most = [], [0], [0]
    real = closed_loop._open_episode

    def counting(*a, **k):
        env, obs, info = real(*a, **k)
        open_now[0] += 1
        most[0] = max(most[0], open_now[0])
        close = env.close

        def closing():
            open_now[0] -= 1
            close()

        env.close = closing
        opened.append(a[2])
        return env, obs, info

    monkeypatch.setattr(closed_loop, "_open_episode", counting)
    jobs = [("pick_up_carrot", i, 40 + i) for i in range(5)]
    rows = list(closed_loop.run_lockstep(pol, jobs, max_steps=3 + 0, width=2))
    assert sorted(r["seed"] for r in rows) == [40, 41, 42, 43, 44] and most[0] == 2 and open_now[0] == 0
    assert opened == [40, 41, 42, 43, 44]


# --- LeRobot's shape: the plain loop against the coroutine --------------------------------------


def _log_fields(log):
    cycles = [
        (c.subtask, c.plan, c.actions, c.retries, c.fallback, c.steps, c.verified, c.oracle, c.error)
        for c in log.cycles
    ]
    frames = None if log.frames is None else [f.tobytes() for f in log.frames]
    return log.plan_text, log.subtasks, log.subtask_retries, cycles, frames, log.overlays


@pytest.mark.parametrize(
    "kind",
    ["hierarchical-oracle", "oracle-stages", "hierarchical-open-loop", "hierarchical-tokens", "reactive", "random"],
)
def test_the_plain_loop_is_the_coroutine_episode(tiny, codec, kind):
    """``closed_loop.rollout`` (reset, select_action, the harness's env.step, finish) gives the same
    record as the episode's generator driven alone (``run_episode``), sampled decoding included: the
    same subtasks, plans, chunks, verdicts, steps, frames and captions."""
    from vlm2vla_lab.evaluation import diagnose
    from vlm2vla_lab.evaluation.closed_loop import rollout

    model, processor = tiny
    kw = dict(sampling=PAPER_SAMPLING, constrained=True, max_new_tokens={"motion": 12})
    make = {
        "hierarchical-oracle": lambda: HierarchicalPolicy(model, processor, verifier=OracleVerifier(), **kw),
        "oracle-stages": lambda: diagnose.OracleStagesPolicy(
            model,
            processor,
            verifier=OracleVerifier(),
            subtask_oracle=diagnose.OracleSubtasks(),
            plan_oracle=diagnose.OraclePlanner(),
            **kw,
        ),
        "hierarchical-open-loop": lambda: HierarchicalPolicy(model, processor, max_attempts=2, **kw),
        "hierarchical-tokens": lambda: HierarchicalPolicy(
            model, processor, representation="tokens", codec=codec, verifier=OracleVerifier(), **kw
        ),
        "reactive": lambda: ReactivePolicy(model, processor, **kw),
        "random": lambda: RandomPolicy(),
    }[kind]
    for task, seed in (("pick_up_carrot", 3), ("item_above_picture", 4)):
        env, obs, info = _env(task, seed, max_steps=14)
        plain = rollout(make(), env, obs, info, seed=seed, record=True)
        env, obs, info = _env(task, seed, max_steps=14)
        alone = make().run_episode(env, obs, info, seed=seed, record=True)
        assert _log_fields(plain) == _log_fields(alone)
        assert len(plain.frames) == len(plain.overlays) > 1
        if kind != "random":
            assert sum(c.steps for c in plain.cycles) == len(plain.frames) - 1 and plain.cycles
