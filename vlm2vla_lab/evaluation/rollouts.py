"""Rollout media: an evaluated episode's frames with the subtask, plan and action written on each
(``annotate_frames``), saved as a GIF (``save_rollout_gif``) beside the table of what each frame
shows (``rollout_table``). The episode comes from ``closed_loop.run_episode(..., record=True)``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core.storage import atomic_path


def annotate_frames(frames, overlays, scale: int = 4) -> list[np.ndarray]:
    """Frames enlarged ``scale`` times with the current subtask, plan and action written over them."""
    from PIL import Image, ImageDraw

    out = []
    for frame, (subtask, plan, action) in zip(frames, overlays):
        img = Image.fromarray(np.asarray(frame)).resize((frame.shape[1] * scale, frame.shape[0] * scale), Image.NEAREST)
        canvas = Image.new("RGB", (img.width, img.height + 54), "white")
        canvas.paste(img, (0, 0))
        d = ImageDraw.Draw(canvas)
        d.text((4, img.height + 2), (subtask or "")[:48], fill="black")
        d.text((4, img.height + 18), (plan or "")[:48], fill=(60, 60, 60))
        if action is not None:
            d.text((4, img.height + 34), str(action), fill=(0, 0, 160))
        out.append(np.asarray(canvas))
    return out


def rollout_table(row: dict):
    """The data behind a rollout GIF: one row per frame with what ``annotate_frames`` writes on it
    (subtask, motion plan, action), and the episode's task, policy, seed and score."""
    import pandas as pd

    if "overlays" not in row:
        raise ValueError("this episode row was not recorded: run it with run_episode(..., record=True)")
    table = pd.DataFrame(
        [
            (i, subtask, plan, None if action is None else [float(v) for v in action])
            for i, (subtask, plan, action) in enumerate(row["overlays"])
        ],
        columns=["frame", "subtask", "plan", "action"],
    )
    for key in ("task", "policy", "seed", "score"):
        if key in row:
            table[key] = row[key]
    return table


def save_rollout_gif(frames, overlays, path: str | os.PathLike, fps: int = 8, scale: int = 4) -> Path:
    """The rollout viewer as a GIF (``annotate_frames``), written atomically."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in annotate_frames(frames, overlays, scale)]
    with atomic_path(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
