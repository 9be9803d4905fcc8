"""Self-checks for the notebooks' exercises.

Each exercise cell ends with ``exercises.check_<name>(answer)``. A check never raises. It returns a
``CheckResult`` that is truthy when the answer is right, and otherwise says what is wrong. So a
notebook whose exercises are still stubs runs top to bottom. Worked solutions are in
``notebooks/solutions/``.

A check recomputes the right answer with the library, on the spot. Nothing is stored here.

``EXERCISES`` lists every exercise: its notebook, its level and its check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Every CheckResult made in this process, in order (the tests read it).
RESULTS: list = []


@dataclass
class CheckResult:
    """The verdict of one check: ``passed`` and a message that explains it."""

    name: str
    passed: bool
    message: str

    def __bool__(self):
        return self.passed

    def __repr__(self):
        return f"[{'correct' if self.passed else 'not yet'}] {self.name}: {self.message}"

    def _repr_html_(self):
        import html

        colour, mark = ("#1a7f37", "correct") if self.passed else ("#b35900", "not yet")
        return (
            f'<div style="border-left:4px solid {colour};padding:4px 8px"><b style="color:{colour}">{mark}</b> '
            f"<code>{html.escape(self.name)}</code>: {html.escape(self.message)}</div>"
        )


def _result(name: str, passed: bool, message: str) -> CheckResult:
    r = CheckResult(name, bool(passed), message)
    RESULTS.append(r)
    return r


def _call(name, fn, *args):
    """Run the learner's function; ``(value, None)`` or ``(None, failing CheckResult)``."""
    if not callable(fn):
        return None, _result(name, False, f"expected a function, got {type(fn).__name__}")
    try:
        return fn(*args), None
    except NotImplementedError:
        return None, _result(name, False, "not implemented yet: replace the `raise NotImplementedError` with your code")
    except Exception as exc:  # the learner's code failed: say how, never crash the notebook
        return None, _result(name, False, f"your function raised {type(exc).__name__}: {exc}")


def _safe(check):
    """A check never raises: an answer of a shape it cannot even read fails with what it could not read."""
    import functools

    @functools.wraps(check)
    def run(answer, *args, **kwargs):
        try:
            return check(answer, *args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - the answer, not the check, is wrong (a NaN id, a string for a number...)
            name = check.__name__.removeprefix("check_")
            return _result(
                name,
                False,
                f"your answer could not be checked ({type(exc).__name__}: {exc}); "
                "is it of the type and shape the exercise asks for?",
            )

    return run


def _missing(name, answer) -> CheckResult | None:
    if answer is None or (isinstance(answer, dict) and any(v is None for v in answer.values())):
        return _result(name, False, "fill in the answer (the stub still holds None)")
    return None


def _not_a_count(name, answer, what: str = "a number") -> CheckResult | None:
    """A count given as text (``'4'``), a bool or a NaN fails as the type fault it is, never as a wrong
    value: the learner may have the right number written the wrong way."""
    if isinstance(answer, bool) or not isinstance(answer, (int, float, np.integer, np.floating)):
        return _result(
            name, False, f"{answer!r} is {type(answer).__name__}, not a number: answer with {what} (an int, unquoted)"
        )
    if isinstance(answer, (float, np.floating)) and (math.isnan(answer) or not float(answer).is_integer()):
        return _result(name, False, f"{answer!r} is not a whole number: answer with {what} (an int)")
    return None


def _close(a, b, tol=1e-6) -> bool:
    return a is not None and b is not None and math.isclose(float(a), float(b), rel_tol=tol, abs_tol=tol)


# --- 00: the mini-world ----------------------------------------------------------------------------


def _toy_items(seed: int):
    """Small pretraining and benchmark item lists with clear majorities (no ties)."""
    rng = np.random.default_rng(seed)
    cats = {
        "colour": ["red", "green", "blue"],
        "counting": ["1", "2", "3", "4"],
        "spatial": ["banana", "carrot", "fish"],
    }
    questions = {c: [f"{c} question {k}?" for k in range(4)] for c in cats}
    train, bench = [], {"question": [], "answer": [], "category": []}
    for c, answers in cats.items():
        weights = np.arange(len(answers), 0, -1, dtype=float) ** 2
        for q in questions[c]:
            order = rng.permutation(answers)  # each question has its own favourite answer
            for _ in range(int(rng.integers(9, 15))):
                train.append(
                    {
                        "category": c,
                        "question": q,
                        "answer": str(order[rng.choice(len(answers), p=weights / weights.sum())]),
                    }
                )
        for _ in range(12):
            q = questions[c][rng.integers(4)] if rng.random() < 0.8 else f"{c} unseen question?"
            bench["question"].append(q)
            bench["answer"].append(str(answers[rng.integers(len(answers))]))
            bench["category"].append(c)
    return train, bench


def _compare_per_category(name, fn, column, what):
    import datasets

    from ..pretraining.minibench import baselines

    for seed in (0, 1):
        train, bench = _toy_items(seed)
        # as in the notebook: training items a list of dicts, the benchmark a datasets.Dataset
        got, failed = _call(name, fn, train, datasets.Dataset.from_dict(bench))
        if failed is not None:
            return failed
        want = baselines(train, bench)[column].drop(index="overall").to_dict()
        if not isinstance(got, dict) or set(got) != set(want):
            return _result(name, False, f"return a dict category -> accuracy with the keys {sorted(want)}, got {got!r}")
        for c in want:
            try:
                value = float(got[c])
            except (TypeError, ValueError):
                return _result(
                    name, False, f"category {c!r}: an accuracy is one number between 0 and 1, got {got[c]!r}"
                )
            if math.isnan(value):
                return _result(
                    name,
                    False,
                    f"category {c!r} is NaN: was a category left with no items, or a mean taken over nothing?",
                )
            if not _close(value, want[c]):
                return _result(name, False, f"category {c!r}: expected {want[c]:.3f}, got {value:.3f}. {what}")
    return _result(name, True, "matches minibench.baselines on two item sets")


@_safe
def check_majority_baseline(fn) -> CheckResult:
    """Exercise 00.1: ``fn(train_items, bench) -> {category: accuracy}`` of the majority baseline."""
    return _compare_per_category(
        "majority_baseline",
        fn,
        "majority",
        "The majority baseline answers every question of a category with that category's most common "
        "training answer; accuracy is the share of benchmark answers it matches.",
    )


@_safe
def check_blind_baseline(fn) -> CheckResult:
    """Exercise 00.2: ``fn(train_items, bench) -> {category: accuracy}`` of the blind (text-only) baseline."""
    return _compare_per_category(
        "blind_baseline",
        fn,
        "blind",
        "The blind baseline answers with the most common training answer of the exact question text, and "
        "falls back to the category's majority answer for a question it never saw.",
    )


# --- 01: actions as language -------------------------------------------------------------------------


@_safe
def check_mean_logprob(fn) -> CheckResult:
    """Exercise 01.1: ``fn(logits [T, V], targets [T]) -> float``, the mean log-probability per token
    of ``targets`` under teacher forcing (``logits[t]`` scores the token at position t)."""
    import torch

    name = "mean_logprob"
    g = torch.Generator().manual_seed(0)
    for T, V in ((5, 11), (12, 40)):
        logits = torch.randn(T, V, generator=g) * 3
        targets = torch.randint(0, V, (T,), generator=g)
        got, failed = _call(name, fn, logits.clone(), targets.clone())
        if failed is not None:
            return failed
        want = float(torch.log_softmax(logits, -1)[torch.arange(T), targets].mean())
        try:
            got = float(got)
        except (TypeError, ValueError):
            return _result(name, False, f"return one number, got {type(got).__name__}")
        if _close(got, want, 1e-4):
            continue
        raw = float(logits[torch.arange(T), targets].mean())
        prob = float(torch.softmax(logits, -1)[torch.arange(T), targets].mean())
        total = float(torch.log_softmax(logits, -1)[torch.arange(T), targets].sum())
        hint = (
            "that is the mean raw logit: normalise with log_softmax first"
            if _close(got, raw, 1e-4)
            else "that is the mean probability, not its log"
            if _close(got, prob, 1e-4)
            else "that is the sum over tokens; divide by the number of tokens"
            if _close(got, total, 1e-4)
            else "take log_softmax over the vocabulary, pick each target's entry, then average"
        )
        return _result(name, False, f"for T={T}, V={V} expected {want:.4f}, got {got:.4f}: {hint}")
    return _result(name, True, "matches log_softmax -> gather -> mean")


#: Ids of the micro tokenizer put first in the check's orders, one order per rule of the exercise
#: (each is skipped, or kept, by that rule alone): control tokens that ``all_special_ids`` leaves out
#: ('<start_of_turn>', '<end_of_turn>'), reserved placeholders and a word-initial token that are fine
#: ('<unused0>', ' the'), a digit and the format's characters ('0', ',', ' -'), non-printable bytes
#: ('\\x00', '\\t'), and tokens that overlap ('D' then 'Do'; 'Do' then 'D').
TOKEN_CODEC_TRAPS = {
    "control tokens beyond all_special_ids": (4, 5),
    "reserved placeholders and a leading space": (9, 395),
    "numbers and the format's characters": (152, 148, 430),
    "printability": (325, 334),
    "overlap with a kept token": (172, 1154),
    "overlap, the longer kept first": (1154, 172),
}


@_safe
def check_token_codec(fn) -> CheckResult:
    """Exercise 01.2: ``fn(tokenizer, order) -> (tokens, ids)``: the first ten ids of ``order`` (least
    likely first) whose tokens can stand for the digits 0-9 (App. A.3 for a new tokenizer). Checked on
    a random order and on one order per rule (``TOKEN_CODEC_TRAPS`` first, then the rest)."""
    from ..core.actions import TokenActionCodec
    from ..core.paper_examples import PEPPER_MERGED_TEXT
    from ..models.loader import tokenizer_of
    from ..models.logprobs import pick_tokens, skip_reason

    name = "token_codec"
    tok = _micro_tokenizer()
    base = [int(i) for i in np.random.default_rng(0).permutation(len(tok))]
    orders = {"a random order": base}
    for rule, first in TOKEN_CODEC_TRAPS.items():
        orders[f"an order that tests {rule}"] = [*first, *(i for i in base if i not in first)]
    for what, order in orders.items():
        got, failed = _call(name, fn, tok, list(order))
        if failed is not None:
            return failed
        try:
            tokens, ids = [list(x) for x in got]
            ids = [int(i) for i in ids]
        except (TypeError, ValueError):
            return _result(name, False, f"return two lists (tokens, ids), got {got!r:.120}")
        if len(tokens) != 10 or len(ids) != 10:
            return _result(name, False, f"a digit codec needs 10 tokens and 10 ids, got {len(tokens)} and {len(ids)}")
        for t, i in zip(tokens, ids):
            if tokenizer_of(tok).decode([i]) != t:
                return _result(name, False, f"id {i} decodes to {tokenizer_of(tok).decode([i])!r}, not {t!r}")
        want_tokens, want_ids = pick_tokens(tok, order, 10, len(tokenizer_of(tok)))
        if ids == want_ids:
            continue
        first = next(k for k, (a, b) in enumerate(zip(ids, want_ids)) if a != b)
        why = skip_reason(tok, ids[first], want_tokens[:first], want_ids[:first])
        if why is not None:
            fault = f"id {ids[first]} ({tokens[first]!r}) cannot stand for a digit ({why})"
        else:
            fault = (
                f"you skipped id {want_ids[first]} ({want_tokens[first]!r}), which can stand for a digit "
                "(reserved '<unusedN>' placeholders and a leading space are fine)"
            )
        try:
            codec = TokenActionCodec(tuple(tokens), tuple(ids))
            roundtrip = codec.decode(codec.encode(PEPPER_MERGED_TEXT)) == PEPPER_MERGED_TEXT
        except ValueError as exc:
            fault += f"; these ten cannot even form a codec: {exc}"
        else:
            if not roundtrip:
                fault += "; decode(encode(chunk)) does not give the chunk back"
        return _result(name, False, f"on {what}, digit {first}: {fault}")
    return _result(
        name,
        True,
        f"the same ten tokens as logprobs.pick_tokens on {len(orders)} orders, one per rule; "
        f"on the random one: {pick_tokens(tok, base, 10, len(tokenizer_of(tok)))[0]}",
    )


def _micro_tokenizer():
    from transformers import AutoTokenizer

    from ..models.micro import micro_dir

    return AutoTokenizer.from_pretrained(str(micro_dir(pretrained=True)), local_files_only=True)


# --- 02: relabeling ----------------------------------------------------------------------------------

MERGE_CAPS = (0.02, 0.05, 0.10)


@_safe
def check_merge_counts(answer) -> CheckResult:
    """Exercise 02.1: ``{cap: number of merged actions}`` for the paper's pepper sub-trajectory
    (``paper_examples.PEPPER_RAW``) at each cap of ``MERGE_CAPS``."""
    from ..core.actions import merge_chunk
    from ..core.paper_examples import PEPPER_RAW

    name = "merge_counts"
    missing = _missing(name, answer)
    if missing is not None:
        return missing
    if not isinstance(answer, dict) or set(answer) != set(MERGE_CAPS):
        return _result(name, False, f"answer with a dict whose keys are the caps {MERGE_CAPS}")
    for cap in MERGE_CAPS:
        fault = _not_a_count(name, answer[cap], f"the number of merged actions at cap {cap}")
        if fault is not None:
            return fault
    want = {cap: len(merge_chunk(PEPPER_RAW, cap=cap)) for cap in MERGE_CAPS}
    wrong = [cap for cap in MERGE_CAPS if answer[cap] != want[cap]]
    if wrong:
        cap = wrong[0]
        return _result(
            name,
            False,
            f"at cap {cap} the chunk is not {answer[cap]} actions. Walk the 10 raw actions with a running sum; "
            "a merged action closes when the gripper changes, an axis changes sign, or an axis would exceed the cap",
        )
    return _result(
        name, True, f"{want}: a larger cap merges more, down to the breaks that the gripper and the sign rule force"
    )


@_safe
def check_merge_chunk(fn) -> CheckResult:
    """Exercise 02.2: ``fn(raw_actions, cap) -> merged actions``, App. A.2's merge (``actions.merge_chunk``).
    The cases: the paper's pepper example, random sub-trajectories of steps at 3 decimals (as the
    paper's), and some at full float precision, as a robot's logged actions are (a merge that rounds
    its sums to 3 decimals fails those: rounding is the chunk text's job, ``format_actions``)."""
    from ..core.actions import merge_chunk
    from ..core.paper_examples import PEPPER_RAW

    name = "merge_chunk"
    rng = np.random.default_rng(0)
    cases = [(PEPPER_RAW, 0.05)]
    for k in range(48):
        n = int(rng.integers(1, 25))
        steps = rng.normal(0, 0.012, (n, 3))
        steps = np.round(steps, 3) if k < 40 else steps
        grip = np.where(np.arange(n) < rng.integers(0, n + 1), 1.0, 0.0)
        cases.append(([[*map(float, s), float(g)] for s, g in zip(steps, grip)], float(rng.choice([0.02, 0.05]))))
    for k, (raw, cap) in enumerate(cases):
        got, failed = _call(name, fn, [list(r) for r in raw], cap)
        if failed is not None:
            return failed
        want = np.asarray(merge_chunk(raw, cap=cap))
        what = "the paper's pepper example" if k == 0 else f"random case {k} ({len(raw)} raw actions, cap {cap})"
        try:
            got = np.asarray(got, dtype=float).reshape(-1, 4)
        except (TypeError, ValueError):
            return _result(name, False, f"{what}: return a list of [dx, dy, dz, gripper] rows, got {got!r:.80}")
        if len(got) != len(want):
            return _result(
                name,
                False,
                f"{what}: expected {len(want)} merged actions, got {len(got)} "
                f"({'too many: a merge closed early' if len(got) > len(want) else 'too few: a rule to close one was missed'})",
            )
        close = np.isclose(got, want, atol=1e-9).all(axis=1)
        if not close.all():
            i = int(np.argmin(close))
            rounded = np.allclose(got, np.c_[np.round(want[:, :3], 3), want[:, 3]], atol=1e-9)
            hint = (
                ": these sums are rounded; keep them exact (the raw steps here have more than 3 decimals)"
                if rounded
                else ""
            )
            return _result(
                name,
                False,
                f"{what}: {len(want)} merged actions as expected, but merged action {i} is "
                f"{[round(float(v), 6) for v in got[i]]}, expected {[round(float(v), 6) for v in want[i]]}{hint}",
            )
    return _result(
        name, True, f"matches actions.merge_chunk on the pepper example and {len(cases) - 1} random sub-trajectories"
    )


# --- 03: LoRA training -------------------------------------------------------------------------------


@_safe
def check_grad_accumulation(answer) -> CheckResult:
    """Exercise 03.1: ``{number of GPUs: gradient-accumulation steps}`` that keep App. E's effective
    batch of 8 at one sample per GPU, for 1, 2, 4 and 8 GPUs."""
    name = "grad_accumulation"
    missing = _missing(name, answer)
    if missing is not None:
        return missing
    from ..training.config import PRESETS
    from ..training.trainer import gradient_accumulation

    want = {n: gradient_accumulation(PRESETS["paper"], n) for n in (1, 2, 4, 8)}
    if not isinstance(answer, dict) or set(answer) != set(want):
        return _result(name, False, f"answer with a dict whose keys are {sorted(want)}")
    for n in want:
        fault = _not_a_count(name, answer[n], f"the accumulation steps on {n} GPU(s)")
        if fault is not None:
            return fault
    wrong = [n for n in want if answer[n] != want[n]]
    if wrong:
        return _result(
            name,
            False,
            f"with {wrong[0]} GPU(s) the effective batch would be 1 x {wrong[0]} x {answer[wrong[0]]}, not 8",
        )
    return _result(
        name,
        True,
        "effective batch = per-device batch x GPUs x accumulation = 8 in every row, as "
        "finetune.gradient_accumulation sets it",
    )


def lora_parameter_count(r: int = 8, targets=("q_proj", "v_proj")) -> int:
    """Trainable parameters of PEFT LoRA with rank ``r`` on ``targets`` of the micro language model."""
    from peft import LoraConfig, get_peft_model

    from ..models.loader import load

    model, _ = load("micro")
    regex = rf".*\blanguage_model\..*\.({'|'.join(targets)})"
    peft = get_peft_model(model, LoraConfig(r=r, lora_alpha=2 * r, target_modules=regex))
    return int(sum(p.numel() for p in peft.parameters() if p.requires_grad))


@_safe
def check_lora_params(answer) -> CheckResult:
    """Exercise 03.2: the number of trainable parameters of LoRA r = 8 on ``q_proj`` and ``v_proj`` of
    every layer of the micro base's language model (work it out from the shapes, then check)."""
    name = "lora_params"
    missing = _missing(name, answer)
    if missing is not None:
        return missing
    fault = _not_a_count(name, answer, "the number of trainable parameters")
    if fault is not None:
        return fault
    want = lora_parameter_count(8, ("q_proj", "v_proj"))
    if answer == want:
        return _result(name, True, f"{want:,} parameters: r x (d_in + d_out) per adapted matrix, summed over layers")
    ratio = f" ({answer / want:.2f}x the right number)" if isinstance(answer, (int, float)) and answer else ""
    return _result(
        name,
        False,
        f"not {answer}{ratio}. Each adapted Linear(d_in, d_out) gets A (r x d_in) and B (d_out x r); "
        "read d_in and d_out of q_proj and v_proj from the model, and count every layer",
    )


# --- 04: VQA retention -------------------------------------------------------------------------------


def _paper_table():
    import pandas as pd

    from ..models.micro import REPO_ROOT

    return pd.read_csv(REPO_ROOT / "data_samples" / "paper_table1.csv", index_col="model").drop(columns="params")


@_safe
def check_retention(fn) -> CheckResult:
    """Exercise 04.1: ``fn(scores, base) -> DataFrame`` of each model's score as a fraction of the
    ``base`` row's score, per benchmark (the paper's Table 1 in, ``retention_table(...).retention`` out)."""
    from ..evaluation.vqa import retention_table

    name = "retention"
    scores = _paper_table()
    for base in ("Gemma-3-12B-IT", "Prismatic VLM"):  # VLM2VLA's base, then OpenVLA's: the base is an argument
        fault = _retention_against(name, fn, scores, base, retention_table)
        if fault is not None:
            return fault
    return _result(name, True, "matches vqa.retention_table on the paper's Table 1, against two bases")


def _retention_against(name, fn, scores, base, retention_table) -> CheckResult | None:
    got, failed = _call(name, fn, scores.copy(), base)
    if failed is not None:
        return failed
    want = retention_table(scores, base=base).retention
    try:
        got = got.loc[want.index, want.columns].astype(float)
    except Exception:
        return _result(
            name,
            False,
            f"return a DataFrame with the same rows and columns as the scores ({len(want)} x {len(want.columns)})",
        )
    if got.isna().all().all():
        return _result(
            name,
            False,
            "every cell is NaN: the division matched no labels. pandas aligns a Series with the frame "
            "along the axis you divide on; the base row is indexed by benchmark, so which axis must it be matched on?",
        )
    bad = ~np.isclose(got.to_numpy(float), want.to_numpy(float), atol=1e-6)  # NaN is never close: a NaN cell is wrong
    if bad.any():
        r, c = np.argwhere(bad)[0]
        row, col = want.index[r], want.columns[c]
        return _result(
            name,
            False,
            f"against base {base!r}: {row}, {col}: expected {want.loc[row, col]:.3f}, got {got.loc[row, col]:.3f} "
            "(divide every row by the base row, column by column)",
        )
    return None


@_safe
def check_lowest_retention(answer) -> CheckResult:
    """Exercise 04.2: on which benchmark does VLM2VLA keep the smallest share of Gemma-3-12B-IT's
    score in the paper's Table 1? Answer with the column name."""
    from ..evaluation.vqa import retention_table

    name = "lowest_retention"
    missing = _missing(name, answer)
    if missing is not None:
        return missing
    if not isinstance(answer, str):
        return _result(
            name, False, f'answer with the column\'s name as text (a str, e.g. "MMMU"), got {type(answer).__name__}'
        )
    table = retention_table(_paper_table(), base="Gemma-3-12B-IT")
    row = table.retention.loc["VLM2VLA"]
    want = row.idxmin()
    if answer.strip().lower() == want.lower():
        return _result(name, True, f"{want}: {row.min():.1%} of the base, the paper's 'over 85%' everywhere")
    named = {c.lower(): c for c in row.index}.get(answer.strip().lower())
    if named is not None:
        return _result(name, False, f"VLM2VLA keeps {row[named]:.1%} on {named}; one benchmark is lower")
    return _result(name, False, f"{answer!r} is not a column of Table 1: {list(row.index)}")


# --- 05: closed loop ---------------------------------------------------------------------------------


@_safe
def check_wilson(fn) -> CheckResult:
    """Exercise 05.1: ``fn(successes, n, z=1.96) -> (low, high)``, the Wilson score interval (95% at
    the default ``z``; the check also asks for 90%, 99% and one-sigma intervals)."""
    import functools

    from ..evaluation.tables import wilson_interval

    name = "wilson"
    cases = [(k, n, None) for k, n in ((0, 30), (3, 30), (15, 30), (30, 30), (1, 90), (7, 10))]
    cases += [(3, 30, 2.576), (0, 30, 1.645), (12, 20, 1.0)]  # 99%, 90%, one sigma: z must be used
    for k, n, z in cases:
        got, failed = _call(name, fn if z is None else functools.partial(fn, z=z), k, n)
        if failed is not None:
            if z is not None and "unexpected keyword argument 'z'" in failed.message:
                RESULTS.pop()
                return _result(name, False, "your function takes no z: keep the signature wilson(k, n, z=1.96)")
            return failed
        z_used = 1.96 if z is None else z
        lo, hi = wilson_interval(k, n, z=z_used)
        try:
            glo, ghi = (float(x) for x in got)
        except (TypeError, ValueError):
            return _result(name, False, f"return (low, high), got {got!r}")
        if _close(glo, lo, 1e-4) and _close(ghi, hi, 1e-4):
            continue
        p = k / n
        half = z_used * math.sqrt(p * (1 - p) / n)
        hint = ""
        if _close(glo, max(0, p - half), 1e-4) and _close(ghi, min(1, p + half), 1e-4):
            hint = (
                " That is the normal (Wald) interval, which collapses to a point at 0 or n successes; "
                "Wilson's centre is pulled toward 1/2."
            )
        elif z is not None and all(_close(g, w, 1e-4) for g, w in zip((glo, ghi), wilson_interval(k, n))):
            hint = " That is the 95% interval: use the z you are given, not 1.96."
        at = "" if z is None else f" with z={z}"
        return _result(name, False, f"{k}/{n}{at}: expected ({lo:.4f}, {hi:.4f}), got ({glo:.4f}, {ghi:.4f}).{hint}")
    return _result(name, True, "matches tables.wilson_interval at four z values, including 0/30 -> (0, 0.114)")


#: (plan text, passes?, what the case tests), in an order where a rule that leaves out one of the
#: exercise's conditions first goes wrong on a case that tests that condition: case first (capitalised,
#: upper and lower), then the whole plan (both named, in different subtasks, in either order), then
#: both needed, then whole words, then the missing plan.
DECOMPOSITION_CASES = [
    (
        "['Move to the Banana', 'Grasp the Banana', 'Move the Banana to the Pot', 'Release the Banana']",
        True,
        "it names both, capitalised: match case-insensitively",
    ),
    ("PUT THE BANANA IN THE POT", True, "it names both, in capitals: match case-insensitively"),
    ("put the banana in the pot", True, "it names both, in lower case: match case-insensitively"),
    (
        "['Grasp the banana', 'Lift the banana', 'Move to the pot', 'Open the gripper']",
        True,
        "it names both, in different subtasks: the rule reads the whole plan, not one subtask",
    ),
    (
        "['Move to the pot', 'Move to the banana', 'Grasp the banana']",
        True,
        "it names both, the pot first: the rule asks what is named, not in which order",
    ),
    ("['Move to the banana', 'Grasp the banana', 'Lift the banana']", False, "it names no pot: both must be named"),
    ("['Move to the carrot', 'Move the carrot to the pot']", False, "it names no banana: both must be named"),
    (
        "['Grasp the banana', 'Move the banana to the teapot']",
        False,
        "'teapot' holds 'pot' but is another word: match whole words",
    ),
    (
        "['Grasp the banana', 'Put it in the potato bag']",
        False,
        "'potato' starts with 'pot' but is another word: match whole words",
    ),
    (
        "['Grasp the bananas', 'Move them to the pot']",
        False,
        "'bananas' is not the word 'banana': match whole words",
    ),
    ("", False, "an empty plan names nothing"),
    (None, False, "a missing plan (None) names nothing"),
]


@_safe
def check_decomposition_rule(fn) -> CheckResult:
    """Exercise 05.2: ``fn(plan_text) -> bool``, App. C.3's rule for a new task, 'put the banana in
    the pot': the plan passes when it names both the banana and the pot (case-insensitive, whole words)."""
    name = "decomposition_rule"
    for text, want, why in DECOMPOSITION_CASES:
        got, failed = _call(name, fn, text)
        if failed is not None and text is None and "raised" in failed.message:
            RESULTS.pop()
            return _result(
                name,
                False,
                f"{failed.message.removeprefix('your function ')} on a missing plan (None): "
                "a policy that produced no subtask list names nothing, so the rule should say False",
            )
        if failed is not None:
            return failed
        if not isinstance(got, (bool, np.bool_)):
            return _result(name, False, f"return True or False, got {type(got).__name__} {got!r} for {text!r}")
        if bool(got) != want:
            return _result(name, False, f"{text!r} should {'pass' if want else 'fail'}: {why}")
    return _result(name, True, f"right on all {len(DECOMPOSITION_CASES)} plans")


# --- 05a: the mini-kitchen ---------------------------------------------------------------------------


@_safe
def check_expert_successes(answer) -> CheckResult:
    """Exercise 05a.1: of the expert's first 10 episodes (seeds 0-9) of ``eggplant_in_pan_then_fish``,
    how many end in full success? Predict, then count by running them."""
    from ..sim import KitchenEnv, run_expert

    name = "expert_successes"
    missing = _missing(name, answer)
    if missing is not None:
        return missing
    fault = _not_a_count(name, answer, "the number of successful episodes")
    if fault is not None:
        return fault
    env = KitchenEnv("eggplant_in_pan_then_fish", image_size=32, render=False)
    want = sum(bool(run_expert(env, seed=s).metadata["success"]) for s in range(10))
    if answer == want:
        return _result(name, True, f"{want}/10 episodes end in full success")
    hint = " (that many fail: the question counts the successes)" if answer == 10 - want else ""
    return _result(
        name,
        False,
        f"not {answer}{hint}: run `run_expert(env, seed=s)` for s in range(10) and count metadata['success']",
    )


def _replay(env, seed: int, actions) -> float:
    """Reset ``env`` with ``seed``, step it through ``actions`` and return the task's score."""
    env.reset(seed=seed)
    for a in actions:
        env.step(a)
    return float(env.task.score(env.episode))


@_safe
def check_new_task(task) -> CheckResult:
    """Exercise 05a.2: a new task object, 'put the banana in the pot': ``sample`` lays out the banana
    and the pot, the expert's plan picks the banana and places it in the pot, and ``score`` gives 1
    when the banana ends in the pot. The check runs the simulator: the expert's episode must score 1,
    an episode that waits with the gripper open 0, and one that stops after lifting the banana less
    than 1 (a rubric that pays for the lift alone, or a layout with the banana already in the pot,
    fails here)."""
    from ..sim import KitchenEnv, run_expert
    from ..sim.tasks import Episode, Task, mentions

    name = "new_task"
    if task is None:
        return _result(name, False, "fill in the answer (the stub still holds None)")
    if not isinstance(task, Task):
        return _result(name, False, f"expected an instance of vlm2vla_lab.sim.tasks.Task, got {type(task).__name__}")
    try:
        for s in range(3):
            trial = task.sample(np.random.default_rng(s), s)
            if "banana" not in trial.layout.objects or "pot" not in trial.layout.containers:
                return _result(
                    name, False, f"trial {s}: the layout must hold the banana (objects) and the pot (containers)"
                )
            if tuple(trial.plan) != (("pick", "banana"), ("place", "banana", "pot")):
                return _result(
                    name,
                    False,
                    f"trial {s}: the plan should be (('pick', 'banana'), ('place', 'banana', 'pot')), got {trial.plan}",
                )
            if not (mentions(trial.instruction, "banana") and mentions(trial.instruction, "pot")):
                return _result(
                    name,
                    False,
                    f"trial {s}: the instruction {trial.instruction!r} does not ask for the banana in the pot; "
                    "the policy reads only the instruction, so it must say what to do",
                )
        # the rubric alone, on hand-made outcomes: only the banana in the pot is full success
        import inspect

        try:
            inspect.signature(task.score).bind(Episode(task.name, ""), None)
        except TypeError:
            return _result(
                name,
                False,
                "score() must take (episode, plan_text=None): the closed loop calls score(episode, plan_text) "
                "for a policy that plans (plan_text is its subtask list as text)",
            )
        outcome = dict(contacted={"banana"}, lifted={"banana"})
        for placed, why in (
            ({}, "the banana lifted and never placed"),
            ({"banana": "pan"}, "the banana in another container (the pan)"),
            ({"carrot": "pot"}, "another object (a carrot) in the pot and the banana not"),
        ):
            episode = Episode(task.name, "put the banana in the pot", placed_in=placed, **outcome)
            for plan in (None, "['Grasp the banana', 'Move the banana to the pot']"):
                if float(task.score(episode, plan)) >= 1:
                    return _result(
                        name,
                        False,
                        f"score() gives full credit to {why}; the task asks for the banana in the pot"
                        + (
                            ""
                            if plan is None
                            else " (scored as the closed loop scores a planning policy, with its plan)"
                        ),
                    )
        env = KitchenEnv(task, image_size=32, render=False)
        for seed in (0, 1):
            done = run_expert(env, seed=seed)
            if not done.metadata["success"]:
                return _result(
                    name,
                    False,
                    f"seed {seed}: the expert does not succeed on your task (score {done.metadata.get('score')}); "
                    "is the banana reachable and the pot free, and does score() give 1 when the banana is in the pot?",
                )
            plan = "['Move to the banana', 'Grasp the banana', 'Move the banana to the pot', 'Release the banana']"
            if float(task.score(env.episode, plan)) != 1.0:
                return _result(
                    name,
                    False,
                    f"seed {seed}: scored as the closed loop scores a planning policy, score(episode, plan_text) "
                    f"gives {task.score(env.episode, plan)} for the expert's episode and a plan naming both; "
                    "it should give 1",
                )
            idle = _replay(env, seed, [[0.0, 0.0, 0.0, 1.0]] * 10)
            if idle != 0:
                return _result(
                    name,
                    False,
                    f"seed {seed}: an episode that only waits scores {idle}; it should score 0. "
                    "Does the banana start in (or over) the pot?",
                )
            lift_end = next((end for step, _, end in done.metadata["segments"] if step.startswith("Lift")), None)
            if lift_end is not None:
                lifted = _replay(env, seed, done.actions[:lift_end])
                if lifted >= 1 or task.success(env.episode):
                    return _result(
                        name,
                        False,
                        f"seed {seed}: an episode that stops once the banana is lifted scores {lifted}; "
                        "the task asks for the banana in the pot, so that is not full success",
                    )
    except NotImplementedError:
        return _result(name, False, "not implemented yet: replace the `raise NotImplementedError` with your code")
    except Exception as exc:
        return _result(name, False, f"running your task raised {type(exc).__name__}: {exc}")
    return _result(
        name,
        True,
        "the expert solves it (with and without a plan), waiting scores 0, and neither the lift alone, "
        "the banana in another container nor another object in the pot is success",
    )


#: Every exercise: name -> (notebook, level, check).
EXERCISES = {
    "majority_baseline": ("00_the_mini_world", "easy", check_majority_baseline),
    "blind_baseline": ("00_the_mini_world", "medium", check_blind_baseline),
    "mean_logprob": ("01_actions_as_language", "easy", check_mean_logprob),
    "token_codec": ("01_actions_as_language", "hard", check_token_codec),
    "merge_counts": ("02_relabeling_walkthrough", "easy", check_merge_counts),
    "merge_chunk": ("02_relabeling_walkthrough", "hard", check_merge_chunk),
    "grad_accumulation": ("03_lora_training", "easy", check_grad_accumulation),
    "lora_params": ("03_lora_training", "medium", check_lora_params),
    "retention": ("04_vqa_retention", "easy", check_retention),
    "lowest_retention": ("04_vqa_retention", "easy", check_lowest_retention),
    "wilson": ("05_simulated_manipulation", "medium", check_wilson),
    "decomposition_rule": ("05_simulated_manipulation", "medium", check_decomposition_rule),
    "expert_successes": ("05a_mini_kitchen_tour", "easy", check_expert_successes),
    "new_task": ("05a_mini_kitchen_tour", "hard", check_new_task),
}
