"""The exercises' self-checks against a student: answers written from the exercise text alone.

For every check: at least two correct answers written differently from the worked solution pass,
and at least three wrong ones (NaN among them where a number is asked for) fail, each with a message
that names the mistake and does not give the answer away.
"""

from __future__ import annotations

import math
import re
from collections import Counter

import numpy as np
import pandas as pd

from vlm2vla_lab.teaching import exercises

NAN = float("nan")


def passes(result):
    assert result, result


def fails(result, *words):
    assert not result, result
    for w in words:
        assert w.lower() in result.message.lower(), (w, result.message)
    return result


# --- 00: the baselines (train: a list of dicts; bench: a datasets.Dataset) ---------------------------


def majority_pandas(train, bench):
    top = pd.DataFrame(train).groupby("category")["answer"].agg(lambda s: s.value_counts().idxmax())
    df = bench.to_pandas()
    return (
        (df["answer"].str.strip().str.lower() == df["category"].map(top).str.strip().str.lower())
        .groupby(df["category"])
        .mean()
        .to_dict()
    )


def majority_loops(train, bench):
    counts = {}
    for item in train:
        counts.setdefault(item["category"], {}).setdefault(item["answer"], 0)
        counts[item["category"]][item["answer"]] += 1
    right, total = Counter(), Counter()
    for row in bench:
        guess = max(counts[row["category"]].items(), key=lambda kv: kv[1])[0]
        right[row["category"]] += exercises_exact(guess, row["answer"])
        total[row["category"]] += 1
    return {c: right[c] / total[c] for c in total}


def exercises_exact(a, b):
    from vlm2vla_lab.models.world import exact_match

    return exact_match(a, b)


def blind_pandas(train, bench):
    t = pd.DataFrame(train)
    by_q = t.groupby("question")["answer"].agg(lambda s: s.value_counts().idxmax())
    by_c = t.groupby("category")["answer"].agg(lambda s: s.value_counts().idxmax())
    df = bench.to_pandas()
    guess = df["question"].map(by_q).fillna(df["category"].map(by_c))
    hit = [exercises_exact(g, a) for g, a in zip(guess, df["answer"])]
    return pd.Series(hit, index=df["category"]).groupby(level=0).mean().to_dict()


def blind_loops(train, bench):
    by_q, by_c = {}, {}
    for it in train:
        by_q.setdefault(it["question"], Counter())[it["answer"]] += 1
        by_c.setdefault(it["category"], Counter())[it["answer"]] += 1
    hits = {}
    for q, a, c in zip(bench["question"], bench["answer"], bench["category"]):
        guess = (by_q.get(q) or by_c[c]).most_common(1)[0][0]
        hits.setdefault(c, []).append(exercises_exact(guess, a))
    return {c: float(np.mean(h)) for c, h in hits.items()}


def test_majority_baseline_accepts_correct_answers_and_rejects_wrong_ones():
    passes(exercises.check_majority_baseline(majority_pandas))
    passes(exercises.check_majority_baseline(majority_loops))
    fails(exercises.check_majority_baseline(lambda t, b: {c: NAN for c in set(b["category"])}), "NaN")
    fails(exercises.check_majority_baseline(blind_loops), "most common training answer")  # the blind one instead
    overall = lambda t, b: {
        c: float(np.mean([exercises_exact(majority_of(t), a) for a in b["answer"]])) for c in set(b["category"])
    }
    fails(exercises.check_majority_baseline(overall), "category")
    fails(exercises.check_majority_baseline(lambda t, b: [0.5, 0.5, 0.5]), "dict")


def majority_of(train):
    return Counter(it["answer"] for it in train).most_common(1)[0][0]


def test_blind_baseline_accepts_correct_answers_and_rejects_wrong_ones():
    passes(exercises.check_blind_baseline(blind_pandas))
    passes(exercises.check_blind_baseline(blind_loops))
    fails(exercises.check_blind_baseline(majority_loops), "exact question")
    no_fallback = lambda t, b: {
        c: float(
            np.mean(
                [
                    exercises_exact(
                        Counter(x["answer"] for x in t if x["question"] == q).most_common(1)[0][0]
                        if any(x["question"] == q for x in t)
                        else "",
                        a,
                    )
                    for q, a, cc in zip(b["question"], b["answer"], b["category"])
                    if cc == c
                ]
            )
        )
        for c in set(b["category"])
    }
    fails(exercises.check_blind_baseline(no_fallback), "falls back")
    fails(exercises.check_blind_baseline(lambda t, b: {c: NAN for c in set(b["category"])}), "NaN")


# --- 01 ---------------------------------------------------------------------------------------------


def test_mean_logprob_accepts_correct_answers_and_rejects_wrong_ones():
    import torch
    import torch.nn.functional as F

    passes(exercises.check_mean_logprob(lambda logits, t: -F.cross_entropy(logits, t).item()))
    passes(
        exercises.check_mean_logprob(
            lambda logits, t: float(
                np.mean(
                    [
                        float(logits[i, t[i]]) - float(np.log(np.exp(logits[i].double().numpy()).sum()))
                        for i in range(len(t))
                    ]
                )
            )
        )
    )
    fails(exercises.check_mean_logprob(lambda logits, t: NAN), "expected")
    fails(
        exercises.check_mean_logprob(
            lambda logits, t: float(torch.softmax(logits, -1)[torch.arange(len(t)), t].mean())
        ),
        "probability",
    )
    fails(
        exercises.check_mean_logprob(
            lambda logits, t: float(torch.log_softmax(logits, 0)[torch.arange(len(t)), t].mean())
        ),
        "log_softmax",
    )


def codec_leaving_out(rule):
    """Exercise 01.2 from its text, the skipping rules in order as a student would write them, with
    the rule named ``rule`` left out (or made too strict; "atomic": no check that the token stays one
    id inside a chunk); ``None``: every rule as the text states it."""
    from vlm2vla_lab.models.logprobs import atomic_in_actions

    def codec(tokenizer, order):
        special = set(tokenizer.all_special_ids)
        if rule != "added control tokens":
            for i, added in tokenizer.added_tokens_decoder.items():
                reserved = re.fullmatch(r"<\|?(unused|reserved)\w*\|?>", str(added))
                if added.special and (rule == "reserved dropped" or not reserved):
                    special.add(i)
        kept, kept_ids = [], []
        for i in map(int, order):
            t = tokenizer.decode([i])
            body = t if rule == "leading space dropped" else t.removeprefix(" ")
            if i in special or body == "" or (rule != "numbers" and body.isdigit()):
                continue
            if any(ch in body for ch in "[]-., \t\n") or (rule != "printable" and not t.isprintable()):
                continue
            if "\ufffd" in t or (rule != "overlap" and any(t in k or k in t for k in kept)):
                continue
            if rule != "atomic" and (
                tokenizer.encode(t, add_special_tokens=False) != [i]
                or not atomic_in_actions(tokenizer, kept + [t], kept_ids + [i])
            ):
                continue
            kept.append(t)
            kept_ids.append(i)
            if len(kept) == 10:
                break
        return kept, kept_ids

    return codec


codec_from_text = codec_leaving_out(None)


def test_token_codec_accepts_correct_answers_and_rejects_wrong_ones():
    from vlm2vla_lab.models.logprobs import pick_tokens

    passes(exercises.check_token_codec(codec_from_text))
    passes(exercises.check_token_codec(lambda tok, order: pick_tokens(tok, order, 10, len(tok))))
    first_ten = lambda tok, order: ([tok.decode([int(i)]) for i in order[:10]], [int(i) for i in order[:10]])
    fails(exercises.check_token_codec(first_ten))
    fails(exercises.check_token_codec(lambda tok, order: (["a"] * 10, [NAN] * 10)))

    fails(exercises.check_token_codec(codec_leaving_out("atomic")), "cannot stand for a digit", "splits or merges")


def test_token_codec_refuses_each_rule_left_out_and_names_it():
    for rule, words in {
        "added control tokens": ("control tokens beyond all_special_ids", "a control token"),
        "reserved dropped": ("you skipped id", "'<unused"),
        "leading space dropped": ("you skipped id", "(' "),
        "numbers": ("numbers", "a number"),
        "printable": ("printability", "not printable"),
        "overlap": ("overlap", "overlaps"),
    }.items():
        fails(exercises.check_token_codec(codec_leaving_out(rule)), *words)


# --- 02 ---------------------------------------------------------------------------------------------


def merge_by_hand(raw, cap):
    """App. A.2's rules from the exercise text, written with a running sum."""
    out, run, grip = [], None, None
    for a in raw:
        d, g = np.asarray(a[:3], float), a[3]
        if run is not None and (
            g != grip or np.any(np.sign(d) * np.sign(run) < 0) or np.any(np.abs(run + d) > cap + 1e-12)
        ):
            out.append([*run.tolist(), grip])
            run = None
        run = d.copy() if run is None else run + d
        grip = g
    if run is not None:
        out.append([*run.tolist(), grip])
    return out


def test_merge_chunk_and_merge_counts_accept_correct_answers_and_reject_wrong_ones():
    from vlm2vla_lab.core.actions import merge_chunk
    from vlm2vla_lab.core.paper_examples import PEPPER_RAW

    passes(exercises.check_merge_chunk(merge_by_hand))
    passes(
        exercises.check_merge_chunk(lambda raw, cap: [tuple(a) for a in merge_chunk(np.asarray(raw).tolist(), cap=cap)])
    )
    no_sign = lambda raw, cap: merge_by_hand([[abs(x) for x in a[:3]] + [a[3]] for a in raw], cap)
    fails(exercises.check_merge_chunk(no_sign), "expected")
    fails(exercises.check_merge_chunk(lambda raw, cap: merge_by_hand(raw, 10.0)), "expected")
    fails(exercises.check_merge_chunk(lambda raw, cap: [[NAN, NAN, NAN, 1.0]]), "expected")
    rounded = lambda raw, cap: [[*np.round(a[:3], 3).tolist(), a[3]] for a in merge_by_hand(raw, cap)]
    fails(exercises.check_merge_chunk(rounded), "rounded", "more than 3 decimals")  # the old exercise text
    no_gripper_rule = lambda raw, cap: merge_by_hand([[*a[:3], 1.0] for a in raw], cap)
    fails(exercises.check_merge_chunk(no_gripper_rule), "merged actions, got", "a rule to close one was missed")
    fails(exercises.check_merge_chunk(lambda raw, cap: [a for a in raw]), "too many")
    want = {cap: len(merge_chunk(PEPPER_RAW, cap=cap)) for cap in exercises.MERGE_CAPS}
    passes(exercises.check_merge_counts({0.02: np.int64(want[0.02]), 0.05: want[0.05], 0.1: want[0.10]}))
    passes(exercises.check_merge_counts({cap: len(merge_by_hand(PEPPER_RAW, cap)) for cap in (0.02, 0.05, 0.10)}))
    fails(exercises.check_merge_counts({0.02: NAN, 0.05: want[0.05], 0.10: want[0.10]}), "cap 0.02")
    fails(exercises.check_merge_counts({0.02: 10, 0.05: 10, 0.10: 10}), "running sum")
    fails(exercises.check_merge_counts({2: want[0.02], 5: want[0.05], 10: want[0.10]}), "keys")
    fails(exercises.check_merge_counts({0.02: "4", 0.05: want[0.05], 0.1: want[0.10]}), "not a number")


# --- 03 ---------------------------------------------------------------------------------------------


def test_grad_accumulation_and_lora_params_accept_correct_answers_and_reject_wrong_ones():
    from vlm2vla_lab.models.loader import load

    passes(exercises.check_grad_accumulation({n: 8 // n for n in (1, 2, 4, 8)}))
    passes(exercises.check_grad_accumulation({1: 8.0, 2: 4.0, 4: 2.0, 8: 1.0}))
    fails(exercises.check_grad_accumulation({1: 8, 2: 4, 4: 2, 8: NAN}), "8 GPU")
    fails(exercises.check_grad_accumulation({1: 1, 2: 2, 4: 4, 8: 8}), "not 8")
    fails(exercises.check_grad_accumulation({1: 8, 2: 4, 4: 2}), "keys")
    fails(exercises.check_grad_accumulation({1: "8", 2: "4", 4: "2", 8: "1"}), "not a number", "1 gpu")
    model, _ = load("micro")
    shapes = [
        (m.in_features, m.out_features)
        for n, m in model.named_modules()
        if ".language_model." in f".{n}." and n.endswith(("q_proj", "v_proj"))
    ]
    passes(exercises.check_lora_params(sum(8 * (i + o) for i, o in shapes)))
    passes(exercises.check_lora_params(int(8.0 * sum(i for i, _ in shapes) + 8.0 * sum(o for _, o in shapes))))
    fails(exercises.check_lora_params(sum(8 * i * o for i, o in shapes)), "r x d_in")
    fails(exercises.check_lora_params(sum(8 * (i + o) for i, o in shapes) // 2), "0.50x")
    fails(exercises.check_lora_params(NAN), "whole number")
    fails(exercises.check_lora_params(str(sum(8 * (i + o) for i, o in shapes))), "is str, not a number")
    fails(exercises.check_lora_params(True), "not a number")


# --- 04 ---------------------------------------------------------------------------------------------


def test_retention_accepts_correct_answers_and_rejects_wrong_ones():
    passes(exercises.check_retention(lambda scores, base: scores / scores.loc[base]))
    passes(exercises.check_retention(lambda scores, base: scores.apply(lambda col: col / col[base])))
    fails(
        exercises.check_retention(lambda scores, base: scores.div(scores.loc[base], axis=0)), "NaN", "axis"
    )  # the classic mistake
    fails(exercises.check_retention(lambda scores, base: scores.loc[base] / scores), "divide every row by the base row")
    fails(exercises.check_retention(lambda scores, base: scores - scores.loc[base]), "expected")

    def one_row_lost(scores, base):
        out = scores / scores.loc[base]
        out.loc["VLM2VLA"] = NAN
        return out

    fails(exercises.check_retention(one_row_lost), "VLM2VLA")
    fixed_base = lambda scores, base: scores / scores.loc["Gemma-3-12B-IT"]  # ignores its argument
    fails(exercises.check_retention(fixed_base), "against base 'Prismatic VLM'")
    table = exercises._paper_table()
    want = (table / table.loc["Gemma-3-12B-IT"]).loc["VLM2VLA"].idxmin()
    passes(exercises.check_lowest_retention(want))
    passes(exercises.check_lowest_retention(f"  {want.lower()} "))
    other = next(c for c in table.columns if c != want)
    fails(exercises.check_lowest_retention(other), "one benchmark is lower")
    fails(exercises.check_lowest_retention(f"  {other.upper()}"), "one benchmark is lower")
    fails(exercises.check_lowest_retention("MMBench"), "not a column")
    fails(exercises.check_lowest_retention(NAN), "as text")
    fails(exercises.check_lowest_retention([want]), "as text", "list")


# --- 05 ---------------------------------------------------------------------------------------------


def wilson_quadratic(k, n, z=1.96):
    """The interval's ends as the roots of (p - p_hat)^2 = z^2 p (1 - p) / n."""
    p_hat = k / n
    a = 1 + z * z / n
    b = -(2 * p_hat + z * z / n)
    c = p_hat * p_hat
    disc = math.sqrt(max(b * b - 4 * a * c, 0.0))
    return ((-b - disc) / (2 * a), (-b + disc) / (2 * a))


def test_wilson_and_decomposition_rule_accept_correct_answers_and_reject_wrong_ones():
    from vlm2vla_lab.evaluation.tables import wilson_interval

    passes(exercises.check_wilson(wilson_quadratic))
    passes(
        exercises.check_wilson(
            lambda k, n, z=1.96: tuple(np.asarray(wilson_interval(k, n, z), dtype=np.float32).astype(float))
        )
    )
    fails(exercises.check_wilson(lambda k, n: (NAN, NAN)), "expected")
    fails(exercises.check_wilson(lambda k, n: wilson_quadratic(k, n)), "takes no z")
    fails(exercises.check_wilson(lambda k, n, z=1.96: wilson_quadratic(k, n)), "with z=2.576", "use the z")

    def wald(k, n, z=1.96):
        half = z * math.sqrt(k / n * (1 - k / n) / n)
        return max(0.0, k / n - half), min(1.0, k / n + half)

    fails(exercises.check_wilson(wald), "Wald")
    fails(exercises.check_wilson(lambda k, n: wilson_quadratic(k, n)[::-1]), "expected")
    fails(exercises.check_wilson(lambda k, n: wilson_quadratic(k, n, z=1.0)), "expected")

    def words(text):
        found = set(re.findall(r"[a-z]+", (text or "").lower()))
        return {"banana", "pot"} <= found

    passes(exercises.check_decomposition_rule(words))
    passes(
        exercises.check_decomposition_rule(
            lambda t: t is not None and all(re.search(rf"(?i)(?<![a-z]){w}(?![a-z])", t) for w in ("banana", "pot"))
        )
    )
    whole_words_no_none = lambda t: bool(re.search(r"(?i)\bbanana\b", t)) and bool(re.search(r"(?i)\bpot\b", t))
    fails(exercises.check_decomposition_rule(whole_words_no_none), "missing plan (None)")  # crashes on the missing plan
    fails(exercises.check_decomposition_rule(lambda t: bool(t) and "Banana" in t and "Pot" in t), "case")
    fails(exercises.check_decomposition_rule(lambda t: bool(t) and "banana" in t and "pot" in t), "case")
    fails(
        exercises.check_decomposition_rule(lambda t: bool(t) and "banana" in t.lower() and "pot" in t.lower()),
        "'teapot'",
        "whole words",
    )
    prefix = lambda t: bool(t and re.search(r"(?i)\bbanana", t) and re.search(r"(?i)\bpot", t))
    fails(exercises.check_decomposition_rule(prefix), "'potato'")
    same_subtask = lambda t: (
        bool(t)
        and any(re.search(r"(?i)\bbanana\b", s) and re.search(r"(?i)\bpot\b", s) for s in re.split(r"',\s*'", t))
    )
    fails(exercises.check_decomposition_rule(same_subtask), "different subtasks")
    ordered = lambda t: bool(t and re.search(r"(?i)\bbanana\b.*\bpot\b", t))
    fails(exercises.check_decomposition_rule(ordered), "the pot first")
    fails(exercises.check_decomposition_rule(lambda t: bool(t and re.search(r"(?i)\bbanana\b", t))), "no pot")
    fails(exercises.check_decomposition_rule(lambda t: bool(t and re.search(r"(?i)\bpot\b", t))), "no banana")
    fails(exercises.check_decomposition_rule(lambda t: t and re.search(r"(?i)\bbanana\b", t)), "true or false")
    fails(exercises.check_decomposition_rule(lambda t: NAN), "true or false")


# --- 05a --------------------------------------------------------------------------------------------


def test_expert_successes_accepts_the_count_and_rejects_others():
    from vlm2vla_lab.sim import KitchenEnv, run_expert

    env = KitchenEnv("eggplant_in_pan_then_fish", image_size=32, render=False)
    outcomes = [bool(run_expert(env, seed=s).metadata["success"]) for s in range(10)]
    passes(exercises.check_expert_successes(outcomes.count(True)))
    passes(exercises.check_expert_successes(np.int64(sum(outcomes))))
    assert outcomes.count(False) != outcomes.count(True)  # else the next line tests nothing
    fails(exercises.check_expert_successes(outcomes.count(False)), "run_expert", "counts the successes")
    fails(exercises.check_expert_successes(NAN), "whole number")
    fails(exercises.check_expert_successes(str(outcomes.count(True))), "not a number")
    fails(exercises.check_expert_successes(-1), "run_expert")


def _banana_task(
    score=None,
    layout=None,
    plan=(("pick", "banana"), ("place", "banana", "pot")),
    instruction="put the banana in the pot",
    takes_plan=True,
):
    from vlm2vla_lab.sim.tasks import Layout, Task, Trial

    class Banana(Task):
        name = "banana_in_pot"
        max_steps = 90

        def sample(self, rng, trial=0):
            objects, containers = (
                layout(rng) if layout else ({"banana": (0.30, 0.10 + rng.uniform(-0.02, 0.02))}, {"pot": (0.44, -0.10)})
            )
            return Trial(Layout(objects, containers), instruction, plan, "banana")

        def score(self, episode, plan_text=None):
            if score is not None:
                return score(episode)
            return 1.0 if episode.placed_in.get("banana") == "pot" else 0.0

    if not takes_plan:
        Banana.score = lambda self, episode: 1.0 if episode.placed_in.get("banana") == "pot" else 0.0
    return Banana()


def test_new_task_accepts_correct_tasks_and_steps_the_simulator_to_reject_wrong_ones():
    passes(exercises.check_new_task(_banana_task()))
    staged = lambda ep: (
        1.0
        if ep.placed_in.get("banana") == "pot"
        else 0.25 * ("banana" in ep.contacted) + 0.25 * ("banana" in ep.lifted)
    )
    passes(
        exercises.check_new_task(
            _banana_task(
                score=staged, layout=lambda rng: ({"banana": (0.32, 0.14), "fish": (0.48, 0.0)}, {"pot": (0.40, -0.12)})
            )
        )
    )
    fails(
        exercises.check_new_task(_banana_task(score=lambda ep: 1.0 if "banana" in ep.lifted else 0.0)), "lifted"
    )  # pays for the lift alone
    in_pot = lambda rng: ({"banana": (0.44, -0.10)}, {"pot": (0.44, -0.10)})
    fails(exercises.check_new_task(_banana_task(layout=in_pot)), "waits")  # the banana starts in the pot
    fails(exercises.check_new_task(_banana_task(score=lambda ep: NAN)), "expert")
    fails(exercises.check_new_task(_banana_task(plan=(("pick", "banana"),))), "plan")
    any_container = lambda ep: 1.0 if "banana" in ep.placed_in else 0.0
    fails(exercises.check_new_task(_banana_task(score=any_container)), "another container")
    anything_in_pot = lambda ep: 1.0 if "pot" in ep.placed_in.values() else 0.0
    fails(exercises.check_new_task(_banana_task(score=anything_in_pot)), "another object")
    fails(exercises.check_new_task(_banana_task(takes_plan=False)), "plan_text=None", "closed loop")
    copied = _banana_task(instruction="put the carrot on the yellow plate")
    fails(exercises.check_new_task(copied), "instruction", "does not ask for the banana")
