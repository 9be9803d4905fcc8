"""A scripted, noisy expert and demonstration recording.

The expert reads the true state (``info``) and moves the grasp point through waypoints in
Bridge-like steps: at most ``max_step`` (2.5 cm) per axis, with Gaussian noise and 3-decimal
actions as in Bridge V2 logs. For each primitive of the task's plan:

- pick X: Move Above X (horizontally, at the current height), Move Down to X, Grasp X (close, wait for the attach),
  Lift X;
- place X in/on Y: Move X to Y (at carry height), Lower X onto/into Y, Release X, Retract.

The name of the phase each action belongs to is recorded as the ground-truth segmentation
(``metadata['segments']``), kept apart from the trajectory text so an annotator can be scored.
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import SettingsMismatch, UserInputError
from ..core.progress import BAR_DELAY
from ..core.storage import check_settings, read_pickle, write_pickle
from ..data.trajectories import Trajectory
from .scene import CONTAINERS, IMAGE_SIZE, OBJECTS

HOVER = 0.09  # grasp-point height while moving above objects (metres)
CARRY = 0.12  # height while carrying


def grasp_height(obj: str, z: float) -> float:
    """The grasp point's height for closing the fingers on ``obj`` resting with its centre at ``z``."""
    return max(0.012, z - OBJECTS[obj].rest_z + min(OBJECTS[obj].rest_z, 0.015))


def drop_height(container: str) -> float:
    """The grasp point's height for releasing an object on or into ``container``."""
    return CONTAINERS[container].height + 0.035


def _title(s: str) -> str:
    return " ".join(w if w in ("the", "onto", "into", "to") else w[:1].upper() + w[1:] for w in s.split())


#: How an expert moves: 'crisp' (straight to each waypoint at full speed) or 'teleop' (as a person
#: with a controller: speed that varies per move, more noise, hesitations, overshoots corrected).
STYLES = ("crisp", "teleop")


@dataclass(frozen=True)
class Teleop:
    """The imperfections of a teleoperated demonstration (``ScriptedExpert(style='teleop')``)."""

    speed: tuple = (0.55, 1.0)  # each move's speed, as a share of ``max_step``, drawn uniformly
    noise: float = 0.003  # std of the noise on each commanded displacement (metres)
    pause_probability: float = 0.05  # per step: the operator hesitates for 1-3 still steps
    overshoot_probability: float = 0.35  # per move: it goes past the waypoint, then corrects
    overshoot: tuple = (0.006, 0.02)  # how far past (metres), along the move's direction


class ScriptedExpert:
    """Closed-loop scripted expert for any task of the kitchen.

    Args:
        max_step: largest per-axis displacement commanded per step (metres).
        noise: std of the Gaussian noise on every commanded displacement (metres; 'crisp' style).
        tolerance: distance at which a waypoint counts as reached (metres).
        style: 'crisp' or 'teleop' (``STYLES``; ``teleop`` sets the imperfections).
    """

    def __init__(
        self,
        max_step: float = 0.025,
        noise: float = 0.0015,
        tolerance: float = 0.006,
        seed: int = 0,
        style: str = "crisp",
        teleop: Teleop | None = None,
    ):
        if style not in STYLES:
            raise UserInputError(f"style must be one of {', '.join(STYLES)}, got {style!r}")
        self.max_step, self.noise, self.tolerance, self.style = max_step, noise, tolerance, style
        self.teleop = teleop or Teleop()
        self.rng = np.random.default_rng(seed)

    def _move(self, env, info, goal, grip, phase, budget=40):
        """Steps toward ``goal`` until reached (True), or False when the budget or the episode ends."""
        goal = np.asarray(goal, float)
        if self.style == "crisp":
            return self._reach(env, goal, grip, phase, self.max_step, self.noise, budget)
        tp = self.teleop
        speed = self.max_step * self.rng.uniform(*tp.speed)
        flat = np.r_[(goal - self._obs["ee_pos"])[:2], 0.0]  # overshoots are horizontal: never into the counter
        if np.linalg.norm(flat) > 0.04 and self.rng.random() < tp.overshoot_probability:
            past = goal + flat / np.linalg.norm(flat) * self.rng.uniform(*tp.overshoot)
            if (
                not self._reach(env, past, grip, phase, speed, tp.noise, budget // 2, tolerance=2 * self.tolerance)
                and self._ended
            ):
                return False
        return self._reach(env, goal, grip, phase, speed, tp.noise, budget)

    def _reach(self, env, goal, grip, phase, speed, noise, budget, tolerance=None) -> bool:
        tolerance = self.tolerance if tolerance is None else tolerance
        for _ in range(budget):
            ee = self._obs["ee_pos"]
            err = goal - ee
            if np.abs(err).max() <= tolerance:
                return True
            if self.style == "teleop" and self.rng.random() < self.teleop.pause_probability:
                for _ in range(int(self.rng.integers(1, 4))):  # a hesitation: still, with the hand's tremor
                    if not self._do(env, [*self.rng.normal(0, self.teleop.noise / 3, 3), grip], phase):
                        return False
                continue
            step = np.clip(err, -speed, speed) + self.rng.normal(0, noise, 3)
            if not self._do(env, [*step, grip], phase):
                return False
        return False

    def _do(self, env, action, phase) -> bool:
        a = np.round(np.asarray(action, dtype=np.float64), 3)
        a[:3] = np.clip(a[:3], -0.03, 0.03)
        a = a + 0.0  # no -0.0 in the log
        self.frames.append(self._obs["image"])
        self.actions.append(a)
        self.phases.append(phase)
        self._obs, _, terminated, truncated, self._info = env.step(a)
        self.steps += 1
        self._ended = bool(truncated)
        return not truncated

    def run(self, env, obs, info) -> None:
        self._obs, self._info = obs, info
        self.frames, self.actions, self.phases, self.steps, self._ended = [], [], [], 0, False
        trial = info["trial"]
        self._do(env, [0.0, 0.0, 0.0, 1.0], None)  # teleoperated logs start still; labelled with the first phase
        for prim in trial.plan:
            if prim[0] == "pick":
                if not self._pick(env, prim[1]):
                    return
            elif prim[0] == "place":
                if not self._place(env, prim[1], prim[2]):
                    return

    def _pick(self, env, obj) -> bool:
        O = _title(obj)
        p = self._info["objects"][obj]
        grasp_z = grasp_height(obj, p[2])
        hover = max(HOVER, float(self._obs["ee_pos"][2]))  # move above at the current height, then descend
        if not self._move(env, self._info, [p[0], p[1], hover], 1.0, f"Move Above the {O}"):
            return False
        p = self._info["objects"][obj]
        if not self._move(env, self._info, [p[0], p[1], grasp_z], 1.0, f"Move Down to the {O}"):
            return False
        for _ in range(6):  # close and wait for the fingers to meet the object
            ee = self._obs["ee_pos"]
            small = np.clip(np.r_[p[:2] - ee[:2], 0.0], -0.004, 0.004)
            if not self._do(env, [*small, 0.0], f"Grasp the {O}"):
                return False
            if self._info["grasped"] == obj:
                break
        ee = self._obs["ee_pos"]
        return self._move(env, self._info, [ee[0], ee[1], CARRY], 0.0, f"Lift the {O}")

    def _place(self, env, obj, cont) -> bool:
        O, C = _title(obj), _title(cont)
        cx, cy = self._info["containers"][cont]
        prep = "Onto" if CONTAINERS[cont].preposition == "on" else "Into"
        if not self._move(env, self._info, [cx, cy, CARRY], 0.0, f"Move the {O} to the {C}"):
            return False
        drop_z = drop_height(cont)
        if not self._move(env, self._info, [cx, cy, drop_z], 0.0, f"Lower the {O} {prep.lower()} the {C}"):
            return False
        if not self._do(env, [0.0, 0.0, 0.0, 1.0], f"Release the {O}"):
            return False
        ee = self._obs["ee_pos"]
        return self._move(env, self._info, [ee[0] - 0.03, ee[1], HOVER + 0.03], 1.0, "Retract", budget=8)


def _segments(phases: list) -> list[list]:
    first = next((p for p in phases if p is not None), "Move")
    phases = [first if p is None else p for p in phases]
    out = []
    for t, name in enumerate(phases):
        if out and out[-1][0] == name:
            out[-1][2] = t + 1
        else:
            out.append([name, t, t + 1])
    return out


def run_expert(
    env,
    seed: int | None = None,
    expert: ScriptedExpert | None = None,
    trajectory_id: str | None = None,
    trial: int | None = None,
    style: str = "crisp",
) -> Trajectory:
    """One expert episode from ``env``'s task, reset with ``seed`` (and trial index ``trial``;
    default: the seed, which picks App. C.1's initial condition), as a ``Trajectory``; ``style``
    ('crisp' or 'teleop', ``STYLES``) is how a default expert moves.

    ``metadata``: ``task``, ``seed``, ``variant``, ``target``, ``segments`` (ground-truth
    [name, start, end) per subtask), ``score`` and ``success`` from the task's rubric (non-planning).
    """
    obs, info = env.reset(seed=seed, options=None if trial is None else {"trial": int(trial)})
    expert = expert or ScriptedExpert(seed=0 if seed is None else seed, style=style)
    expert.run(env, obs, info)
    frames = expert.frames + [expert._obs["image"]]
    ep = env.episode
    meta = {
        "source": "mini_kitchen_expert",
        "task": env.task.name,
        "seed": seed,
        "variant": env.trial.variant,
        "target": env.trial.target,
        "segments": _segments(expert.phases),
        "style": expert.style,
        "score": env.task.score(ep),
        "success": bool(env.task.success(ep)),
        "layout": {
            "objects": env.trial.layout.objects,
            "containers": env.trial.layout.containers,
            "cards": env.trial.layout.cards,
        },
    }
    tid = trajectory_id or f"{env.task.name}_{seed if seed is not None else 0:06d}"
    return Trajectory(np.stack(frames), np.stack(expert.actions), env.trial.instruction, tid, meta)


#: Version of the demonstration folder layout, recorded in ``demos.json`` and checked on resume
#: (2: the training family's continuous layouts and teleoperation-style demonstrations).
DEMOS_FORMAT = 2


def default_style(task_name: str) -> str:
    """How recorded demonstrations move by default: the robot data ('training') as teleoperation,
    the evaluation tasks' reference demonstrations crisply."""
    return "teleop" if task_name == "training" else "crisp"


#: Camera resolutions the kitchen renders (its offscreen buffer is 512 x 512).
IMAGE_SIZES = (8, 512)
_SHARD = re.compile(r"(?P<task>.+)-(?P<first>\d{6})-(?P<last>\d{6})\.parquet")


def _positive_int(value, name: str, low: int = 1, high: int | None = None) -> int:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, np.integer))
        or value < low
        or (high is not None and value > high)
    ):
        allowed = f"an integer >= {low}" if high is None else f"an integer in [{low}, {high}]"
        raise UserInputError(f"{name} must be {allowed}, got {value!r}")
    return int(value)


def _stage_path(staging: Path, seed: int) -> Path:
    return staging / f"ep-{seed:06d}.pkl"


def _stage(staging: Path, seed: int, traj: Trajectory | None) -> None:
    """Keep one finished episode (None: the expert failed it) until its shard is written whole."""
    write_pickle(_stage_path(staging, seed), traj)


def _staged(staging: Path, seed: int):
    """``(found, trajectory or None)`` for an episode kept by ``_stage``."""
    path = _stage_path(staging, seed)
    if not path.exists():
        return False, None
    return True, read_pickle(path)


def _task_shards(out: Path, name: str) -> dict[tuple[int, int], Path]:
    """The finished shards of one task, by their (first, last) episode seeds."""
    found = {}
    for p in out.glob(f"{name}-*.parquet"):
        m = _SHARD.fullmatch(p.name)
        if m and m.group("task") == name:
            found[int(m.group("first")), int(m.group("last"))] = p
    return found


def _adopt_unrecorded(out: Path, names: list[str], seed: int, image_size: int, shard_size: int) -> None:
    """A folder written before ``demos.json`` existed is taken over when its shards fit the settings
    asked for (names, seed range, shard size, frame size); otherwise ``SettingsMismatch``."""
    from ..data.trajectories import load_trajectories

    files = sorted(out.glob("*.parquet"))
    for p in files:
        m = _SHARD.fullmatch(p.name)
        first, last = (int(m.group("first")), int(m.group("last"))) if m else (-1, -1)
        if (
            m is None
            or m.group("task") not in names
            or first < seed
            or (first - seed) % shard_size
            or last - first + 1 > shard_size
        ):
            raise SettingsMismatch(
                f"{out} holds {p.name}, which these settings would not write (tasks {', '.join(names)}, seed {seed}, "
                f"shard size {shard_size}), and no demos.json; use another folder or delete it"
            )
    if any(_SHARD.fullmatch(p.name).group("task") == "training" for p in files):
        raise SettingsMismatch(
            f"{out} holds robot-data demonstrations of an older format (grid layouts, crisp moves) and no demos.json; "
            "delete it to record them again"
        )
    size = next((t.images.shape[1] for p in files for t in load_trajectories(p)[:1]), image_size)
    if size != image_size:
        raise SettingsMismatch(
            f"{out} holds demonstrations at {size} px (no demos.json), not {image_size}; use another folder or delete it"
        )


def _record_shard(
    env, out: Path, name: str, first: int, last: int, shards: dict, only_successful: bool, bar, style: str = "crisp"
) -> tuple[Path, int]:
    """Write the shard of episodes ``first..last`` (seeds) of task ``name`` unless it is there:
    ``(its path, episodes the expert failed)``. Episodes are staged one by one as they finish; a
    shard from an earlier, smaller ``n`` with the same first episode is taken into the staging."""
    from ..data.trajectories import load_trajectories, save_trajectories

    path = out / f"{name}-{first:06d}-{last:06d}.parquet"
    smaller = [p for (a, b), p in shards.items() if a == first and b < last]
    staging = out / ".staging" / path.stem
    if path.exists():
        for p in smaller:  # left behind by a kill between writing this shard and tidying up
            p.unlink()
        shutil.rmtree(staging, ignore_errors=True)
        bar.update(last - first + 1)
        return path, 0
    staging.mkdir(parents=True, exist_ok=True)
    for p in smaller:  # extend: its episodes become staged ones, the rest are simulated
        kept = {t.metadata["seed"]: t for t in load_trajectories(p)}
        a, b = next(k for k, v in shards.items() if v == p)
        for s in range(a, b + 1):
            if not _stage_path(staging, s).exists():
                _stage(staging, s, kept.get(s))
    shard, failed = [], 0
    for s in range(first, last + 1):
        found, traj = _staged(staging, s)
        if not found:
            traj = run_expert(env, seed=s, style=style)
            if only_successful and not traj.metadata["success"]:
                traj = None
            _stage(staging, s, traj)
        bar.update(1)
        if traj is None:
            failed += 1
        else:
            shard.append(traj)
    save_trajectories(shard, path)
    for p in smaller:
        p.unlink()
    shutil.rmtree(staging)
    return path, failed


def generate_demonstrations(
    tasks: Iterable = ("training",),
    n: int = 100,
    seed: int = 0,
    out_dir: str | os.PathLike | None = None,
    image_size: int = IMAGE_SIZE,
    only_successful: bool = True,
    shard_size: int = 100,
    progress: bool = True,
    style: str | None = None,
):
    """``n`` expert demonstrations per task (episode i of a task uses seed ``seed + i``), moving in
    ``style`` ('crisp' or 'teleop'; None: ``default_style`` of each task, teleoperation for the
    robot data).

    Without ``out_dir``, returns the trajectories. With it, returns the paths of the parquet
    shards (``save_trajectories``) written there, one per ``shard_size`` episodes, named by task
    and seed range (``training-000000-000099.parquet``), and the run can be stopped at any moment:

    - every finished episode is kept at once under ``out_dir/.staging/`` (atomically), so a Ctrl-C
      or a kill loses at most the episode being simulated; a shard is written whole from them
      (temporary file, then rename) and the staged episodes are then removed;
    - a rerun resumes: finished shards are reused unread, staged episodes are not simulated again,
      and the shards equal those of an uninterrupted run byte for byte;
    - ``out_dir/demos.json`` records the settings (image size, seed, shard size, ...); a rerun with
      other settings raises ``SettingsMismatch`` before any work. A larger ``n`` extends the
      folder (the last, partial shard is rewritten to its full range); a smaller one is refused.
      A folder written before ``demos.json`` existed is taken over if its shards fit the settings.

    Failed expert episodes are dropped when ``only_successful`` (their count is printed).
    """
    from tqdm.auto import tqdm

    from .env import KitchenEnv
    from .tasks import get_task

    n = _positive_int(n, "n (episodes per task)")
    shard_size = _positive_int(shard_size, "shard_size")
    image_size = _positive_int(image_size, "image_size", *IMAGE_SIZES)
    seed = _positive_int(seed, "seed", 0)
    names = [get_task(t).name for t in tasks]
    if not names:
        raise UserInputError("no task given: name at least one (training, or one of the paper's five)")
    if style is not None and style not in STYLES:
        raise UserInputError(f"style must be one of {', '.join(STYLES)}, got {style!r}")
    styles = {name: style or default_style(name) for name in names}
    out = Path(out_dir).expanduser() if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if not (out / "demos.json").exists() and any(out.glob("*.parquet")):
            _adopt_unrecorded(out, names, seed, image_size, shard_size)
        check_settings(
            out,
            {
                "format": DEMOS_FORMAT,
                "seed": seed,
                "image_size": image_size,
                "only_successful": bool(only_successful),
                "shard_size": shard_size,
                "styles": styles,
            },
            name="demos.json",
            what="expert demonstrations",
        )
        for name in names:  # refuse before any work if the folder already holds more than asked
            last = max((b for _, b in _task_shards(out, name)), default=-1)
            if last > seed + n - 1:
                raise SettingsMismatch(
                    f"{out} holds {name} episodes up to seed {last}, more than n={n} from seed {seed}; "
                    f"ask for n={last - seed + 1} (or more), or use another folder"
                )

    results, paths = [], []
    for name in names:
        env = KitchenEnv(name, image_size=image_size)
        failed = 0
        shards = _task_shards(out, name) if out is not None else {}
        bar = tqdm(total=n, desc=f"expert demos: {name}", unit="ep", disable=not progress, delay=BAR_DELAY)
        try:
            for start in range(0, n, shard_size):
                first, last = seed + start, seed + min(n, start + shard_size) - 1
                if out is None:
                    for s in range(first, last + 1):
                        traj = run_expert(env, seed=s, style=styles[name])
                        bar.update(1)
                        if traj.metadata["success"] or not only_successful:
                            results.append(traj)
                        else:
                            failed += 1
                    continue
                path, dropped = _record_shard(env, out, name, first, last, shards, only_successful, bar, styles[name])
                paths.append(path)
                failed += dropped
        finally:
            bar.close()
            env.close()
        if failed:
            print(f"{name}: {failed} of {n} expert episodes failed and were dropped")
    if out is not None and (out / ".staging").is_dir() and not any((out / ".staging").iterdir()):
        (out / ".staging").rmdir()
    return paths if out is not None else results
