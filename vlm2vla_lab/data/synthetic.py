"""Synthetic 'Bridge-like' demonstrations without a physics engine.

A scripted, noisy expert moves a 4-DoF end effector over a tabletop: approach the object, descend,
grasp, lift, and (for place tasks) carry it to a target, lower, release and retract. Frames are a
small top-down drawing (object discs, target ring, gripper cross whose size grows with height).
They stand in for rendered MuJoCo trajectories in tests, benchmarks and the walkthrough notebook
until the simulator replaces them; the ground-truth phase segmentation is kept in
``metadata['segments']`` only to score annotators, never shown to them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .trajectories import Trajectory

#: name -> RGB colour of the graspable objects and the placement targets.
OBJECTS = {
    "carrot": (235, 120, 30),
    "eggplant": (110, 40, 130),
    "banana": (240, 220, 60),
    "fish": (90, 130, 170),
    "yellow pepper": (225, 200, 20),
    "spoon": (170, 170, 180),
}
TARGETS = {"yellow plate": (245, 230, 120), "pan": (60, 60, 60), "pot": (150, 150, 160)}
TABLE_RGB = (200, 180, 150)

#: Workspace in the robot base frame (metres): x forward, y left, z up.
X_RANGE, Y_RANGE = (0.20, 0.50), (-0.18, 0.18)
HOVER_Z, GRASP_Z, LIFT_Z = 0.10, 0.015, 0.12


@dataclass(frozen=True)
class SyntheticConfig:
    """Knobs of the scripted expert. Units: metres per step."""

    max_step: float = 0.02  # largest per-axis displacement of one action
    noise: float = 0.002  # std of Gaussian noise added to every translational component
    place_probability: float = 0.6  # fraction of pick-and-place (vs pick-up) tasks
    image_size: int = 64
    idle_steps: int = 1  # zero actions at the start, as teleoperated data often has


def _phase(pos, goal, cfg: SyntheticConfig, rng, gripper: float) -> list[list[float]]:
    """Noisy straight-line moves from ``pos`` to ``goal``; updates ``pos`` in place."""
    rows = []
    delta = goal - pos
    n = max(1, int(np.ceil(np.abs(delta).max() / cfg.max_step)))
    for _ in range(n):
        step = (goal - pos) / max(1, n - len(rows))
        step = step + rng.normal(0.0, cfg.noise, 3)
        step = np.clip(step, -cfg.max_step * 1.2, cfg.max_step * 1.2)
        step = np.round(step, 3)
        pos += step
        rows.append([*step.tolist(), gripper])
    return rows


def _render(ee, grip, obj_xy, obj_rgb, tgt_xy, tgt_rgb, size) -> np.ndarray:
    """Top-down drawing: +x is up in the image, +y is left."""
    img = np.empty((size, size, 3), np.uint8)
    img[:] = TABLE_RGB
    rr, cc = np.mgrid[0:size, 0:size]

    def to_px(x, y):
        r = (X_RANGE[1] + 0.03 - x) / (X_RANGE[1] - X_RANGE[0] + 0.06) * size
        c = (Y_RANGE[1] + 0.03 - y) / (Y_RANGE[1] - Y_RANGE[0] + 0.06) * size
        return r, c

    if tgt_xy is not None:
        r, c = to_px(*tgt_xy)
        d = np.hypot(rr - r, cc - c)
        img[(d < size * 0.12) & (d > size * 0.07)] = tgt_rgb
    r, c = to_px(*obj_xy)
    img[np.hypot(rr - r, cc - c) < size * 0.06] = obj_rgb
    r, c = to_px(ee[0], ee[1])
    arm = max(1, int(size * (0.04 + 0.4 * max(ee[2], 0.0))))
    colour = (40, 170, 60) if grip >= 0.5 else (200, 40, 40)
    ri, ci = int(round(r)), int(round(c))
    img[max(0, ri - arm) : ri + arm + 1, min(max(ci, 0), size - 1)] = colour
    img[min(max(ri, 0), size - 1), max(0, ci - arm) : ci + arm + 1] = colour
    return img


def synthetic_trajectory(
    seed: int, cfg: SyntheticConfig = SyntheticConfig(), trajectory_id: str | None = None
) -> Trajectory:
    """One scripted pick-up or pick-and-place demonstration, reproducible from ``seed``.

    ``metadata['segments']`` holds the ground-truth phases as ``[name, start, end)`` action indices.
    """
    rng = np.random.default_rng(seed)
    obj = rng.choice(sorted(OBJECTS))
    place = rng.random() < cfg.place_probability
    tgt = rng.choice(sorted(TARGETS)) if place else None
    obj_xy = np.array([rng.uniform(*X_RANGE), rng.uniform(*Y_RANGE)])
    tgt_xy = None
    if place:
        while tgt_xy is None or np.linalg.norm(tgt_xy - obj_xy) < 0.12:
            tgt_xy = np.array([rng.uniform(*X_RANGE), rng.uniform(*Y_RANGE)])
    pos = np.array([rng.uniform(0.25, 0.4), rng.uniform(-0.1, 0.1), rng.uniform(0.14, 0.2)])

    phases: list[tuple[str, list[list[float]]]] = []
    idle = [[0.0, 0.0, 0.0, 1.0] for _ in range(cfg.idle_steps)]
    phases.append(("approach", idle + _phase(pos, np.array([*obj_xy, HOVER_Z]), cfg, rng, 1.0)))
    phases.append(("descend", _phase(pos, np.array([*obj_xy, GRASP_Z]), cfg, rng, 1.0)))
    phases.append(("grasp", [[*np.round(rng.normal(0, cfg.noise / 2, 3), 3).tolist(), 0.0]]))
    phases.append(("lift", _phase(pos, np.array([pos[0], pos[1], LIFT_Z]), cfg, rng, 0.0)))
    if place:
        phases.append(("transport", _phase(pos, np.array([*tgt_xy, LIFT_Z]), cfg, rng, 0.0)))
        phases.append(("lower", _phase(pos, np.array([*tgt_xy, GRASP_Z + 0.02]), cfg, rng, 0.0)))
        phases.append(("release", [[0.0, 0.0, 0.0, 1.0]]))
        phases.append(("retract", _phase(pos, pos + np.array([-0.03, 0.0, 0.08]), cfg, rng, 1.0)))

    actions, segments = [], []
    for name, rows in phases:
        segments.append([name, len(actions), len(actions) + len(rows)])
        actions.extend(rows)
    actions = np.asarray(actions, dtype=np.float64)

    # replay the actions to draw the frames (the held object follows the gripper)
    ee = np.array(pos) - actions[:, :3].sum(0)
    held_from = segments[2][1]
    released_at = next((s[1] for s in segments if s[0] == "release"), None)
    frames, o_xy = [], obj_xy.copy()
    for t in range(len(actions) + 1):
        grip = actions[min(t, len(actions) - 1), 3] if t < len(actions) else actions[-1, 3]
        if held_from < t and (released_at is None or t <= released_at):
            o_xy = ee[:2].copy()
        frames.append(_render(ee, grip, o_xy, OBJECTS[obj], tgt_xy, TARGETS.get(tgt), cfg.image_size))
        if t < len(actions):
            ee = ee + actions[t, :3]
    instruction = (
        f"put the {obj} {'in' if tgt in ('pot', 'pan') else 'on'} the {tgt}" if place else f"pick up the {obj}"
    )
    meta = {
        "source": "synthetic",
        "seed": int(seed),
        "object": str(obj),
        "target": None if tgt is None else str(tgt),
        "segments": segments,
    }
    return Trajectory(np.stack(frames), actions, instruction, trajectory_id or f"synthetic_{seed:06d}", meta)


def synthetic_trajectories(n: int, seed: int = 0, cfg: SyntheticConfig = SyntheticConfig()) -> list[Trajectory]:
    """``n`` demonstrations seeded ``seed, seed + 1, ...`` (episode i uses ``seed + i``)."""
    return [synthetic_trajectory(seed + i, cfg) for i in range(n)]


def trajectory_from_steps(
    step_actions: list[list[list[float]]], instruction: str, image_size: int = 16, trajectory_id: str = "from_steps"
) -> Trajectory:
    """A trajectory whose actions are the concatenation of given per-step chunks (blank frames).

    Used to check an annotation (e.g. the paper's App. A.1 example) against a matching trajectory.
    """
    actions = np.asarray([a for chunk in step_actions for a in chunk], dtype=np.float64)
    frames = np.full((len(actions) + 1, image_size, image_size, 3), TABLE_RGB, np.uint8)
    return Trajectory(frames, actions, instruction, trajectory_id, {"source": "from_steps"})
