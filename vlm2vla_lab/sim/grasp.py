"""How far off-centre the fingers may close on an object and still lift it (the capture region).

The chunks' precision that a grasp needs is a property of the gripper and the object, so it is
measured here in the simulator, with its real contacts, rather than assumed: the grasp point is put at
an offset from the object's centre at hover height, lowered to the grasp height, the fingers close,
and the object must lift (``Episode.lifted``). ``grasp_capture`` returns one row per offset;
``capture_radius_cm`` the largest radius at which every direction tried still lifts it.

Measured for the carrot (a capsule 7 cm long along x, the fingers 9 cm apart when open): it lifts
with the grasp point up to 5 cm off along x and 3.2 cm along y, and at 3 cm in every one of 8
directions; at 3.5 cm along y it does not (``tests/test_grasp.py``).
"""

from __future__ import annotations

import numpy as np

from .expert import HOVER, grasp_height

#: the task whose scene holds each object measured here
_TASK_OF = {"carrot": "pick_up_carrot", "eggplant": "eggplant_in_pan_then_fish", "fish": "eggplant_in_pan_then_fish"}


def grasp_once(
    obj: str = "carrot", dx_cm: float = 0.0, dy_cm: float = 0.0, seed: int = 0, task: str | None = None
) -> bool:
    """One grasp with the grasp point ``(dx_cm, dy_cm)`` from ``obj``'s centre: True when it lifts."""
    from .env import make_env

    task = task or _TASK_OF.get(obj)
    if task is None:
        raise ValueError(f"no task is known to hold {obj!r}; pass task=")
    env = make_env(task, seed=seed, render=False)
    try:
        if obj not in env.trial.layout.objects:
            raise ValueError(f"task {task!r} (seed {seed}) has no {obj!r}")
        centre = env._obj_pos(obj).copy()
        xy = centre[:2] + np.array([dx_cm, dy_cm]) / 100.0

        def go(goal, grip, budget=60):
            for _ in range(budget):
                err = goal - env._ee()
                if np.abs(err).max() < 0.002:
                    return
                env.step(np.r_[np.clip(err, -0.025, 0.025), grip])

        go(np.r_[xy, HOVER], 1.0)
        go(np.r_[xy, grasp_height(obj, centre[2])], 1.0)
        for _ in range(4):
            env.step([0.0, 0.0, 0.0, 0.0])
        go(np.r_[xy, 0.12], 0.0)
        return obj in env.episode.lifted
    finally:
        env.close()


def grasp_capture(
    obj: str = "carrot", radii_cm=(0.0, 1.0, 2.0, 3.0, 3.5, 4.0, 5.0), directions: int = 8, seeds=(0, 1, 2)
):
    """One row per (radius, direction): the share of ``seeds`` (start layouts) in which the grasp at
    that offset lifts ``obj``. Direction k is the angle ``2 pi k / directions`` from +x (forward)."""
    import pandas as pd

    rows = []
    for r in radii_cm:
        for k in range(directions if r > 0 else 1):
            a = 2 * np.pi * k / directions
            dx, dy = r * np.cos(a), r * np.sin(a)
            ok = [grasp_once(obj, dx, dy, s) for s in seeds]
            rows.append(
                {
                    "object": obj,
                    "radius_cm": float(r),
                    "angle_deg": float(np.degrees(a)),
                    "dx_cm": round(dx, 3),
                    "dy_cm": round(dy, 3),
                    "lifted": float(np.mean(ok)),
                    "trials": len(ok),
                }
            )
    return pd.DataFrame(rows)


def capture_radius_cm(table) -> float:
    """The largest radius of ``grasp_capture``'s table at which every direction and seed lifted (and
    every smaller radius did too)."""
    best = 0.0
    for r, g in table.groupby("radius_cm"):
        if (g["lifted"] < 1.0).any():
            break
        best = float(r)
    return best
