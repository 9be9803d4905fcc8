"""Log-probabilities of completions, least likely tokens and the Fig. 3 study, on tiny models."""

import numpy as np
import pandas as pd
import pytest
import torch
from tiny import TINY

from vlm2vla_lab.core.actions import TokenActionCodec
from vlm2vla_lab.models.loader import chat_prompt, load
from vlm2vla_lab.models.logprobs import (
    action_examples,
    atomic_in_actions,
    completion_logprobs,
    frequent_tokens_codec,
    last_ids_codec,
    least_likely_tokens,
    logprob_gap,
    score_representations,
    shared_prompt_logprobs,
    token_scores,
)
from vlm2vla_lab.models.micro import build_micro


@pytest.fixture(scope="module")
def tiny_vlm():
    _, processor = load("micro-untrained")
    model, processor = build_micro(processor.tokenizer, TINY, seed=0)
    with torch.no_grad():  # a non-zero projector, so that the image changes the scores
        model.model.multi_modal_projector.mm_input_projection_weight.normal_(0, 0.5)
    return model.eval(), processor


@pytest.fixture(scope="module")
def tiny_lm():
    """A text-only Llama (SmolLM2's architecture) on the micro tokenizer, with its chat template."""
    from transformers import LlamaConfig, LlamaForCausalLM

    _, processor = load("micro-untrained")
    tok = processor.tokenizer
    cfg = LlamaConfig(
        vocab_size=len(tok),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=512,
        pad_token_id=tok.pad_token_id,
    )
    torch.manual_seed(0)
    return LlamaForCausalLM(cfg).eval(), tok


def _reference(model, processor, prompt, completion, image=None):
    """One unbatched forward pass and a plain log_softmax."""
    tok = getattr(processor, "tokenizer", processor)
    text = chat_prompt(processor, prompt, 1 if image is not None else 0)
    if image is not None:
        enc = processor(text=[text], images=[[image]], return_tensors="pt", add_special_tokens=False)
        p = enc["input_ids"][0].tolist()
    else:
        p = tok(text, add_special_tokens=False)["input_ids"]
    c = tok(completion, add_special_tokens=False)["input_ids"]
    ids = torch.tensor([p + c])
    kw = {"input_ids": ids}
    if image is not None:
        kw.update(pixel_values=enc["pixel_values"], token_type_ids=(ids == model.config.image_token_id).long())
    with torch.no_grad():
        logp = torch.log_softmax(model(**kw).logits[0].double(), -1)
    return float(sum(logp[len(p) + j - 1, t] for j, t in enumerate(c))), len(c)


PROMPTS = ["Grasp the carrot.", "Move the pot left to the sink, slowly and carefully.", "Release."]
COMPLETIONS = ["[[-0.002, -0.004, -0.023, 1.0]]", "[[0.01, 0.0, 0.0, 0.0], [0.05, -0.031, 0.002, 1.0]]", "yes"]


def test_batched_logprobs_match_an_unbatched_log_softmax_vlm(tiny_vlm):
    model, processor = tiny_vlm
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for _ in PROMPTS]
    got = completion_logprobs(model, processor, PROMPTS, COMPLETIONS, [[im] for im in images], batch_size=3)
    for g, p, c, im in zip(got, PROMPTS, COMPLETIONS, images):
        ref, n = _reference(model, processor, p, c, im)
        assert g["n_tokens"] == n and abs(g["logprob_sum"] - ref) < 1e-4
        assert abs(g["logprob_per_token"] - ref / n) < 1e-4 and len(g["token_logprobs"]) == n
    one_by_one = completion_logprobs(model, processor, PROMPTS, COMPLETIONS, [[im] for im in images], batch_size=1)
    assert np.allclose([g["logprob_sum"] for g in got], [g["logprob_sum"] for g in one_by_one], atol=1e-4)
    blank = completion_logprobs(model, processor, PROMPTS[:1], COMPLETIONS[:1], [[np.zeros((64, 64, 3), np.uint8)]])
    assert abs(blank[0]["logprob_sum"] - got[0]["logprob_sum"]) > 1e-4  # the image is really seen


def test_batched_logprobs_match_an_unbatched_log_softmax_text_lm(tiny_lm):
    model, tok = tiny_lm
    got = completion_logprobs(model, tok, PROMPTS, COMPLETIONS, batch_size=2)
    for g, p, c in zip(got, PROMPTS, COMPLETIONS):
        ref, n = _reference(model, tok, p, c)
        assert g["n_tokens"] == n and abs(g["logprob_sum"] - ref) < 1e-4
    ids = tok(COMPLETIONS[0], add_special_tokens=False)["input_ids"]
    as_ids = completion_logprobs(model, tok, PROMPTS[:1], [ids])
    assert abs(as_ids[0]["logprob_sum"] - got[0]["logprob_sum"]) < 1e-6


OTHERS = ["[[0.5, 0.5, 0.5, 0.0], [0.1, 0.2, 0.3, 1.0], [0.0, 0.0, 0.0, 0.0]]", "no", "[[1.0, 1.0, 1.0, 1.0]]"]


@pytest.mark.parametrize("which", ["tiny_vlm", "tiny_lm"])
def test_shared_prompt_logprobs_equal_scoring_each_set_alone(which, request):
    """The prompt's cache, left padded and reused, gives completion_logprobs' scores in the caller's order."""
    model, processor = request.getfixturevalue(which)
    rng = np.random.default_rng(1)
    images = [[rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)] for _ in PROMPTS] if which == "tiny_vlm" else None
    sets = {"a": COMPLETIONS, "b": OTHERS}
    got = shared_prompt_logprobs(model, processor, PROMPTS, sets, images, batch_size=2)
    for name, comps in sets.items():
        want = completion_logprobs(model, processor, PROMPTS, comps, images, batch_size=1)
        for g, w in zip(got[name], want):
            assert g["n_tokens"] == w["n_tokens"]
            assert np.allclose(g["token_logprobs"], w["token_logprobs"], atol=1e-4)
    with pytest.raises(ValueError, match="3 prompts but 2 completions in 'b'"):
        shared_prompt_logprobs(model, processor, PROMPTS, {"a": COMPLETIONS, "b": OTHERS[:2]}, images)
    with pytest.raises(ValueError, match="empty one in 'b'"):
        shared_prompt_logprobs(model, processor, PROMPTS, {"a": COMPLETIONS, "b": ["", "x", "y"]}, images)


def test_logprobs_reject_mismatched_inputs(tiny_lm):
    model, tok = tiny_lm
    with pytest.raises(ValueError, match="2 prompts but 1 completions"):
        completion_logprobs(model, tok, PROMPTS[:2], COMPLETIONS[:1])
    with pytest.raises(ValueError, match="text-only"):
        completion_logprobs(model, tok, PROMPTS[:1], COMPLETIONS[:1], [[np.zeros((8, 8, 3), np.uint8)]])
    with pytest.raises(ValueError, match="at least one token"):
        completion_logprobs(model, tok, PROMPTS[:1], [""])


def test_least_likely_tokens_are_the_lowest_usable_and_make_a_codec(tiny_lm):
    model, tok = tiny_lm
    scores = token_scores(model, tok, ["pick up the carrot", "the bowl is left of the pot"])
    assert scores.shape == (len(tok),) and np.all(scores < 0)
    table, codec = least_likely_tokens(model, tok, scores=scores)
    ids = [i for _, i, _ in table]
    assert len(ids) == 10 == len(set(ids)) and [s for _, _, s in table] == sorted(s for _, _, s in table)
    assert not set(ids) & set(tok.all_special_ids)
    assert isinstance(codec, TokenActionCodec) and codec.token_ids == tuple(ids)
    text = "[[-0.002, -0.004, -0.023, 1.0], [0.975, 0.31, 0.68, 0.0]]"
    assert codec.decode(codec.encode(text)) == text and atomic_in_actions(tok, codec.tokens, codec.token_ids)
    # a made-up score vector: the lowest usable ids win, in order; specials and digits never do
    fake = np.zeros(len(tok))
    want = [i for i in range(len(tok)) if tok.convert_ids_to_tokens(i).startswith("<unused")][:10]
    digit = tok.convert_tokens_to_ids("7")
    fake[want] = -np.arange(10, 20)[::-1]
    fake[[tok.pad_token_id, tok.convert_tokens_to_ids("<end_of_turn>"), digit]] = -100
    table, _ = least_likely_tokens(model, tok, scores=fake)
    assert [i for _, i, _ in table] == want


def test_other_codecs_are_usable(tiny_lm):
    _, tok = tiny_lm
    freq = frequent_tokens_codec(tok, seed=0)
    assert freq.token_ids != frequent_tokens_codec(tok, seed=1).token_ids and atomic_in_actions(
        tok, freq.tokens, freq.token_ids
    )
    last = last_ids_codec(tok)
    assert (
        max(last.token_ids) < len(tok)
        and min(last.token_ids) > 0.75 * len(tok)
        and list(last.token_ids) == sorted(last.token_ids)
    )
    assert not atomic_in_actions(tok, ["carrot"] * 10, [-1] * 10)


def test_logprob_gap_and_its_bootstrap():
    rng = np.random.default_rng(0)
    lang = rng.normal(-1, 0.3, 50)
    df = pd.DataFrame(
        [
            {
                "model": "m",
                "representation": r,
                "example_id": i,
                "logprob_per_token": v - (0 if r == "language" else 2.0),
                "logprob_sum": 0.0,
                "n_tokens": 3,
            }
            for r in ("language", "least_likely")
            for i, v in enumerate(lang)
        ]
    )
    g = logprob_gap(df)
    assert g["n"] == 50 and abs(g["gap"] - 2.0) < 1e-9 and np.allclose(g["ci_gap"], [2.0, 2.0])
    assert g["ci_a"][0] < g["mean_a"] < g["ci_a"][1] and abs(g["mean_a"] - lang.mean()) < 1e-12
    # with noise in the gap: a paired interval about it, the same for the same seed
    noisy = df.assign(logprob_per_token=df["logprob_per_token"] + rng.normal(0, 0.5, len(df)))
    g = logprob_gap(noisy, n_boot=500, seed=3)
    assert g["ci_gap"][0] < g["gap"] < g["ci_gap"][1] and g["ci_gap"][1] - g["ci_gap"][0] < 1.0
    assert logprob_gap(noisy, n_boot=500, seed=3)["ci_gap"] == g["ci_gap"]
    with pytest.raises(ValueError, match="must both be present"):
        logprob_gap(df, b="last_ids")


def test_fig3_study_table(tiny_vlm, small_trajectories):
    model, processor = tiny_vlm
    examples = action_examples(small_trajectories[:2], limit=5)
    assert (
        len(examples) == 5 and examples[0]["completion"].startswith("[[") and "4-DoF robot arm" in examples[0]["prompt"]
    )
    codec = least_likely_tokens(model, processor.tokenizer, corpus=["pick up the carrot"])[1]
    df = score_representations(model, processor, examples, {"least_likely": codec}, "tiny")
    assert list(df.columns) == ["model", "representation", "example_id", "logprob_sum", "logprob_per_token", "n_tokens"]
    assert len(df) == 10 and set(df.representation) == {"language", "least_likely"}
    wide = df.pivot_table(index="example_id", columns="representation", values="n_tokens")
    assert (wide["language"] == wide["least_likely"]).all()  # one codec token per digit
    assert np.allclose(df.logprob_sum, df.logprob_per_token * df.n_tokens)


def test_the_committed_fig3_gaps_are_scipys_bootstrap_of_the_committed_logprobs():
    """``figures/data/fig3_gaps.csv`` is ``gap_table`` (scipy's paired percentile bootstrap, the
    teach preset's 2,000 resamples, seed 0) of the per-chunk log-probs it sits beside."""
    import ast
    from pathlib import Path

    from vlm2vla_lab.models.logprobs import gap_table
    from vlm2vla_lab.teaching.presets import notebook_settings

    data = Path(__file__).resolve().parents[1] / "figures" / "data"
    scores = pd.read_csv(data / "fig3_logprobs.csv")
    committed = pd.read_csv(data / "fig3_gaps.csv")
    again = gap_table(scores, n_boot=notebook_settings("01", "teach").n_boot, seed=0)
    assert len(again) == len(committed) == 12
    for (_, a), (_, c) in zip(again.iterrows(), committed.iterrows()):
        assert (a["model"], a["vs"], a["measure"], a["n"]) == (c["model"], c["vs"], c["measure"], c["n"])
        assert a["gap"] == pytest.approx(c["gap"], abs=1e-9)
        for col in ("language_ci", "other_ci", "gap_ci"):
            assert list(a[col]) == pytest.approx(ast.literal_eval(c[col]), abs=1e-9), col
