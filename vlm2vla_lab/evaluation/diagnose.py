"""The policy diagnostic: which stage of the hierarchical policy limits closed-loop success.

The policy's counterpart of the pretraining ladder (``ladder.py``). It answers two questions on
held-out episodes of each evaluation task (seeds from ``DIAGNOSTIC_SEED``, disjoint from the
training seeds, 100,000 and up, and from the evaluation seeds of notebook 05):

1. **Teacher-forced accuracy per stage.** The scripted expert runs each episode; the rule
   annotator relabels its demonstration as D_lan would (with the task's English instruction). Then,
   on the expert's own states, each stage is asked for its output given the true inputs of that
   stage:

   - *subtasks*: o_0 and the task's instruction -> the subtask list, scored exact (case-insensitive)
     and as a correct prefix (the share of true steps matched in order before the first mismatch),
     and whether it parsed;
   - for each stage also ``*_p``: the probability the model gives each token of the *true* output
     (geometric mean, teacher-forced): how sure it is, whatever it samples;
   - *motion plan*: o_i and the true l_i -> m_i; its primary directions against the expert's next
     displacement (the step's total, App. A.2's 2.5 cm rule, all three axes and per axis), and
     whether it names the same objects as the true plan;
   - *action chunk*: o_i, l_i and the true m_i -> the chunk; parse rate (first try), the error of its
     total displacement against the expert's step (cm), and its final gripper state.

2. **Closed-loop success with oracle stages swapped in** (a ladder of rungs): the policy as
   deployed; with the oracle's subtask list (``OracleSubtasks``: the relabeled expert demonstration
   of the same seed); with oracle subtasks and oracle motion plans (``OraclePlanner``: the plan the
   annotator would write for the displacement from the current state to the subtask's goal, as the
   expert defines it); and the expert itself. The drop between neighbouring rungs is what each
   stage costs; the largest names the limiting stage.

``policy_diagnostic(run)`` runs both and returns a ``PolicyDiagnostic`` (items, episodes, table,
verdict); ``vlm2vla-lab diagnose`` is its command line.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.actions import AXES, DIRECTION_THRESHOLD, direction_label
from ..policy.policies import HierarchicalPolicy
from ..sim.scene import IMAGE_SIZE
from ..sim.tasks import TASKS, get_task

#: First episode seed of the diagnostic: disjoint from training (100,000+) and from notebook 05's
#: evaluation seeds (0-89) and the unseen-seed evaluation (1,000+).
DIAGNOSTIC_SEED = 5000
#: The closed-loop rungs, from the policy as deployed to the expert.
RUNGS = ("policy", "oracle subtasks", "oracle subtasks + plans", "all stages oracle", "expert")
#: The stage whose oracle closes the gap between two neighbouring rungs ('harness': what the
#: hierarchical loop itself costs against the expert's own closed loop: cycles, verifier, step budget).
RUNG_STAGES = {
    ("policy", "oracle subtasks"): "subtasks",
    ("oracle subtasks", "oracle subtasks + plans"): "motion plans",
    ("oracle subtasks + plans", "all stages oracle"): "action chunks",
    ("all stages oracle", "expert"): "harness",
}
#: The summary table's columns, in order (teacher-forced metrics, then closed-loop success per rung).
METRICS = (
    "subtasks_parsed",
    "subtasks_exact",
    "subtasks_prefix",
    "subtasks_p",
    "plan_direction",
    "plan_axis",
    "plan_objects",
    "plan_p",
    "chunk_parsed",
    "chunk_error_cm",
    "chunk_gripper",
    "chunk_p",
)


def _geomean_p(logps) -> float:
    """exp(mean log p): the typical probability the model gives each token of the true output."""
    return float(np.exp(np.mean(logps))) if len(logps) else float("nan")


# --- the oracles ---------------------------------------------------------------------------------


def english_instruction(trial) -> str:
    """The instruction in the robot data's English that the trial's plan carries out (what an
    annotator is given for the oracle's subtask list): the instruction itself for an English task;
    'pick up the carrot' for the multilingual one, 'pick up the eggplant' for the item above a picture."""
    parts, plan = [], list(trial.plan)
    from ..sim.scene import CONTAINERS

    i = 0
    while i < len(plan):
        prim = plan[i]
        if prim[0] == "pick" and i + 1 < len(plan) and plan[i + 1][0] == "place" and plan[i + 1][1] == prim[1]:
            cont = plan[i + 1][2]
            parts.append(f"put the {prim[1]} {CONTAINERS[cont].preposition} the {cont}")
            i += 2
            continue
        parts.append(
            f"pick up the {prim[1]}"
            if prim[0] == "pick"
            else f"put the {prim[1]} {CONTAINERS[prim[2]].preposition} the {prim[2]}"
        )
        i += 1
    text = ", then ".join(parts)
    from ..data.annotators import instruction_parts

    own = instruction_parts(trial.instruction)
    ours = instruction_parts(text)
    same = [(o.lower(), (t or "").lower()) for o, t, _ in own] == [(o.lower(), (t or "").lower()) for o, t, _ in ours]
    return trial.instruction if same else text


def expert_demo(task, seed: int, trial: int, image_size: int = IMAGE_SIZE, annotator=None):
    """``(trajectory, annotated)``: the expert's episode of ``task`` (seed, trial) and its relabeling
    by ``annotator`` (default: rules) with the English instruction (``english_instruction``)."""
    import dataclasses

    from ..data.relabel import annotate_trajectory
    from ..sim.env import KitchenEnv
    from ..sim.expert import run_expert

    env = KitchenEnv(get_task(task), image_size=image_size)
    try:
        traj = run_expert(env, seed=seed, trial=trial)
        english = dataclasses.replace(traj, instruction=english_instruction(env.trial))
    finally:
        env.close()
    return traj, annotate_trajectory(english, annotator or _rule())


def _rule():
    from ..data.annotators import RuleAnnotator

    return RuleAnnotator()


class OracleSubtasks:
    """The oracle's subtask list for an episode: the relabeled expert demonstration of the same task,
    seed and trial (``expert_demo``), cached per episode. Called by ``OracleStagesPolicy`` with the
    environment it runs in."""

    def __init__(self, annotator=None):
        self.annotator = annotator
        self._cache: dict = {}

    def __call__(self, env) -> list[str]:
        key = (env.task.name, env.episode.seed, env.trial_index, env.image_size)
        if key not in self._cache:
            _, annotated = expert_demo(env.task, env.episode.seed, env.trial_index, env.image_size, self.annotator)
            self._cache[key] = [s.step_description for s in annotated.steps]
        return list(self._cache[key])


def subtask_goal(subtask: str, obs: dict, info: dict, gripper: float = 1.0) -> list[float]:
    """``[dx, dy, dz, gripper]``: the displacement from the current grasp point to where the expert
    ends ``subtask`` (``sim.expert``'s waypoints), and the gripper state at its end."""
    from ..policy.verifiers import subtask_targets
    from ..sim.expert import CARRY, HOVER, drop_height, grasp_height

    s = subtask.lower()
    ee = np.asarray(obs["ee_pos"], float)
    obj, cont = subtask_targets(subtask)

    def to(x, y, z, g):
        return [float(x - ee[0]), float(y - ee[1]), float(z - ee[2]), float(g)]

    if "retract" in s:
        return to(ee[0] - 0.03, ee[1], HOVER + 0.03, 1.0)
    if obj is None or obj not in info["objects"]:
        return [0.0, 0.0, 0.0, float(gripper)]
    p = np.asarray(info["objects"][obj], float)
    if "release" in s:
        return [0.0, 0.0, 0.0, 1.0]
    if "grasp" in s:
        return to(p[0], p[1], ee[2], 0.0)
    if "lift" in s:
        return to(ee[0], ee[1], CARRY, 0.0)
    if cont is not None and cont in info["containers"]:
        cx, cy = info["containers"][cont]
        return to(cx, cy, drop_height(cont) if "lower" in s else CARRY, 0.0)
    if "above" in s:
        return to(p[0], p[1], max(HOVER, ee[2]), 1.0)
    return to(p[0], p[1], grasp_height(obj, p[2]), 1.0)


def oracle_chunk(subtask: str, obs: dict, info: dict, gripper: float) -> list[list[float]]:
    """The oracle's action chunk: one merged action to the subtask's goal (``subtask_goal``)."""
    return [subtask_goal(subtask, obs, info, gripper)]


class OraclePlanner:
    """The oracle's motion plan for the current subtask: what the rule annotator writes
    (``RuleAnnotator.motion_plan``) for the displacement from the current state to the subtask's goal
    (``subtask_goal``). Called by ``OracleStagesPolicy`` once per cycle."""

    def __init__(self, annotator=None):
        self.annotator = annotator or _rule()

    def __call__(self, subtask: str, obs: dict, info: dict, subtasks: Sequence[str], gripper: float) -> str:
        from ..core.errors import UserInputError

        goal = subtask_goal(subtask, obs, info, gripper)
        english = english_instruction(info["trial"])
        try:
            return self.annotator.motion_plan(subtask, [goal], gripper, english, subtasks)
        except UserInputError:  # a subtask name the annotator never writes: describe the motion alone
            from ..core.actions import describe_motion

            return describe_motion([goal], gripper)


class OracleStagesPolicy(HierarchicalPolicy):
    """The hierarchical policy with the oracles given in place of its stages, the model's elsewhere
    (the rungs of ``rung_policies``); the other arguments are ``HierarchicalPolicy``'s.

    Args:
        subtask_oracle: ``f(env) -> list of subtasks`` used instead of the model's list
            (``OracleSubtasks``).
        plan_oracle: ``f(subtask, obs, info, subtasks, gripper) -> motion plan`` used instead of the
            model's plan in every cycle (``OraclePlanner``).
        chunk_oracle: ``f(subtask, obs, info, gripper) -> action chunk`` used instead of the model's
            chunk (``oracle_chunk``: with both oracles above, the harness's own ceiling).
    """

    def __init__(self, *args, subtask_oracle=None, plan_oracle=None, chunk_oracle=None, **kw):
        super().__init__(*args, **kw)
        self.subtask_oracle, self.plan_oracle, self.chunk_oracle = subtask_oracle, plan_oracle, chunk_oracle

    def _subtasks(self, env, obs, info, next_seed, in_distribution):
        if self.subtask_oracle is None:
            return (yield from super()._subtasks(env, obs, info, next_seed, in_distribution))
        subtasks = list(self.subtask_oracle(env))
        return subtasks, 0, repr(subtasks)

    def _given_plan_and_chunk(self, subtasks, i, obs, info, gripper):
        s = subtasks[i]
        plan = self.plan_oracle(s, obs, info, subtasks, gripper) if self.plan_oracle is not None else None
        chunk = self.chunk_oracle(s, obs, info, gripper) if self.chunk_oracle is not None else None
        return plan, chunk


# --- teacher-forced accuracy -----------------------------------------------------------------------

_PRIMARY = re.compile(r"Primarily (?P<words>.*?)(?: and slightly .*?)?\.", re.S)
_SIGNED_AXIS = re.compile(r"\((?P<sign>[+-])d(?P<axis>[xyz])\)")


def plan_directions(plan: str) -> dict[str, str]:
    """The primary direction per axis a motion plan states ('Primarily forward (+dx) and left
    (+dy)...' -> {'x': 'forward', 'y': 'left', 'z': 'none'}), in ``direction_label``'s words."""
    from ..core.actions import AXIS_WORDS

    out = dict.fromkeys(AXES, "none")
    m = _PRIMARY.search(plan or "")
    if m:
        for sm in _SIGNED_AXIS.finditer(m.group("words")):
            pos, neg = AXIS_WORDS[sm.group("axis")]
            out[sm.group("axis")] = pos if sm.group("sign") == "+" else neg
    return out


def _objects_named(text: str) -> set:
    from ..sim.scene import CARDS, CONTAINERS, OBJECTS

    return {n for n in (*OBJECTS, *CONTAINERS, *CARDS) if re.search(rf"\b{re.escape(n)}\b", text or "", re.I)}


def _prefix_share(pred: Sequence[str], true: Sequence[str]) -> float:
    k = 0
    for p, t in zip(pred, true):
        if p.strip().lower() != t.strip().lower():
            break
        k += 1
    return k / len(true) if true else float("nan")


def teacher_forced(policy, task, annotated, instruction: str, seed: int) -> list[dict]:
    """One row per stage item of one held-out expert episode (see the module docstring)."""
    from ..policy.generation import PolicyOutputError, parse_subtasks

    task = get_task(task)
    true = [s.step_description for s in annotated.steps]
    policy._calls = 0
    pred, _, raw = policy.predict_subtasks(annotated.observations[0], instruction, seed, task.in_distribution)
    try:
        parse_subtasks(raw)
        parsed = True
    except PolicyOutputError:
        parsed = False
    from ..core.prompts import ACTION_GENERATION_PROMPT, MOTION_PLANNING_PROMPT, SUBTASK_PROMPT
    from ..data.sft import action_target

    gen = policy.generate
    base = {"task": task.name, "seed": seed}
    rows = [
        {
            **base,
            "stage": "subtasks",
            "step": 0,
            "subtasks_parsed": float(parsed),
            "subtasks_exact": float([p.lower() for p in pred] == [t.lower() for t in true]),
            "subtasks_prefix": _prefix_share(pred, true),
            "subtasks_p": _geomean_p(
                gen.answer_logprobs(SUBTASK_PROMPT.format(task=instruction), [annotated.observations[0]], repr(true))
            ),
            "predicted": repr(pred),
            "expected": repr(true),
        }
    ]
    for i, step in enumerate(annotated.steps):
        o_i = annotated.observations[i]
        gripper = float(annotated.steps[i - 1].actions[-1][3] >= 0.5) if i else 1.0
        plan = policy.predict_plan(o_i, step.step_description, seed)
        said, want = plan_directions(plan), {a: direction_label(step.actions, a, DIRECTION_THRESHOLD) for a in AXES}
        rows.append(
            {
                **base,
                "stage": "motion",
                "step": i,
                "subtask": step.step_description,
                "plan_direction": float(said == want),
                "plan_axis": float(np.mean([said[a] == want[a] for a in AXES])),
                "plan_objects": float(_objects_named(plan) == _objects_named(step.motion_plan)),
                "plan_p": _geomean_p(
                    gen.answer_logprobs(
                        MOTION_PLANNING_PROMPT.format(subtask=step.step_description), [o_i], step.motion_plan
                    )
                ),
                "predicted": plan,
                "expected": step.motion_plan,
            }
        )
        actions, retries, fallback, _, raw_chunk = policy.predict_chunk(
            o_i, step.step_description, step.motion_plan, seed, gripper
        )
        got = np.asarray(actions, float)
        truth = np.asarray(step.actions, float)
        err = float(np.linalg.norm(got[:, :3].sum(0) - truth[:, :3].sum(0))) * 100
        rows.append(
            {
                **base,
                "stage": "action",
                "step": i,
                "subtask": step.step_description,
                "chunk_parsed": float(retries == 0 and not fallback),
                "chunk_error_cm": err,
                "chunk_gripper": float((got[-1, 3] >= 0.5) == (truth[-1, 3] >= 0.5)),
                "chunk_p": _geomean_p(
                    gen.answer_logprobs(
                        ACTION_GENERATION_PROMPT.format(subtask=step.step_description, reasoning=step.motion_plan),
                        [o_i],
                        action_target(step.actions, policy.representation, policy.codec),
                    )
                ),
                "predicted": raw_chunk,
                "expected": repr(np.round(truth[:, :3].sum(0), 3).tolist()),
            }
        )
    return rows


# --- the whole diagnostic ------------------------------------------------------------------------


@dataclass
class PolicyDiagnostic:
    """What ``policy_diagnostic`` measured.

    Attributes:
        items: one row per teacher-forced item (stage, task, seed, step, metric, prediction, truth).
        episodes: one row per closed-loop episode (task, rung, seed, trial, variant, success, score).
        table: one row per task: the mean of each teacher-forced metric, the success of each rung,
            and ``limiting``, the stage whose oracle gains the most success.
    """

    items: "object"
    episodes: "object"
    table: "object"

    @property
    def verdict(self) -> dict[str, str]:
        """task -> the stage that limits its success (``'none'`` when no oracle gains anything)."""
        return dict(zip(self.table["task"], self.table["limiting"]))

    def save(self, out_dir: str | os.PathLike, stem: str = "05_policy_diagnostic") -> list[Path]:
        """The table as ``<stem>.csv`` and the items and episodes beside it (written atomically)."""
        from ..core.storage import atomic_path

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = []
        for name, df in ((stem, self.table), (f"{stem}_items", self.items), (f"{stem}_episodes", self.episodes)):
            path = out / f"{name}.csv"
            with atomic_path(path) as tmp:
                df.to_csv(tmp, index=False)
            paths.append(path)
        return paths

    def chunks_by_step(self):
        """The teacher-forced action chunks by kind of step (``chunk_breakdown``)."""
        return chunk_breakdown(self.items)

    @classmethod
    def load(cls, out_dir: str | os.PathLike, stem: str = "05_policy_diagnostic") -> "PolicyDiagnostic":
        """What ``save`` wrote (``FileNotFoundError`` when it is not there)."""
        import pandas as pd

        out = Path(out_dir)
        return cls(*(pd.read_csv(out / f"{name}.csv") for name in (f"{stem}_items", f"{stem}_episodes", stem)))


def step_kind(subtask: str) -> str:
    """The kind of an annotator step, without its objects: the first word ('Grasp', 'Lift', 'Lower',
    'Release', 'Retract'), or for the three moves 'Move Above', 'Move Down' and 'Move to' (carrying
    an object to a container)."""
    words = str(subtask).split()
    if not words:
        return ""
    if words[0] == "Move" and len(words) > 1:
        return f"Move {words[1]}" if words[1] in ("Above", "Down") else "Move to"
    return words[0]


def chunk_breakdown(items):
    """Where the action chunks miss, by kind of step (``step_kind``: Move Above, Move Down, Lift, ...):
    per kind, the number of teacher-forced chunk items, the length of the predicted and of the expert
    step's total displacement (cm), the cosine between them (1: the right direction; 0 or below: the
    chunk goes elsewhere), the mean displacement error (cm), and ``blind_error_cm``: the error of a
    predictor that never looks at the image and always answers the mean expert displacement of the
    other items of the same kind (leave one out). A chunk model that uses the image beats it; one
    whose error is above it has not learned even the average step. ``items`` is
    ``PolicyDiagnostic.items``; unparsed predictions are left out."""
    import ast

    import numpy as np
    import pandas as pd

    rows = []
    for r in items[items["stage"] == "action"].itertuples():
        try:
            pred, true = (
                np.asarray(ast.literal_eval(r.predicted), float),
                np.asarray(ast.literal_eval(r.expected), float),
            )
        except (ValueError, SyntaxError):
            continue
        pred = pred[:, :3].sum(0) if pred.ndim == 2 else pred[:3]
        true = true[:, :3].sum(0) if true.ndim == 2 else true[:3]
        norm = np.linalg.norm(pred) * np.linalg.norm(true)
        rows.append(
            {
                "step": step_kind(r.subtask),
                "true": true,
                "predicted_cm": 100 * np.linalg.norm(pred),
                "expert_cm": 100 * np.linalg.norm(true),
                "cosine": float(pred @ true / norm) if norm > 0 else np.nan,
                "error_cm": 100 * float(np.linalg.norm(pred - true)),
            }
        )
    df = pd.DataFrame(rows, columns=["step", "true", "predicted_cm", "expert_cm", "cosine", "error_cm"])
    blind = np.full(len(df), np.nan)
    for _, idx in df.groupby("step", sort=False).groups.items():
        idx = np.asarray(list(idx))
        if len(idx) > 1:
            truths = np.stack(df.loc[idx, "true"].to_list())
            others = (truths.sum(0) - truths) / (len(idx) - 1)
            blind[idx] = 100 * np.linalg.norm(others - truths, axis=1)
    df["blind_error_cm"] = blind
    out = df.groupby("step", sort=False).agg(
        n=("error_cm", "size"),
        predicted_cm=("predicted_cm", "mean"),
        expert_cm=("expert_cm", "mean"),
        cosine=("cosine", "mean"),
        error_cm=("error_cm", "mean"),
        blind_error_cm=("blind_error_cm", "mean"),
    )
    return out.reset_index()


def limiting_stage(success: dict) -> str:
    """The stage whose oracle gains the most success (``success``: rung -> rate), 'none' if none gains."""
    gains = {
        stage: success[hi] - success[lo] for (lo, hi), stage in RUNG_STAGES.items() if lo in success and hi in success
    }
    if not gains or max(gains.values()) <= 0:
        return "none"
    return max(gains, key=gains.get)


def summarise(items, episodes):
    """The per-task table of ``PolicyDiagnostic`` from its items and episodes."""
    import pandas as pd

    rows = []
    # either part may be empty (``teacher=False``, ``rungs=()``): then it has no columns at all
    tasks = list(dict.fromkeys([*(items["task"] if len(items) else []), *(episodes["task"] if len(episodes) else [])]))
    for task in tasks:
        row = {"task": task}
        it = items[items.task == task] if len(items) else items
        for m in METRICS:
            vals = it[m].dropna() if m in it else []
            row[m] = float(np.mean(vals)) if len(vals) else float("nan")
        ep = episodes[episodes.task == task] if len(episodes) else episodes
        success = {}
        for rung in RUNGS:
            r = ep[ep.rung == rung] if len(ep) else ep
            if len(r):
                success[rung] = float(r.success.mean())
                row[f"success: {rung}"] = success[rung]
        row["episodes"] = int(ep.groupby("rung").size().max()) if len(ep) else 0  # per rung
        row["limiting"] = limiting_stage(success)
        rows.append(row)
    return pd.DataFrame(rows)


def rung_policies(policy_factory, annotator=None) -> dict:
    """The closed-loop rungs: name -> a policy. ``policy_factory(**kw)`` builds the hierarchical
    policy (``closed_loop.make_policy('hierarchical', run=...)`` with its keywords bound)."""
    from ..policy.policies import ExpertPolicy

    subtasks = OracleSubtasks(annotator)
    return {
        "policy": policy_factory(),
        "oracle subtasks": policy_factory(subtask_oracle=subtasks, name="oracle subtasks"),
        "oracle subtasks + plans": policy_factory(
            subtask_oracle=subtasks, plan_oracle=OraclePlanner(annotator), name="oracle subtasks + plans"
        ),
        "all stages oracle": policy_factory(
            subtask_oracle=subtasks,
            plan_oracle=OraclePlanner(annotator),
            chunk_oracle=oracle_chunk,
            name="all stages oracle",
        ),
        "expert": ExpertPolicy(),
    }


def policy_diagnostic(
    run: str | os.PathLike | None = None,
    tasks: Iterable[str] = tuple(TASKS),
    episodes: int = 8,
    seed: int = DIAGNOSTIC_SEED,
    image_size: int = IMAGE_SIZE,
    constrained: bool = True,
    sampling=None,
    rungs: Iterable[str] = RUNGS,
    teacher: bool = True,
    policy_factory=None,
    max_steps: int | None = None,
    progress: bool = True,
    work_dir: str | os.PathLike | None = None,
) -> PolicyDiagnostic:
    """Teacher-forced accuracy per stage and closed-loop success with oracle stages, on ``episodes``
    held-out episodes per task (episode i seeded ``seed + i``, trial i: App. C.1's layouts cycle).

    Args:
        run: a fine-tuning run folder (``finetune.finetune``'s result) of a hierarchical policy.
        tasks: evaluation task names (default: the paper's five).
        constrained, sampling: how the policy decodes (default: grammar-constrained, paper sampling);
            the verifier is the simulator's oracle, as in notebook 05.
        rungs: which closed-loop rungs to run (``RUNGS``); ``teacher=False`` skips the teacher-forced part.
        policy_factory: instead of ``run``, a callable ``f(**kw) -> OracleStagesPolicy`` (``kw``: the
            rung's oracles and name).
        max_steps: overrides each task's step budget (for quick runs).
        work_dir: a folder where each finished episode's rows are appended (``progress.jsonl``) as
            it finishes, so that an interrupted diagnostic resumes there; its settings are
            recorded (``diagnose.json``) and a rerun with others is refused.
    """

    import pandas as pd
    from tqdm.auto import tqdm

    from ..policy.generation import PAPER_SAMPLING
    from ..policy.verifiers import OracleVerifier
    from .closed_loop import run_episode

    if policy_factory is None:
        if run is None:
            raise ValueError("policy_diagnostic needs a run folder or a policy_factory")
        from ..training.runs import load_run

        model, processor, codec = load_run(run)

        def policy_factory(**kw):
            rep = "tokens" if codec is not None else "language"
            return OracleStagesPolicy(
                model,
                processor,
                representation=rep,
                codec=codec,
                sampling=sampling or PAPER_SAMPLING,
                verifier=OracleVerifier(),
                constrained=constrained,
                **kw,
            )

    tasks = [get_task(t).name for t in tasks]
    unknown = [r for r in rungs if r not in RUNGS]
    if unknown:
        from ..core.errors import UnknownName

        raise UnknownName(f"unknown rung(s) {unknown}; known: {', '.join(RUNGS)}")
    ladder = {k: v for k, v in rung_policies(policy_factory).items() if k in tuple(rungs)}
    teacher_policy = policy_factory() if teacher else None
    done: dict = {}
    log = None
    if work_dir is not None:
        from ..core.storage import append_jsonl, check_settings, read_jsonl, rewrite_jsonl

        log = Path(work_dir) / "progress.jsonl"
        log.parent.mkdir(parents=True, exist_ok=True)
        check_settings(
            log.parent,
            {
                "run": str(run) if run is not None else None,
                "image_size": image_size,
                "constrained": constrained,
                "sampling": repr(sampling or PAPER_SAMPLING),
                "max_steps": max_steps,
            },
            name="diagnose.json",
            what="a policy diagnostic",
        )
        kept = read_jsonl(log)
        rewrite_jsonl(log, kept)  # without a last line cut short by a kill
        done = {tuple(r["unit"]): r["rows"] for r in kept}
    units = [
        (task, i, kind)
        for task in tasks
        for i in range(episodes)
        for kind in (["teacher"] if teacher else []) + list(ladder)
    ]
    items, eps = [], []
    bar = tqdm(
        total=len(units),
        initial=sum(1 for u in units if (u[0], seed + u[1], u[2]) in done),
        desc="policy diagnostic",
        disable=not progress,
    )
    for task, i, kind in units:
        s = seed + i
        key = (task, s, kind)
        if key not in done:
            if kind == "teacher":
                traj, annotated = expert_demo(task, s, i, image_size)
                rows = teacher_forced(teacher_policy, task, annotated, traj.instruction, s)
            else:
                row = run_episode(ladder[kind], task, i, s, image_size=image_size, max_steps=max_steps)
                rows = [
                    {
                        "task": task,
                        "rung": kind,
                        "seed": s,
                        "trial": i,
                        "variant": row["variant"],
                        "success": row["success"],
                        "score": row["score"],
                        "steps": row["steps"],
                        "subtasks": repr(row["subtasks"]),
                    }
                ]
            if log is not None:
                append_jsonl(log, {"unit": list(key), "rows": rows})
            bar.update()
            done[key] = rows
        (items if kind == "teacher" else eps).extend(done[key])
    bar.close()
    items_df, eps_df = pd.DataFrame(items), pd.DataFrame(eps)
    return PolicyDiagnostic(items_df, eps_df, summarise(items_df, eps_df))
