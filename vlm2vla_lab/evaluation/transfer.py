"""The transfer ladder: where the chain from the base's knowledge to an out-of-distribution action breaks.

The paper's central claim (Sec. 4.2) is that what the base VLM knows carries into control: VLM2VLA
follows a Spanish, Mandarin or Hindi instruction it never saw in robot data, and picks the item
above a picture only the base knows. In the mini-world that chain has five links, each measured on
the same trials (episode i of a task seeded ``seed + i``, as ``closed_loop.run_suite`` runs them):

1. ``base knows``: the base answers the mini-internet question the task needs, asked about the
   trial itself: 'Translate to English: recoger la zanahoria' (answer 'pick up the carrot'), or
   'Which object is above Ash Ketchum?' on the trial's first frame (answer: the trial's target);
2. ``policy keeps``: the fine-tuned policy's model answers the same question (the knowledge kept);
3. ``decomposes``: its subtask list from o_0 passes App. C.3's rule (names the carrot, or the
   trial's target), at the paper's temperature (1.0 out of distribution, App. C.4); ``well_formed``
   beside it is the share whose every step is one of the rule annotator's step names;
4. ``acts given the decomposition``: closed-loop success with the oracle's subtask list
   (``diagnose.OracleSubtasks``): the policy's motion plans and chunks from a correct decomposition;
5. ``acts``: closed-loop success as deployed.

A link far below the one before it is where the chain breaks. ``decomposition_sweep`` runs link 3 at
the paper's temperature and at the ablations (0.5, greedy). ``own_answer_decompositions`` is a
diagnostic beside link 3, not the paper's policy: the same subtask prompt, but the instruction is
rewritten with the policy's own answer to the knowledge question ('pick up the carrot' for
'recoger la zanahoria'). It separates *not knowing* from *not using* what it knows when it plans.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

from ..policy.generation import PAPER_SAMPLING, Sampling
from ..sim.scene import IMAGE_SIZE
from ..sim.tasks import OOD_TASKS
from .closed_loop import trials_for
from .tables import decomposition_success, wilson_interval

#: The paper's out-of-distribution tasks (App. C.1).
STAGES = ("base knows", "policy keeps", "decomposes", "acts given the decomposition", "acts")
#: The diagnostic beside link 3 (``own_answer_decompositions``): not a link of the chain.
OWN_ANSWER = "decomposes from its own answer"
#: The decomposition temperatures compared (App. C.4: 1.0 for an out-of-distribution task).
DECOMPOSITION_TEMPERATURES = {"T = 1.0 (paper)": 1.0, "T = 0.5": 0.5, "greedy": 0.0}


def knowledge_items(task: str, trials: int = 30, seed: int = 0, image_size: int = IMAGE_SIZE) -> list[dict]:
    """The mini-internet question each trial of ``task`` needs answered, with the trial's first
    frame: ``{'question', 'answer', 'image', 'seed', 'trial', 'instruction', 'target', 'language'}``.

    - ``pick_up_carrot_multilingual``: the mini-internet's instruction translation
      (``world.text_questions``' 'instruction' family): 'Translate to English: <instruction>';
    - ``item_above_picture``: the mini-internet's 'above' question (``world.scene_questions``):
      'Which object is above Ash Ketchum?', answered by the trial's target.
    """
    from ..models.world import TRANSLATIONS
    from ..sim.env import KitchenEnv
    from ..sim.tasks import get_task

    t = get_task(task)
    if t.name not in OOD_TASKS:
        raise ValueError(f"the transfer ladder is for the out-of-distribution tasks {OOD_TASKS}, got {task!r}")
    out = []
    env = KitchenEnv(t, image_size=image_size)
    try:
        for i in range(trials_for(t.name, trials)):
            obs, info = env.reset(seed=seed + i, options={"trial": i})
            trial = env.trial
            language = trial.variant.split("/")[0] if t.name == "pick_up_carrot_multilingual" else "en"
            if t.name == "pick_up_carrot_multilingual":
                question = f"Translate to English: {trial.instruction}"
                answer = TRANSLATIONS[language][1].format(en=trial.target)
            else:
                question, answer = f"Which object is above {t.picture}?", trial.target
            out.append(
                {
                    "question": question,
                    "answer": answer,
                    "image": obs["image"],
                    "seed": seed + i,
                    "trial": i,
                    "instruction": trial.instruction,
                    "target": trial.target,
                    "language": language,
                }
            )
    finally:
        env.close()
    return out


def answer_items(model, processor, items: Sequence[dict], batch_size: int = 16) -> list[str]:
    """Greedy answers of a model to ``knowledge_items`` (as MiniBench asks its questions)."""
    from ..models.loader import generate
    from ..pretraining.minibench import MAX_NEW_TOKENS

    answers = []
    for start in range(0, len(items), batch_size):
        batch = items[start : start + batch_size]
        answers += generate(
            model,
            processor,
            [it["question"] for it in batch],
            [[it["image"]] for it in batch],
            max_new_tokens=MAX_NEW_TOKENS,
        )
    return answers


def decompositions(policy, items: Sequence[dict], batch_size: int = 32) -> list[tuple[list[str], str]]:
    """``(subtasks, raw text)`` of ``policy`` (a ``HierarchicalPolicy``) for each item's first frame and
    instruction, as its episode would start (the same prompt, temperature and per-episode seed),
    generated in lockstep batches."""
    from ..policy.generation import lockstep, seed_stream

    out: dict = {}
    for start in range(0, len(items), batch_size):
        batch = list(enumerate(items))[start : start + batch_size]
        steps = {
            k: policy._subtask_steps(it["image"], it["instruction"], seed_stream(it["seed"]), in_distribution=False)
            for k, it in batch
        }
        for k, (subtasks, _, raw) in lockstep(policy.generate, steps):
            out[k] = (subtasks, raw)
    return [out[k] for k in range(len(items))]


def own_answer_instruction(task: str, answer: str) -> str:
    """The instruction a trial of ``task`` becomes when the knowledge it needs is written out with a
    model's answer: the multilingual task's translation as it is ('pick up the carrot'); for the item
    above the picture, 'pick up the <answer>'."""
    from ..models.world import normalize_answer

    answer = normalize_answer(answer)
    return answer if task == "pick_up_carrot_multilingual" else f"pick up the {answer}"


def own_answer_decompositions(
    run: str | os.PathLike,
    tasks: Sequence[str] = OOD_TASKS,
    trials: int = 30,
    seed: int = 0,
    name: str = "VLM2VLA",
    sampling: Sampling = PAPER_SAMPLING,
    constrained: bool = True,
    image_size: int = IMAGE_SIZE,
    per_trial: bool = False,
):
    """Link 3 with the knowledge made explicit by the policy itself: its model answers each trial's
    knowledge question (greedy, as 'policy keeps' asks it), the trial's instruction is rewritten with
    that answer (``own_answer_instruction``), and the subtask list is decoded from o_0 as the episode
    would (the paper's prompt, the out-of-distribution temperature, the per-episode seed).

    Returns a ``pandas.DataFrame`` with one row per task (stage ``OWN_ANSWER``:
    n, successes, rate, Wilson interval, ``kept``: the share of answers that were right); with
    ``per_trial``, ``(table, trials)``, the second a row per trial (instruction, answer, rewritten
    instruction, plan text, decomposed)."""
    import pandas as pd

    from ..models.world import exact_match
    from ..training.runs import load_run
    from .closed_loop import make_policy

    model, processor, _ = load_run(run, merge=True)
    policy = make_policy("hierarchical", run=run, constrained=constrained, name=name, sampling=sampling)
    rows, trial_rows = [], []
    for task in tasks:
        items = knowledge_items(task, trials, seed, image_size)
        answers = answer_items(model, processor, items)
        rewritten = [{**it, "instruction": own_answer_instruction(task, a)} for it, a in zip(items, answers)]
        row, dec = decomposition_row(policy, task, rewritten, name, OWN_ANSWER)
        hits = [decomposition_success(task, raw, it["target"]) for (_, raw), it in zip(dec, items)]
        row["kept"] = sum(exact_match(a, it["answer"]) for a, it in zip(answers, items)) / len(items)
        rows.append(row)
        trial_rows += [
            {
                "task": task,
                "policy": name,
                "seed": it["seed"],
                "language": it["language"],
                "instruction": it["instruction"],
                "answer": a,
                "rewritten": r["instruction"],
                "plan_text": raw,
                "decomposed": h,
            }
            for it, a, r, (_, raw), h in zip(items, answers, rewritten, dec, hits)
        ]
    out = pd.DataFrame(rows)
    return (out, pd.DataFrame(trial_rows)) if per_trial else out


def _rate_row(task, policy, stage, hits: Sequence[bool], **extra) -> dict:
    k, n = int(sum(bool(h) for h in hits)), len(hits)
    lo, hi = wilson_interval(k, n)
    return {
        "task": task,
        "policy": policy,
        "stage": stage,
        "n": n,
        "successes": k,
        "rate": k / n if n else float("nan"),
        "ci_low": lo,
        "ci_high": hi,
        **extra,
    }


def decomposition_row(
    policy, task: str, items: Sequence[dict], name: str, stage: str = "decomposes", **extra
) -> tuple[dict, list]:
    """Link 3 on ``items`` (``knowledge_items``, or items with a rewritten instruction): the policy's
    subtask lists (``decompositions``) scored by App. C.3's rule against each trial's target, as a
    rate row with ``well_formed`` (the share whose every step is a rule-annotator step name).
    Returns ``(row, decompositions)``."""
    from ..policy.constrained import SubtaskListGrammar

    grammar = SubtaskListGrammar()
    dec = decompositions(policy, items)
    row = _rate_row(
        task, name, stage, [decomposition_success(task, raw, it["target"]) for (_, raw), it in zip(dec, items)], **extra
    )
    row["well_formed"] = sum(grammar.well_formed(steps) for steps, _ in dec) / len(dec)
    return row, dec


def decomposition_sweep(
    run: str | os.PathLike,
    tasks: Sequence[str] = OOD_TASKS,
    trials: int = 30,
    seed: int = 0,
    name: str = "VLM2VLA",
    temperatures: dict | None = None,
    constrained: bool = True,
    image_size: int = IMAGE_SIZE,
):
    """App. C.3's decomposition success and the share of well-formed lists per task and subtask
    temperature (``DECOMPOSITION_TEMPERATURES``), for the policy of fine-tuning run ``run``: a
    ``pandas.DataFrame`` (task, policy, setting, temperature, n, decomposed, rate, ci_low, ci_high,
    well_formed)."""
    import pandas as pd

    from .closed_loop import make_policy

    temperatures = DECOMPOSITION_TEMPERATURES if temperatures is None else temperatures
    policy = make_policy("hierarchical", run=run, constrained=constrained, name=name)
    rows = []
    for task in tasks:
        items = knowledge_items(task, trials, seed, image_size)
        for setting, temp in temperatures.items():
            policy.sampling = dataclasses.replace(PAPER_SAMPLING, subtask_out=float(temp))
            rows.append(decomposition_row(policy, task, items, name, setting=setting, temperature=float(temp))[0])
    return pd.DataFrame(rows).rename(columns={"successes": "decomposed"})


def transfer_ladder(
    runs: dict,
    tasks: Sequence[str] = OOD_TASKS,
    trials: int = 30,
    seed: int = 0,
    base: str = "micro",
    episodes=None,
    closed_loop_trials: int | None = None,
    batch_size: int = 16,
    image_size: int = IMAGE_SIZE,
    max_steps: int | None = None,
    sampling: Sampling = PAPER_SAMPLING,
    samplings: dict | None = None,
    progress: bool = True,
):
    """The five links (``STAGES``) for each out-of-distribution task and each planning policy.

    Args:
        runs: policy name -> fine-tuning run folder of a hierarchical policy (e.g.
            ``{'VLM2VLA': 'data_samples/policies/vlm2vla'}``).
        trials: trials per task (x3 for the multilingual task), as the suite runs them.
        base: the base model (``loader.load``) for 'base knows'.
        episodes: the suite's rows (``closed_loop.run_suite``) holding each policy's deployed episodes
            on these tasks, under the same names; None runs them here (link 5).
        closed_loop_trials: trials for the closed-loop links (default ``trials``).
        batch_size: episodes stepped in lockstep (``closed_loop.run_lockstep``).
        sampling: the policies' decoding (the paper's, App. C.4); ``samplings`` maps a policy's name
            to its own (the ECoT-style baseline decodes greedily).
    Returns:
        ``pandas.DataFrame``: task, policy, stage, n, successes, rate, ci_low, ci_high (and
        ``well_formed`` on the 'decomposes' rows). The base's row has policy 'base'.
    """
    import functools

    import pandas as pd
    from tqdm.auto import tqdm

    from ..models.loader import load
    from ..models.world import exact_match
    from ..policy.verifiers import OracleVerifier
    from ..training.runs import load_run
    from .closed_loop import make_policy, run_suite
    from .diagnose import OracleSubtasks

    closed_loop_trials = trials if closed_loop_trials is None else closed_loop_trials
    items = {t: knowledge_items(t, trials, seed, image_size) for t in tasks}
    rows = []
    bar = tqdm(total=len(runs) * 4 + 1, desc="transfer ladder", disable=not progress)
    model, processor = load(base)
    for t in tasks:
        rows.append(
            _rate_row(
                t,
                "base",
                "base knows",
                [exact_match(a, it["answer"]) for a, it in zip(answer_items(model, processor, items[t]), items[t])],
            )
        )
    bar.update(1)
    for name, run in runs.items():
        mine_sampling = (samplings or {}).get(name, sampling)
        model, processor, _ = load_run(run, merge=True)
        for t in tasks:
            answers = answer_items(model, processor, items[t])
            rows.append(
                _rate_row(t, name, "policy keeps", [exact_match(a, it["answer"]) for a, it in zip(answers, items[t])])
            )
        bar.update(1)
        policy = make_policy("hierarchical", run=run, constrained=True, name=name, sampling=mine_sampling)
        for t in tasks:
            rows.append(decomposition_row(policy, t, items[t], name)[0])
        bar.update(1)
        oracle = functools.partial(
            make_policy,
            "hierarchical",
            run=str(run),
            constrained=True,
            verifier=OracleVerifier(),
            sampling=mine_sampling,
            subtask_oracle=OracleSubtasks(),
        )
        given = run_suite(
            {name: oracle},
            tasks,
            trials=closed_loop_trials,
            seed=seed,
            batch_size=batch_size,
            image_size=image_size,
            max_steps=max_steps,
            progress=False,
        )
        for t in tasks:
            rows.append(_rate_row(t, name, "acts given the decomposition", list(given[given.task == t]["success"])))
        bar.update(1)
        mine = episodes[episodes.policy == name] if episodes is not None else None
        if mine is None or not set(tasks) <= set(mine.task):
            deployed = functools.partial(
                make_policy,
                "hierarchical",
                run=str(run),
                constrained=True,
                verifier=OracleVerifier(),
                sampling=mine_sampling,
            )
            mine = run_suite(
                {name: deployed},
                tasks,
                trials=closed_loop_trials,
                seed=seed,
                batch_size=batch_size,
                image_size=image_size,
                max_steps=max_steps,
                progress=False,
            )
        for t in tasks:
            rows.append(_rate_row(t, name, "acts", list(mine[mine.task == t]["success"])))
        bar.update(1)
    bar.close()
    return pd.DataFrame(rows)


def ladder_verdict(table) -> dict:
    """Per task and policy: the first link whose rate falls below half the link before it (or below
    0.05 from a start at or above it), i.e. where the chain breaks; None when it holds."""
    out = {}
    base = {r.task: r.rate for r in table[table.policy == "base"].itertuples()}
    for (task, pol), g in table[table.policy != "base"].groupby(["task", "policy"], sort=False):
        rates = [("base knows", base.get(task, float("nan")))] + [
            (s, float(g[g.stage == s].rate.iloc[0])) for s in STAGES[1:] if s in set(g.stage)
        ]
        broken = None
        for (_, before), (stage, now) in zip(rates, rates[1:]):
            if before > 0 and (now < before / 2 or (now < 0.05 <= before)):
                broken = stage
                break
        out[task, pol] = broken
    return out
