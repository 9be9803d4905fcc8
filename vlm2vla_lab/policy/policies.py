"""Policies for the mini-kitchen: VLM2VLA's hierarchical policy (paper Eq. 1, Sec. 3.1 'Inference-Time
Procedure', App. C.4, C.5) and the baselines it is compared with (Sec. 4.2).

``HierarchicalPolicy`` runs an episode as the paper does: from the first observation o_0 and the
instruction L it predicts the list of subtasks once (App. C.4's subtask prompt) and keeps it fixed;
then, for the current subtask, an *inference cycle* predicts a motion plan (App. C.4's
motion-planning prompt) and an action chunk (App. C.4's action prompt, conditioned on the plan),
executes the chunk, and asks the verifier whether to advance to the next subtask or retry this one.
The episode ends when every subtask is done, when the task succeeds, or when its step budget ends.

Robustness, measured rather than assumed:

- output that does not parse (an action chunk, or the subtask list) is resampled up to
  ``max_retries`` times; every retry is counted in the cycle's record; after the last one the
  policy does something safe (a zero action that keeps the gripper as it is; a subtask list of the
  instruction alone) and the rollout goes on;
- ``constrained=True`` decodes under a grammar (``policy.constrained``), so a chunk or a list always
  parses;
- ``reuse_prefix=True`` encodes the shared prefix of the motion-planning and action prompts (the
  chat header and the image tokens) once per cycle and generates both answers from a copy of its
  key/value cache.

A policy has LeRobot's shape: ``reset(seed)`` starts an episode and ``select_action(obs, info)``
returns its next action, from a queue that the hierarchy fills one inference cycle at a time;
``finish(obs, info)`` closes the record. The harness steps the environment
(``evaluation.closed_loop.rollout``, a plain loop).

The same episode is also a generator (``Policy.episode``) that yields each generation it needs as a
``GenRequest`` and is sent the text back: ``drive`` runs one alone, ``lockstep`` runs many together
and generates the requests of one kind in one batched call (``Generator.batch``);
``closed_loop.run_suite(batch_size=...)`` evaluates that way (``policy.generation`` has the machinery).

Baselines in the same harness: ``ReactivePolicy`` (instruction and image straight to an action chunk,
trained with full fine-tuning like OpenVLA), ``HierarchicalPolicy(representation='tokens')``
(VLM2VLA-AT), ``ExpertPolicy`` (the scripted expert, an upper bound) and ``RandomPolicy`` (a lower
bound). The verifiers are in ``policy.verifiers``.
"""

from __future__ import annotations

import functools
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..core.actions import ActionParseError, TokenActionCodec, check_representation, parse_actions
from ..core.prompts import (
    ACTION_GENERATION_PROMPT,
    MOTION_PLANNING_PROMPT,
    REACTIVE_PROMPT,
    SUBTASK_PROMPT,
)
from .generation import (
    MAX_NEW_TOKENS,
    PAPER_SAMPLING,
    Generator,
    GenRequest,
    PolicyOutputError,
    Sampling,
    parse_subtasks,
    seed_stream,
)
from .verifiers import OracleVerifier, VerifierParseError

# --- parsing -----------------------------------------------------------------------------------


def expand_chunk(chunk, max_delta: float = 0.03) -> list[list[float]]:
    """Environment steps for a chunk of merged actions: an action larger than ``max_delta`` on an
    axis (merged actions reach 5 cm, App. A.2; the kitchen moves at most 3 cm a step) is split into
    equal steps that add up to it."""
    steps = []
    for row in chunk:
        xyz = np.asarray(row[:3], float)
        n = max(1, int(np.ceil(np.abs(xyz).max() / max_delta - 1e-9)))
        steps += [[*(xyz / n).tolist(), float(row[3])] for _ in range(n)]
    return steps


# --- generation ----------------------------------------------------------------------------------


# --- records -------------------------------------------------------------------------------------


@dataclass
class Cycle:
    """One inference cycle: the motion plan and action chunk for a subtask, and what came of them."""

    subtask: str
    plan: str
    actions: list
    cycle_s: float  # wall-clock seconds of motion plan + action chunk (App. C.6's cycle)
    motion_s: float
    action_s: float
    retries: int  # resamples of the action chunk because it did not parse
    fallback: bool  # every try failed: a zero action was executed
    steps: int = 0  # environment steps it took
    verified: bool | None = None  # the verifier's verdict (None: no verifier)
    oracle: bool | None = None  # the oracle's verdict, kept beside any other verifier's (None: not judgeable)
    error: str | None = None  # the last parse error when it retried


@dataclass
class EpisodeLog:
    """What a policy did in one episode (the harness adds the score)."""

    plan_text: str | None = None  # the planning text scored by App. C.1 / C.3 (None: not a planning policy)
    subtasks: list = field(default_factory=list)
    subtask_retries: int = 0
    cycles: list = field(default_factory=list)
    frames: list | None = None
    overlays: list | None = None  # per frame: (subtask, plan, action) shown by the rollout viewer


@dataclass
class _Episode:
    """One episode's progress under ``reset`` / ``select_action``: its seed stream, the record so far,
    the current subtask, its attempts, the gripper's last command and the current cycle's queue."""

    next_seed: Callable[[], int]
    in_distribution: bool = True
    env: object = None
    instruction: str = ""
    log: EpisodeLog | None = None
    i: int = 0
    attempts: int = 0
    gripper: float = 1.0
    cycle: Cycle | None = None
    before: dict | None = None
    queue: deque = field(default_factory=deque)


class Rollout:
    """Steps an environment for a policy, keeping frames and their captions when asked."""

    def __init__(self, env, obs, info, record: bool = False):
        self.env, self.obs, self.info = env, obs, info
        self.done = False
        self.record = record
        self.frames = [obs["image"]] if record else None
        self.overlays = [("", "", None)] if record else None

    def step(self, action, caption=("", "")) -> bool:
        """One environment step; False once the episode is over."""
        if self.done:
            return False
        self.obs, _, terminated, truncated, self.info = self.env.step(np.asarray(action, float))
        self.done = bool(terminated or truncated)
        if self.record:
            self.frames.append(self.obs["image"])
            self.overlays.append((caption[0], caption[1], [round(float(v), 3) for v in action]))
        return not self.done


# --- verifiers -----------------------------------------------------------------------------------


# --- policies ------------------------------------------------------------------------------------


class Policy:
    """The harness's interface: ``run_episode(env, obs, info, seed)`` returns an ``EpisodeLog``.

    A policy that generates text also offers ``episode(...)``: the same episode as a generator that
    yields each ``GenRequest`` and is sent back its text, so that ``closed_loop.run_suite`` can step many
    episodes in lockstep and generate for all of them in one batched call per round. The default
    ``episode`` asks for nothing and runs ``run_episode``."""

    name = "policy"
    planning = False  # scored with its plan text (App. C.1)
    constrained = False
    #: whether the policy offers LeRobot's shape: ``reset``, ``select_action`` and ``finish``, with the
    #: harness stepping the environment (``evaluation.closed_loop.rollout``)
    selects_actions = False

    def reset(self, seed: int = 0, in_distribution: bool = True, env=None) -> None:
        """Start an episode (LeRobot's ``reset``): ``seed`` seeds its generation calls,
        ``in_distribution`` picks the subtask temperature; ``env`` is read only by the policy
        diagnostic's subtask oracle."""
        raise NotImplementedError

    def select_action(self, obs: dict, info: dict) -> list[float] | None:
        """The next action (LeRobot's ``select_action``) given the observation and the simulator's
        ``info`` (its instruction; the oracle verifier's ground truth); None once the policy is done."""
        raise NotImplementedError

    def finish(self, obs: dict, info: dict) -> EpisodeLog:
        """The episode's record, its last cycle closed on the final observation."""
        raise NotImplementedError

    #: (subtask, plan) the current action comes from, the caption of a recorded frame
    caption = ("", "")

    def run_episode(self, env, obs, info, seed: int = 0, record: bool = False) -> EpisodeLog:
        raise NotImplementedError

    def episode(self, env, obs, info, seed: int = 0, record: bool = False):
        return self.run_episode(env, obs, info, seed=seed, record=record)
        yield  # a generator that asks for no generation


def grammar_setting(constrained: bool) -> list[tuple[str, str]]:
    """What a fingerprint adds for grammar-constrained decoding: the grammars' revision, since the
    language they accept is part of what the policy is."""
    if not constrained:
        return []
    from .constrained import GRAMMAR_REVISION

    return [("grammar_revision", repr(GRAMMAR_REVISION))]


class _ModelPolicy(Policy):
    def __init__(
        self,
        model,
        processor,
        representation="language",
        codec=None,
        sampling: Sampling = PAPER_SAMPLING,
        constrained: bool = False,
        max_retries: int = 2,
        reuse_prefix: bool = True,
        name: str | None = None,
        max_new_tokens: dict | None = None,
    ):
        check_representation(representation)
        if representation == "tokens" and codec is None:
            raise ValueError("representation='tokens' needs the run's codec (training.finetune.load_run returns it)")
        self.generate = Generator(model, processor)
        self.representation, self.codec = representation, codec if representation == "tokens" else None
        self.sampling, self.constrained, self.max_retries, self.reuse_prefix = (
            sampling,
            constrained,
            int(max_retries),
            reuse_prefix,
        )
        self.max_new_tokens = {**MAX_NEW_TOKENS, **(max_new_tokens or {})}
        if name:
            self.name = name
        self._calls = 0

    @functools.cached_property
    def fingerprint(self) -> str:
        """A short hash of what this policy is: its class, settings, codec, verifier and oracles (by
        type) and the model's weights. ``closed_loop.run_suite`` reuses a cached episode row only under the
        same one, so rows of another model under the same policy name are run again. Computed on first use."""
        import torch

        from ..core.fingerprint import fingerprint

        def describe(value):
            if value is None or isinstance(
                value, (bool, int, float, str, dict, tuple, list, Sampling, TokenActionCodec)
            ):
                return repr(value)
            return getattr(value, "__qualname__", type(value).__qualname__)  # a verifier or an oracle: what it is

        settings = sorted(
            (k, describe(v))
            for k, v in vars(self).items()
            if k not in ("generate", "_oracle", "_calls", "fingerprint", "_episode")
        )
        settings += grammar_setting(self.constrained)
        weights = (
            (key, tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
            for key, tensor in sorted(self.generate.model.state_dict().items())
        )
        return fingerprint((type(self).__name__, settings), weights)

    def _temperature(self, first: float, attempt: int) -> float:
        """A greedy stage resamples its retries at ``retry_temperature`` (greedy would repeat itself)."""
        return first if (attempt == 0 or first > 0) else self.sampling.retry_temperature

    def _seed(self, seed):
        self._calls += 1
        return seed * 100_003 + self._calls

    def drive(self, steps):
        """Run a generator of ``GenRequest``s (an ``episode``, a cycle) to its end, one generation at a
        time; requests marked ``share_prefix`` reuse the prefix cache of the images they share."""
        cache = None
        try:
            req = next(steps)
            while True:
                prefix = None
                if req.share_prefix and req.images:
                    if cache is None or cache[0] is not req.images[0]:
                        cache = (req.images[0], self.generate.shared_prefix(list(req.images)))
                    prefix = cache[1]
                req = steps.send(self.generate.request(req, prefix))
        except StopIteration as stop:
            return stop.value

    def _once(self, steps, prefix=None):
        """``drive`` with a given prefix cache (the public one-stage calls)."""
        try:
            req = next(steps)
            while True:
                req = steps.send(self.generate.request(req, prefix if req.share_prefix else None))
        except StopIteration as stop:
            return stop.value

    def _chunk_steps(self, text_prompt, image, next_seed, gripper, share_prefix=False):
        """(actions, retries, fallback, last error, raw text) for one action prompt."""
        s = self.sampling
        error, raw = None, ""
        for attempt in range(self.max_retries + 1):
            raw = yield GenRequest(
                text_prompt,
                (image,),
                self._temperature(s.action, attempt),
                s.top_p,
                next_seed(),
                self.max_new_tokens["actions"],
                "actions" if self.constrained else None,
                self.codec,
                share_prefix,
            )
            text = self.codec.decode(raw) if self.codec is not None else raw
            try:
                return parse_actions(text), attempt, False, error, raw
            except ActionParseError as exc:
                error = str(exc)
        return [[0.0, 0.0, 0.0, gripper]], self.max_retries, True, error, raw


class HierarchicalPolicy(_ModelPolicy):
    """VLM2VLA at test time (Sec. 3.1): subtasks once from o_0, then motion plan -> action chunk ->
    verifier per cycle. ``representation='tokens'`` with the run's codec is VLM2VLA-AT.

    Args:
        model, processor: the fine-tuned VLM (``finetune.load_run``).
        sampling: ``PAPER_SAMPLING`` (default) or ``GREEDY``; every call seeded from the episode seed.
        verifier: called after every chunk; None advances after every chunk (open loop).
        constrained: grammar-constrained decoding of the subtask list and the action chunks.
        max_retries: resamples of an unparseable output before the safe fallback.
        max_attempts: cycles spent on one subtask before moving on even if the verifier says no.
        reuse_prefix: share the image prefix's key/value cache between the motion and action prompts.
        in_distribution: picks the subtask temperature; None asks the task (``Task.in_distribution``).
        shadow_oracle: also record the simulator oracle's verdict beside another verifier's
            (``Cycle.oracle``), to measure their agreement (``tables.verifier_agreement``); off by
            default, since it reads the simulator's ground truth on every cycle.

    The policy diagnostic's oracle stages (``diagnose.OracleStagesPolicy``) override ``_subtasks``
    and ``_given_plan_and_chunk``; here they are the model's.
    """

    name = "VLM2VLA"
    planning = True

    def __init__(
        self,
        model,
        processor,
        representation: str = "language",
        codec: TokenActionCodec | None = None,
        sampling: Sampling = PAPER_SAMPLING,
        verifier=None,
        constrained: bool = False,
        max_retries: int = 2,
        max_attempts: int = 3,
        reuse_prefix: bool = True,
        shadow_oracle: bool = False,
        name: str | None = None,
        max_new_tokens: dict | None = None,
    ):
        super().__init__(
            model,
            processor,
            representation,
            codec,
            sampling,
            constrained,
            max_retries,
            reuse_prefix,
            name,
            max_new_tokens,
        )
        self.verifier, self.max_attempts, self.shadow_oracle = verifier, int(max_attempts), shadow_oracle
        self._oracle = OracleVerifier()

    def _subtasks(self, env, obs: dict, info: dict, next_seed, in_distribution: bool):
        """App. C.4's first stage as generation requests: (subtasks, retries, raw text) from o_0."""
        return (yield from self._subtask_steps(obs["image"], info["instruction"], next_seed, in_distribution))

    def _given_plan_and_chunk(self, subtasks: list, i: int, obs: dict, info: dict, gripper: float):
        """A motion plan and an action chunk to use instead of the model's (None: the model's)."""
        return None, None

    def _subtask_steps(self, image, instruction: str, next_seed, in_distribution: bool = True):
        s = self.sampling
        t0 = s.subtask_in if in_distribution else s.subtask_out
        raw = ""
        for attempt in range(self.max_retries + 1):
            raw = yield GenRequest(
                SUBTASK_PROMPT.format(task=instruction),
                (image,),
                self._temperature(t0, attempt),
                s.top_p,
                next_seed(),
                self.max_new_tokens["subtasks"],
                "subtasks" if self.constrained else None,
            )
            try:
                return parse_subtasks(raw), attempt, raw
            except PolicyOutputError:
                continue
        return [instruction], self.max_retries, raw

    def predict_subtasks(
        self, image, instruction: str, seed: int, in_distribution: bool = True
    ) -> tuple[list[str], int, str]:
        """(subtasks, retries, raw text); the instruction alone when no try parses."""
        return self._once(self._subtask_steps(image, instruction, functools.partial(self._seed, seed), in_distribution))

    def _plan_steps(self, image, subtask: str, next_seed, share_prefix: bool = False):
        return (
            yield GenRequest(
                MOTION_PLANNING_PROMPT.format(subtask=subtask),
                (image,),
                self.sampling.motion,
                self.sampling.top_p,
                next_seed(),
                self.max_new_tokens["motion"],
                share_prefix=share_prefix,
            )
        )

    def predict_plan(self, image, subtask: str, seed: int, prefix=None) -> str:
        """The motion plan m_i for ``subtask`` from ``image`` (App. C.4's motion-planning prompt)."""
        return self._once(
            self._plan_steps(image, subtask, functools.partial(self._seed, seed), prefix is not None), prefix
        )

    def predict_chunk(
        self, image, subtask: str, plan: str, seed: int, gripper: float = 1.0, prefix=None
    ) -> tuple[list, int, bool, str | None, str]:
        """(actions, retries, fallback, last parse error, raw text) of App. C.4's action prompt given ``plan``."""
        steps = self._chunk_steps(
            ACTION_GENERATION_PROMPT.format(subtask=subtask, reasoning=plan),
            image,
            functools.partial(self._seed, seed),
            gripper,
            prefix is not None,
        )
        return self._once(steps, prefix)

    def _cycle_steps(
        self, image, subtask: str, next_seed, gripper: float = 1.0, plan: str | None = None, chunk: list | None = None
    ):
        t0 = time.perf_counter()
        share = self.reuse_prefix and (plan is None or chunk is None)
        if plan is None:
            plan = yield from self._plan_steps(image, subtask, next_seed, share)
        t1 = time.perf_counter()
        if chunk is None:
            actions, retries, fallback, error, _ = yield from self._chunk_steps(
                ACTION_GENERATION_PROMPT.format(subtask=subtask, reasoning=plan), image, next_seed, gripper, share
            )
        else:
            actions, retries, fallback, error = [list(map(float, r)) for r in chunk], 0, False, None
        t2 = time.perf_counter()
        return Cycle(subtask, plan, actions, t2 - t0, t1 - t0, t2 - t1, retries, fallback, error=error)

    def cycle(
        self, image, subtask: str, seed: int, gripper: float = 1.0, plan: str | None = None, chunk: list | None = None
    ) -> Cycle:
        """One inference cycle: the motion plan (``plan`` given: that one, not the model's), then the
        action chunk conditioned on it (``chunk`` given: that one)."""
        return self.drive(self._cycle_steps(image, subtask, functools.partial(self._seed, seed), gripper, plan, chunk))

    def _judge(self, cyc: Cycle, subtasks: list, i: int, before: dict, after: dict, info: dict) -> bool:
        """App. C.5: the verifier's verdict on subtask ``i`` after ``cyc``'s chunk (kept in ``cyc``,
        with the oracle's beside it when asked); whether to advance to the next subtask."""
        nxt = subtasks[i + 1] if i + 1 < len(subtasks) else None
        judge = (subtasks[i], nxt, before, after, info)
        advance = True  # no verifier: advance after every chunk
        if self.verifier is not None:
            try:
                cyc.verified = self.verifier(*judge)
                advance = cyc.verified is not False  # None: the subtask cannot be judged, so move on
            except VerifierParseError as exc:
                cyc.verified, cyc.error, advance = None, f"verifier: {exc}", False
        if getattr(self.verifier, "reads_state", False):
            cyc.oracle = cyc.verified  # the verifier is the oracle
        elif self.shadow_oracle:
            cyc.oracle = self._oracle(*judge)
        return advance

    # --- LeRobot's shape: the harness steps the environment -----------------------------------------

    selects_actions = True

    def reset(self, seed: int = 0, in_distribution: bool = True, env=None) -> None:
        self._episode = _Episode(seed_stream(seed), in_distribution, env)

    @property
    def caption(self):
        cyc = getattr(self, "_episode", None) and self._episode.cycle
        return (cyc.subtask, cyc.plan) if cyc else ("", "")

    def select_action(self, obs: dict, info: dict) -> list[float] | None:
        """The paper's loop, one action at a time: on the first call the subtask list (App. C.4, from
        o_0 and the instruction); then an action of the queue the current cycle's chunk filled. When
        the queue runs out, the verifier judges the subtask on this observation (advance, or retry it,
        up to ``max_attempts`` cycles), and the next cycle predicts its motion plan and chunk. None
        once every subtask is done."""
        ep = self._episode
        if ep.log is None:
            subtasks, retries, raw = self.drive(self._subtasks(ep.env, obs, info, ep.next_seed, ep.in_distribution))
            ep.log = EpisodeLog(plan_text=raw, subtasks=subtasks, subtask_retries=retries)
        subtasks = ep.log.subtasks
        while True:
            if ep.cycle is not None and not ep.queue:  # the chunk has run: judge the subtask
                self._close_cycle(obs, info)
            if ep.i >= len(subtasks):
                return None
            if ep.cycle is None:  # a new inference cycle: motion plan, then the chunk conditioned on it
                plan, chunk = self._given_plan_and_chunk(subtasks, ep.i, obs, info, ep.gripper)
                ep.cycle = self.drive(
                    self._cycle_steps(obs["image"], subtasks[ep.i], ep.next_seed, ep.gripper, plan, chunk)
                )
                ep.before, ep.queue = obs, deque(expand_chunk(ep.cycle.actions))
            if ep.queue:
                action = ep.queue.popleft()
                ep.cycle.steps += 1
                ep.gripper = float(action[3] >= 0.5)
                return action

    def _close_cycle(self, obs: dict, info: dict) -> None:
        ep = self._episode
        ok = self._judge(ep.cycle, ep.log.subtasks, ep.i, ep.before, obs, info)
        ep.log.cycles.append(ep.cycle)
        ep.cycle, ep.attempts = None, ep.attempts + 1
        if ok or ep.attempts >= self.max_attempts:
            ep.i, ep.attempts = ep.i + 1, 0

    def finish(self, obs: dict, info: dict) -> EpisodeLog:
        if self._episode.cycle is not None:  # the episode ended mid-chunk, or right after it
            self._close_cycle(obs, info)
        return self._episode.log

    # --- the same episode as a generator of generation requests (the batched, lockstep path) ------

    def episode(self, env, obs, info, seed: int = 0, record: bool = False, in_distribution: bool | None = None):
        """The episode as a generator of ``GenRequest``s (see ``Policy``); returns its ``EpisodeLog``.
        In lockstep the cycle times (``Cycle.cycle_s``) include the other episodes' share of each batch."""
        next_seed = seed_stream(seed)
        if in_distribution is None:
            in_distribution = env.task.in_distribution
        subtasks, sub_retries, raw = yield from self._subtasks(env, obs, info, next_seed, in_distribution)
        log = EpisodeLog(plan_text=raw, subtasks=subtasks, subtask_retries=sub_retries)
        roll = Rollout(env, obs, info, record)
        i, attempts, gripper = 0, 0, 1.0
        while i < len(subtasks) and not roll.done:
            before = roll.obs
            plan, chunk = self._given_plan_and_chunk(subtasks, i, before, roll.info, gripper)
            cyc = yield from self._cycle_steps(before["image"], subtasks[i], next_seed, gripper, plan=plan, chunk=chunk)
            for a in expand_chunk(cyc.actions):
                cyc.steps += 1
                gripper = float(a[3] >= 0.5)
                if not roll.step(a, (subtasks[i], cyc.plan)):
                    break
            ok = self._judge(cyc, subtasks, i, before, roll.obs, roll.info)
            log.cycles.append(cyc)
            attempts += 1
            if ok or attempts >= self.max_attempts:
                i, attempts = i + 1, 0
        log.frames, log.overlays = roll.frames, roll.overlays
        return log

    def run_episode(
        self, env, obs, info, seed: int = 0, record: bool = False, in_distribution: bool | None = None
    ) -> EpisodeLog:
        return self.drive(self.episode(env, obs, info, seed, record, in_distribution))


class ReactivePolicy(_ModelPolicy):
    """No planning: the instruction and the image straight to an action chunk (``REACTIVE_PROMPT``),
    repeated until the episode ends; the OpenVLA-style baseline when the model was fully fine-tuned
    on ``sft.build_examples(kinds=('reactive',))`` with actions as tokens (``recipes.POLICY_RECIPES``)."""

    name = "reactive"
    planning = False
    selects_actions = True

    def reset(self, seed: int = 0, in_distribution: bool = True, env=None) -> None:
        self._episode = _Episode(seed_stream(seed), in_distribution, log=EpisodeLog(plan_text=None))

    @property
    def caption(self):
        return (self._episode.instruction, "") if getattr(self, "_episode", None) else ("", "")

    def select_action(self, obs: dict, info: dict) -> list[float]:
        """An action of the current chunk; when it runs out, the next chunk from this observation and
        the instruction (``REACTIVE_PROMPT``). It never ends the episode itself: the budget does."""
        ep = self._episode
        if not ep.instruction:
            ep.instruction = info["instruction"]
        while not ep.queue:
            if ep.cycle is not None:
                ep.log.cycles.append(ep.cycle)
            t0 = time.perf_counter()
            prompt = REACTIVE_PROMPT.format(instruction=ep.instruction)
            actions, retries, fallback, error, _ = self.drive(
                self._chunk_steps(prompt, obs["image"], ep.next_seed, ep.gripper)
            )
            dt = time.perf_counter() - t0
            ep.cycle = Cycle(ep.instruction, "", actions, dt, 0.0, dt, retries, fallback, error=error)
            ep.queue = deque(expand_chunk(actions))
        action = ep.queue.popleft()
        ep.cycle.steps += 1
        ep.gripper = float(action[3] >= 0.5)
        return action

    def finish(self, obs: dict, info: dict) -> EpisodeLog:
        if self._episode.cycle is not None:
            self._episode.log.cycles.append(self._episode.cycle)
            self._episode.cycle = None
        return self._episode.log

    def episode(self, env, obs, info, seed: int = 0, record: bool = False):
        next_seed = seed_stream(seed)
        log = EpisodeLog(plan_text=None)
        roll = Rollout(env, obs, info, record)
        gripper = 1.0
        prompt = REACTIVE_PROMPT.format(instruction=info["instruction"])
        while not roll.done:
            t0 = time.perf_counter()
            actions, retries, fallback, error, _ = yield from self._chunk_steps(
                prompt, roll.obs["image"], next_seed, gripper
            )
            dt = time.perf_counter() - t0
            cyc = Cycle(info["instruction"], "", actions, dt, 0.0, dt, retries, fallback, error=error)
            for a in expand_chunk(actions):
                cyc.steps += 1
                gripper = float(a[3] >= 0.5)
                if not roll.step(a, (info["instruction"], "")):
                    break
            log.cycles.append(cyc)
        log.frames, log.overlays = roll.frames, roll.overlays
        return log

    def run_episode(self, env, obs, info, seed: int = 0, record: bool = False) -> EpisodeLog:
        return self.drive(self.episode(env, obs, info, seed, record))


class ExpertPolicy(Policy):
    """The scripted expert (``sim.expert.ScriptedExpert``) reading the true state: the upper bound.
    It steps the simulator itself (its moves are closed-loop on the true state), so it keeps
    ``run_episode`` only."""

    name = "expert"

    def run_episode(self, env, obs, info, seed: int = 0, record: bool = False) -> EpisodeLog:
        from ..sim.expert import ScriptedExpert

        expert = ScriptedExpert(seed=seed)
        expert.run(env, obs, info)
        log = EpisodeLog(plan_text=None, subtasks=[p for p in dict.fromkeys(expert.phases) if p])
        if record:
            log.frames = expert.frames + [expert._obs["image"]]
            log.overlays = [("", "", None)] + [
                (p or "", "", [round(float(v), 3) for v in a]) for p, a in zip(expert.phases, expert.actions)
            ]
        return log


class RandomPolicy(Policy):
    """Uniform random displacements (up to 3 cm per axis) and a random gripper command each step: the lower bound."""

    name = "random"
    selects_actions = True

    def reset(self, seed: int = 0, in_distribution: bool = True, env=None) -> None:
        self._rng = np.random.default_rng(seed)

    def select_action(self, obs: dict, info: dict) -> list[float]:
        return [*self._rng.uniform(-0.03, 0.03, 3), float(self._rng.random() < 0.5)]

    def finish(self, obs: dict, info: dict) -> EpisodeLog:
        return EpisodeLog(plan_text=None)

    def run_episode(self, env, obs, info, seed: int = 0, record: bool = False) -> EpisodeLog:
        rng = np.random.default_rng(seed)
        roll = Rollout(env, obs, info, record)
        while roll.step([*rng.uniform(-0.03, 0.03, 3), float(rng.random() < 0.5)]):
            pass
        log = EpisodeLog(plan_text=None)
        log.frames, log.overlays = roll.frames, roll.overlays
        return log
