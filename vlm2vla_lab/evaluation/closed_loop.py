"""Closed-loop evaluation on the paper's five tasks (Sec. 4.2, App. C.1, C.3, C.6).

``run_suite(policies, tasks, trials, seed)`` runs every policy on every task, episode i seeded
``seed + i`` (the task's initial conditions cycle with i, App. C.1), and returns one row per episode.
Rows are appended to a JSON-lines file as they finish, so an interrupted suite resumes where it
stopped; ``workers > 1`` runs episodes in parallel processes (each policy is then given as a
picklable factory, e.g. ``functools.partial(make_policy, 'hierarchical', run=...)``).

Policies by name: ``make_policy`` builds one from a run folder, ``resolve_policy`` from a shipped
name (notebook 05's whole suite is ``teaching.notebook_runs.suite_policies``). The rows' tables (Fig. 6-7, App. C.6) are in
``evaluation.tables``.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterable
from pathlib import Path

from ..core.errors import SettingsMismatch
from ..core.storage import append_jsonl, read_jsonl, rewrite_jsonl
from ..sim.scene import IMAGE_SIZE
from ..sim.tasks import TASKS, get_task
from ..training.recipes import is_run_folder, shipped_policies
from ..training.runs import run_config

TASK_NAMES = tuple(TASKS)
#: App. C.1: 30 roll-outs per task; the multilingual task has 30 per language (90 in all).
TRIALS_PER_LANGUAGE = 3


def trials_for(task: str, trials: int) -> int:
    return trials * TRIALS_PER_LANGUAGE if task == "pick_up_carrot_multilingual" else trials


# --- App. C.3 ----------------------------------------------------------------------------------


# --- policies by name (picklable factories for worker processes) ------------------------------


def make_policy(kind: str, run: str | os.PathLike | None = None, **kw):
    """A policy: ``kind`` 'hierarchical' or 'reactive' (from a fine-tuning run folder), 'expert' or 'random'.
    Extra keywords go to the policy (e.g. ``constrained=True``, ``verifier=OracleVerifier()``, ``name=``);
    a hierarchical policy given oracle stages (``subtask_oracle=`` ...) is ``diagnose.OracleStagesPolicy``."""
    from ..policy import policies as P

    if kind == "expert":
        return P.ExpertPolicy()
    if kind == "random":
        return P.RandomPolicy()
    if kind not in ("hierarchical", "reactive"):
        raise ValueError(f"kind must be hierarchical, reactive, expert or random, got {kind!r}")
    if run is None:
        raise ValueError(f"a {kind} policy needs a fine-tuning run folder (training.finetune.finetune's result)")
    from ..training.runs import load_run

    model, processor, codec = load_run(
        run, merge=True
    )  # a LoRA adapter folded into its base: the same policy, generated faster
    representation = "tokens" if codec is not None else "language"
    cls = P.HierarchicalPolicy if kind == "hierarchical" else P.ReactivePolicy
    if kind == "hierarchical" and {"subtask_oracle", "plan_oracle", "chunk_oracle"} & set(kw):
        from .diagnose import OracleStagesPolicy as cls  # the policy diagnostic's oracle stages
    return cls(model, processor, representation=representation, codec=codec, **kw)


#: Decoding of the shipped policies that do not decode as the paper's VLM2VLA does (App. C.4): the
#: OpenVLA- and ECoT-style baselines decode greedily (Sec. 4.2), by name.
POLICY_SAMPLING = {"openvla-style": "greedy", "ecot-style": "greedy"}


def policy_run(spec: str | os.PathLike, root: str | os.PathLike | None = None, extra=()) -> Path:
    """The run folder of a shipped policy's name (``shipped_policies``) or of a run folder.

    Raises:
        UnknownName: neither (the message lists the shipped names, and ``extra`` other valid names).
    """
    from ..core.errors import UnknownName

    shipped = shipped_policies(root)
    run = shipped.get(str(spec)) or Path(spec).expanduser()
    if not is_run_folder(run):
        known = ", ".join([*extra, *shipped]) or "none shipped"
        raise UnknownName(
            f"{str(spec)!r} is neither a policy name ({known}) nor a finished fine-tuning run folder (config.json and adapter/ or model/)"
        )
    return run


def resolve_policy(
    spec: str | os.PathLike, kind: str | None = None, constrained: bool = True, root: str | os.PathLike | None = None
):
    """``(name, factory)`` for a policy given by name: 'expert', 'random', a shipped policy's name
    (``shipped_policies``) or a fine-tuning run folder. ``kind`` ('hierarchical' or 'reactive')
    defaults to what the run was trained for (a run on ``reactive`` rows is reactive). The
    hierarchical policy's verifier is the simulator's oracle, as in notebook 05.

    Raises:
        UnknownName: neither a known name nor a run folder.
    """

    from ..policy.verifiers import OracleVerifier

    spec = str(spec)
    if spec in ("expert", "random"):
        return spec, functools.partial(make_policy, spec)
    shipped = shipped_policies(root)
    run = policy_run(spec, root, extra=("expert", "random"))
    config = run_config(run, needs_base=(run / "adapter").exists())  # a faulty run fails before any episode
    if kind is None:
        kinds = config.get("kinds", ())
        kind = "reactive" if list(kinds) == ["reactive"] else "hierarchical"
    extra = {"verifier": OracleVerifier()} if kind == "hierarchical" else {}
    if POLICY_SAMPLING.get(run.name) == "greedy":
        from ..policy.generation import GREEDY

        extra["sampling"] = GREEDY
    return run.name if spec not in shipped else spec, functools.partial(
        make_policy, kind, run=str(run), constrained=constrained, **extra
    )


# --- the harness -------------------------------------------------------------------------------

_WORKER_POLICIES: dict = {}


def as_policy(spec):
    """A ``Policy``: ``spec`` itself, or what its factory (e.g. ``make_policy``'s partial) makes."""
    from ..policy.policies import Policy

    return spec if isinstance(spec, Policy) else spec()


def _open_episode(task: str, trial: int, seed: int, image_size: int, max_steps: int | None):
    from ..sim.env import KitchenEnv

    env = KitchenEnv(task, image_size=image_size, max_steps=max_steps)
    try:
        obs, info = env.reset(seed=seed, options={"trial": trial})
    except BaseException:
        env.close()
        raise
    return env, obs, info


def _episode_row(policy, env, log, seed: int, trial: int, image_size: int, max_steps: int | None, record: bool) -> dict:
    trial_obj, ep, t = env.trial, env.episode, env.task
    plan = log.plan_text if policy.planning else None
    row = {
        "task": t.name,
        "policy": policy.name,
        "seed": seed,
        "trial": trial,
        "variant": trial_obj.variant,
        "target": trial_obj.target,
        "instruction": trial_obj.instruction,
        "score": float(t.score(ep, plan)),
        "success": bool(t.success(ep)),
        "planning": bool(policy.planning),
        "plan_text": plan,
        "subtasks": list(log.subtasks),
        "subtask_retries": log.subtask_retries,
        "cycles": len(log.cycles),
        "steps": int(ep.steps),
        "retries": int(sum(c.retries for c in log.cycles)),
        "fallbacks": int(sum(c.fallback for c in log.cycles)),
        "constrained": bool(getattr(policy, "constrained", False)),
        "cycle_log": [
            {k: v for k, v in vars(c).items() if k != "actions"} | {"n_actions": len(c.actions)} for c in log.cycles
        ],
        "image_size": int(image_size),
        "max_steps": max_steps,
    }
    if record:
        row["frames"], row["overlays"] = log.frames, log.overlays
    return row


def rollout(policy, env, obs, info, seed: int = 0, record: bool = False):
    """One episode as the paper runs it (App. C.4), the harness stepping the environment: the
    policy's ``EpisodeLog``, with the frames and their captions if ``record``.

    The policy (LeRobot's shape) is reset with the episode's seed; each step it is given the
    observation and the simulator's info and returns an action. A hierarchical policy predicts the
    subtasks once from o_0 and the instruction, then per inference cycle a motion plan and an action
    chunk, whose actions it returns one by one; when the chunk has run, the verifier (App. C.5)
    judges the subtask on the current observation and the policy advances or retries. The episode
    ends when the policy is done (every subtask), when the task succeeds, or at the step budget. The
    scripted expert steps the simulator itself (its own ``run_episode``)."""
    import numpy as np

    if not policy.selects_actions:
        return policy.run_episode(env, obs, info, seed=seed, record=record)
    policy.reset(seed, env.task.in_distribution, env)
    frames, overlays = ([obs["image"]], [("", "", None)]) if record else (None, None)
    while True:
        action = policy.select_action(obs, info)
        if action is None:  # every subtask done
            break
        obs, _, terminated, truncated, info = env.step(np.asarray(action, float))
        if record:
            frames.append(obs["image"])
            overlays.append((*policy.caption, [round(float(v), 3) for v in action]))
        if terminated or truncated:  # the task succeeded, or the step budget ran out
            break
    log = policy.finish(obs, info)
    log.frames, log.overlays = frames, overlays
    return log


def run_episode(
    policy,
    task: str,
    trial: int,
    seed: int,
    image_size: int = IMAGE_SIZE,
    record: bool = False,
    max_steps: int | None = None,
) -> dict:
    """One episode of ``policy`` on ``task`` (episode ``trial``, seeded ``seed``): its row, and with
    ``record`` the frames and overlays under ``'frames'`` / ``'overlays'``. ``max_steps`` overrides
    the task's step budget (App. C.1's tasks: 50 to 150 steps)."""
    env, obs, info = _open_episode(task, trial, seed, image_size, max_steps)
    try:
        log = rollout(policy, env, obs, info, seed=seed, record=record)
        return _episode_row(policy, env, log, seed, trial, image_size, max_steps, record)
    finally:
        env.close()


def run_lockstep(
    policy,
    jobs,
    image_size: int = IMAGE_SIZE,
    max_steps: int | None = None,
    record: bool = False,
    width: int | None = None,
):
    """Episodes of one policy stepped together: ``jobs`` is a list of ``(task, trial, seed)``; at most
    ``width`` run at once (None: all), and a finished episode's place goes to the next job. Each
    round, every running episode's pending generation (``policies.Policy.episode``) is gathered, the
    requests of one kind (``GenRequest.batch_key``: the same stage, grammar and temperature) are
    generated in one batched call, and each episode is sent its text and runs on to its next request
    (``generation.lockstep``). Yields each episode's row (as ``run_episode`` makes it) as it ends, in the
    order they end.

    Same prompts and per-episode seeds as ``run_episode``; under greedy decoding the rows are the
    same, sampled ones are drawn from one stream per batch (``Generator.batch``). A policy that does
    not generate (expert, random) runs its episodes one after another."""
    from ..policy.generation import lockstep

    envs: dict = {}

    def episodes():
        for k, (task, trial, seed) in enumerate(jobs):
            env, obs, info = _open_episode(task, trial, seed, image_size, max_steps)
            envs[k] = (env, trial, seed)
            yield k, policy.episode(env, obs, info, seed=seed, record=record)

    try:
        for k, log in lockstep(getattr(policy, "generate", None), episodes(), width):
            env, trial, seed = envs.pop(k)
            try:
                yield _episode_row(policy, env, log, seed, trial, image_size, max_steps, record)
            finally:
                env.close()
    finally:
        for env, *_ in envs.values():
            env.close()


def _worker_run(name, spec, task, trial, seed, image_size, max_steps):
    import torch

    torch.set_num_threads(1)
    if name not in _WORKER_POLICIES:
        _WORKER_POLICIES[name] = as_policy(spec)
    pol = _WORKER_POLICIES[name]
    pol.name = name
    return run_episode(pol, task, trial, seed, image_size, max_steps=max_steps)


def policy_fingerprint(spec) -> str | None:
    """A short hash of what a policy spec is, so that cached episode rows are reused only for the
    same policy: for a ``make_policy`` factory, its arguments and its run folder's config, codec and
    weights; for a ``Policy`` object, its ``fingerprint`` attribute (the model policies hash their settings
    and weights; None, as for a policy without one: rows reused by name)."""
    from ..core.fingerprint import fingerprint
    from ..policy.policies import grammar_setting

    if not hasattr(spec, "func"):
        return getattr(spec, "fingerprint", None)
    kw = dict(spec.keywords or {})
    run = kw.pop("run", None)
    settings = sorted([(k, repr(v)) for k, v in kw.items()] + grammar_setting(kw.get("constrained", False)))
    files = ()
    if run is not None:
        run = Path(run)
        names = ("config.json", "codec.json", "adapter/adapter_model.safetensors", "model/model.safetensors")
        files = [(name, (run / name).read_bytes()) for name in names if (run / name).exists()]
    return fingerprint((getattr(spec.func, "__name__", ""), spec.args, settings), files)


def _check_rows(path: Path, rows: list[dict], image_size: int, max_steps: int | None) -> None:
    """Refuse to reuse rows made with another camera resolution or step budget (``SettingsMismatch``).
    Rows written before these settings were recorded carry neither and are reused as they are."""
    for r in rows:
        for key, value in (("image_size", image_size), ("max_steps", max_steps)):
            if key in r and r[key] != value:
                raise SettingsMismatch(
                    f"{path} holds episodes run with {key}={r[key]!r} ({r['policy']}, {r['task']}, seed {r['seed']}); "
                    f"this suite asks for {key}={value!r}; use the same settings, another out file, or delete it"
                )


def run_suite(
    policies: dict,
    tasks: Iterable[str] = TASK_NAMES,
    trials: int = 30,
    seed: int = 0,
    workers: int = 1,
    out: str | os.PathLike | None = None,
    image_size: int = IMAGE_SIZE,
    max_steps: int | None = None,
    progress: bool = True,
    batch_size: int = 1,
):
    """Every policy on every task; one row per episode (``pandas.DataFrame``).

    Args:
        policies: name -> a ``Policy`` or a zero-argument factory returning one (factories must be
            picklable when ``workers > 1``: ``functools.partial(make_policy, ...)``).
        tasks: task names (default: the paper's five).
        trials: episodes per task (the multilingual task runs ``3 x trials``, one third per language).
        seed: episode i of a task is seeded ``seed + i``.
        workers: parallel processes (1: in this process). They are spawned, so a script that
            calls ``run_suite`` with ``workers > 1`` must guard its entry point with
            ``if __name__ == '__main__':`` (notebooks need nothing).
        out: a ``.jsonl`` file the rows are appended to as they finish; rows already there are
            reused, so an interrupted suite resumes (a row is reused only for the same policy:
            ``policy_fingerprint``; rows of a retrained policy are run again).
        image_size: camera resolution (the micro model's D_lan is rendered at 64 px).
        max_steps: a step budget for every episode instead of each task's own (for quick runs).
        batch_size: episodes of one policy stepped in lockstep, their generations batched
            (``run_lockstep``: a finished episode's place goes to the next; 1: one episode at a time). Greedy policies give the same rows either
            way; sampled ones the same rates within sampling noise. Not with ``workers > 1``.
    Returns:
        DataFrame columns: task, policy, seed, trial, variant, target, instruction, score, success,
        planning, plan_text, subtasks, subtask_retries, cycles, steps, retries, fallbacks,
        constrained, cycle_log, image_size, max_steps, fingerprint, batch_size (rows cached
        before it was recorded lack it: they ran one at a time).
    """
    import pandas as pd
    from tqdm.auto import tqdm

    tasks = [get_task(t).name for t in tasks]
    # trial-major order, so that a suite stopped early has covered every policy and task alike
    most = max(trials_for(t, trials) for t in tasks)
    jobs = [
        (name, task, i, seed + i)
        for i in range(most)
        for task in tasks
        if i < trials_for(task, trials)
        for name in policies
    ]
    path = Path(out) if out is not None else None
    fingerprints = {name: policy_fingerprint(spec) for name, spec in policies.items()}
    done = {}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        rows = read_jsonl(path)
        _check_rows(path, rows, image_size, max_steps)
        # rows of another policy under the same name (retrained, other weights) are dropped and run again
        rows = [r for r in rows if r["policy"] not in fingerprints or r.get("fingerprint") == fingerprints[r["policy"]]]
        done = {(r["policy"], r["task"], r["seed"]): r for r in rows}
        rewrite_jsonl(path, rows)  # without a last line cut short by a kill, nor stale rows
    todo = [j for j in jobs if (j[0], j[1], j[3]) not in done]
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="episodes", unit="ep", disable=not progress)

    def keep(row):
        row["fingerprint"] = fingerprints[row["policy"]]
        row["batch_size"] = int(
            batch_size
        )  # episodes in lockstep: a cycle's time includes the others' share of each batch
        done[row["policy"], row["task"], row["seed"]] = row
        if path is not None:
            append_jsonl(path, row)
        bar.update(1)

    if batch_size > 1 and workers > 1:
        raise ValueError("batch_size > 1 steps episodes in lockstep in this process; use it with workers=1")
    if batch_size > 1:
        for name in policies:
            mine = [(task, trial, s) for n, task, trial, s in todo if n == name]
            if not mine:
                continue
            pol = as_policy(policies[name])
            pol.name = name
            for row in run_lockstep(pol, mine, image_size, max_steps, width=batch_size):
                keep(row)
    elif workers <= 1:
        built = {}
        for name, task, trial, s in todo:
            if name not in built:
                built[name] = as_policy(policies[name])
                built[name].name = name
            keep(run_episode(built[name], task, trial, s, image_size, max_steps=max_steps))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [
                pool.submit(_worker_run, name, policies[name], task, trial, s, image_size, max_steps)
                for name, task, trial, s in todo
            ]
            for f in as_completed(futures):
                keep(f.result())
    bar.close()
    order = {name: k for k, name in enumerate(policies)}
    jobs.sort(key=lambda j: (order[j[0]], tasks.index(j[1]), j[2]))  # rows grouped by policy, then task, then trial
    return pd.DataFrame([done[j[0], j[1], j[3]] for j in jobs])


# --- tables ------------------------------------------------------------------------------------


# --- the rollout viewer --------------------------------------------------------------------------


# --- retention against success -----------------------------------------------------------------


#: The out-of-distribution tasks of Fig. 6 (App. C.1).


# --- lockstep speed ----------------------------------------------------------------------------


def lockstep_speed(
    policy,
    tasks: Iterable[str],
    trials: int = 1,
    seed: int = 2000,
    batch_sizes=(1, 4, 8, 16),
    name: str = "policy",
    max_steps: int | None = None,
    image_size: int = IMAGE_SIZE,
):
    """Episodes per second of ``policy`` (a ``Policy``) one at a time and in lockstep: the same tasks,
    trials and seeds at every batch size (``run_suite(batch_size=...)``), timed after a warm-up
    episode. Returns ``(table, suites)``: a ``pandas.DataFrame`` with policy, batch_size, episodes,
    seconds, episodes_per_s, speedup (over the first batch size), success, mean_score; and the
    suite's rows per batch size (to check that they agree)."""
    import time

    import pandas as pd

    run_suite(
        {name: policy},
        [next(iter(tasks))],
        trials=1,
        seed=seed + 10_000,
        batch_size=2,
        progress=False,
        max_steps=max_steps,
        image_size=image_size,
    )  # grammar masks and caches
    rows, suites = [], {}
    for b in batch_sizes:
        t0 = time.perf_counter()
        df = run_suite(
            {name: policy},
            tasks,
            trials=trials,
            seed=seed,
            batch_size=b,
            progress=False,
            max_steps=max_steps,
            image_size=image_size,
        )
        sec = time.perf_counter() - t0
        suites[b] = df
        rows.append(
            {
                "policy": name,
                "batch_size": int(b),
                "episodes": len(df),
                "seconds": sec,
                "episodes_per_s": len(df) / sec,
                "success": float(df.success.mean()),
                "mean_score": float(df.score.mean()),
                "env_steps": int(df.steps.sum()),
            }
        )
    table = pd.DataFrame(rows)
    table["speedup"] = table["episodes_per_s"] / table["episodes_per_s"].iloc[0]
    return table, suites
