"""Robot trajectories: the ``Trajectory`` type, validation, and readers/writers.

A trajectory is tau = {(o_t, a_t)} with a main-task instruction L (paper Sec. 3.2):

- ``images``: (T+1, H, W, 3) or (T, H, W, 3) uint8 RGB observations;
- ``actions``: (T, 4) float rows [dx, dy, dz, gripper], metres in the robot base frame
  (+x forward, +y left, +z up), gripper 1 open / 0 closed. 7-D Bridge V2 actions
  [dx, dy, dz, droll, dpitch, dyaw, gripper] are reduced to columns [0, 1, 2, 6].

What a ``Trajectory`` accepts (checked on construction, ``TrajectoryError`` otherwise):

- real numbers only (no complex, string or boolean arrays), all finite;
- displacements of at most ``actions.MAX_DISPLACEMENT`` (0.1 m) per action and axis: a larger one
  is almost always a unit mix-up (centimetres, or absolute positions instead of deltas);
- a gripper of exactly 0 or 1, the paper's format (App. A.2). A continuous gripper log, such as
  Bridge V2's raw channel, is binarised when it is read (``binarise_gripper``, threshold
  ``GRIPPER_THRESHOLD``) and its raw values are kept in ``metadata['raw_gripper']``; otherwise every
  tiny change of the value would cut a merged action chunk (``actions.merge_chunk``);
- uint8 RGB frames of at least 1 x 1 pixel. Arrays are copied, so changing the caller's array later
  never changes the trajectory.

Formats:

- Bridge V2 raw folders (``images0/im_0.jpg ...``, ``policy_out.pkl``, ``lang.txt``):
  ``read_bridge_trajectory`` / ``write_bridge_trajectory``.
- Our own: a Hugging Face ``datasets`` dataset saved as parquet with an Image feature:
  ``save_trajectories`` / ``load_trajectories`` (``datasets.load_dataset('parquet', ...)`` reads it).
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.actions import GRIPPER_VALUES, MAX_DISPLACEMENT
from ..core.errors import UserInputError
from ..core.storage import atomic_path

#: Bridge V2 7-D action columns kept for the 4-DoF robot: dx, dy, dz, gripper (App. A.1).
BRIDGE_ACTION_COLUMNS = (0, 1, 2, 6)
#: Ours (the paper gives none): a continuous gripper value at or above this is open (1), below it
#: closed (0). Bridge V2 logs the commanded opening in [0, 1], 1 open.
GRIPPER_THRESHOLD = 0.5


def binarise_gripper(values, threshold: float = GRIPPER_THRESHOLD) -> np.ndarray:
    """Gripper values mapped to the paper's {0, 1}: 1.0 where ``value >= threshold``, else 0.0."""
    return (np.asarray(values, dtype=np.float64) >= threshold).astype(np.float64)


class TrajectoryError(UserInputError):
    """A trajectory whose arrays or files are malformed; the message says which and how."""


@dataclass
class Trajectory:
    """One demonstration: observations, 4-DoF actions, and the main-task instruction.

    Attributes:
        images: (T+1, H, W, 3) or (T, H, W, 3) uint8; frame t is the observation before action t.
        actions: (T, 4) float64 [dx, dy, dz, gripper]; metres, gripper in [0, 1].
        instruction: the main task L, e.g. 'put the carrot on the plate'.
        trajectory_id: a unique name (used to resume relabeling).
        metadata: anything else (source path, ground-truth segmentation of synthetic data, ...).
    """

    images: np.ndarray
    actions: np.ndarray
    instruction: str
    trajectory_id: str = "trajectory"
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.actions = _as_actions(self.actions, self.trajectory_id)
        self.images = _as_images(self.images, self.trajectory_id)
        self.validate()

    @property
    def num_steps(self) -> int:
        """T, the number of actions."""
        return len(self.actions)

    def frame(self, t: int) -> np.ndarray:
        """The observation before action ``t`` (``t == T`` is the final frame when there is one)."""
        return self.images[min(t, len(self.images) - 1)]

    def validate(self) -> "Trajectory":
        """Raise ``TrajectoryError`` naming the problem; return ``self`` when all is well."""
        tid = self.trajectory_id
        if not isinstance(self.instruction, str) or not self.instruction.strip():
            raise TrajectoryError(
                f"trajectory {tid!r}: the instruction is empty; every trajectory needs its main task L"
            )
        if not isinstance(self.trajectory_id, str) or not self.trajectory_id:
            raise TrajectoryError("trajectory_id must be a non-empty string")
        t = len(self.actions)
        if t == 0:
            raise TrajectoryError(f"trajectory {tid!r} is empty: it has no actions")
        if not np.isfinite(self.actions).all():
            bad = np.argwhere(~np.isfinite(self.actions))[0]
            raise TrajectoryError(
                f"trajectory {tid!r}: action {bad[0]} value {bad[1]} is {self.actions[tuple(bad)]}; actions must be finite"
            )
        grip = self.actions[:, 3]
        bad_grip = ~np.isin(grip, GRIPPER_VALUES)
        if bad_grip.any():
            i = int(np.argmax(bad_grip))
            raise TrajectoryError(
                f"trajectory {tid!r}: gripper of action {i} is {grip[i]}; it must be 0 (closed) or 1 (open) "
                f"(binarise a continuous log with data.trajectories.binarise_gripper)"
            )
        big = np.abs(self.actions[:, :3]) > MAX_DISPLACEMENT
        if big.any():
            i, k = (int(x) for x in np.argwhere(big)[0])
            raise TrajectoryError(
                f"trajectory {tid!r}: action {i} moves {self.actions[i, k]} m along {'xyz'[k]}; one action moves at most "
                f"{MAX_DISPLACEMENT} m (are these centimetres, or absolute positions instead of displacements?)"
            )
        n = len(self.images)
        if n not in (t, t + 1):
            raise TrajectoryError(
                f"trajectory {tid!r} has {n} images for {t} actions; expected {t} or {t + 1} (one observation before each action, optionally the final one)"
            )
        return self

    def to_dict(self) -> dict:
        """Plain-Python row for ``datasets`` (images as PIL, actions as lists, metadata as JSON)."""
        from PIL import Image

        return {
            "trajectory_id": self.trajectory_id,
            "instruction": self.instruction,
            "images": [Image.fromarray(im) for im in self.images],
            "actions": self.actions.tolist(),
            "metadata": json.dumps(self.metadata, default=_json_default),
        }


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"metadata value of type {type(obj).__name__} is not JSON-serialisable")


def _as_actions(actions, tid) -> np.ndarray:
    try:
        raw = np.asarray(actions)
    except (TypeError, ValueError) as exc:  # ragged rows
        raise TrajectoryError(f"trajectory {tid!r}: actions are not a numeric array ({exc})") from None
    if raw.dtype.kind not in "iuf" and raw.size:
        kind = {"c": "complex", "b": "boolean", "U": "text", "S": "bytes", "O": "Python objects"}.get(
            raw.dtype.kind, str(raw.dtype)
        )
        raise TrajectoryError(
            f"trajectory {tid!r}: actions are not a numeric array (they hold {kind}); use real numbers"
        )
    arr = np.array(raw, dtype=np.float64)  # a copy: later changes to the caller's array do not reach us
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 4)
    if arr.ndim != 2:
        raise TrajectoryError(f"trajectory {tid!r}: actions must be a (T, 4) array, got shape {arr.shape}")
    if arr.shape[1] == 7:
        arr = arr[:, list(BRIDGE_ACTION_COLUMNS)]
    if arr.shape[1] != 4:
        raise TrajectoryError(
            f"trajectory {tid!r}: actions must have 4 columns [dx, dy, dz, gripper] (or 7 Bridge columns), got shape {arr.shape}"
        )
    return arr


def _as_images(images, tid) -> np.ndarray:
    fresh = isinstance(images, (list, tuple))  # stacked here: already our own copy
    if fresh:
        frames = [np.asarray(im.convert("RGB")) if hasattr(im, "convert") else np.asarray(im) for im in images]
        shapes = {f.shape for f in frames}
        if len(shapes) > 1:
            raise TrajectoryError(f"trajectory {tid!r}: frames differ in shape: {sorted(shapes)}")
        images = np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8)
    arr = np.asarray(images)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise TrajectoryError(f"trajectory {tid!r}: images must be (N, H, W, 3) RGB, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        raise TrajectoryError(f"trajectory {tid!r}: images must be uint8, got {arr.dtype}")
    if len(arr) and (arr.shape[1] == 0 or arr.shape[2] == 0):
        raise TrajectoryError(
            f"trajectory {tid!r}: images are {arr.shape[1]} x {arr.shape[2]} pixels; frames need at least 1 x 1"
        )
    return arr if fresh else arr.copy()  # the caller keeps its array; ours does not change with it


# --- Bridge V2 raw folders -------------------------------------------------------------------


def _frame_index(path: Path) -> int:
    m = re.fullmatch(r"im_(\d+)\.(jpg|jpeg|png)", path.name)
    if m is None:
        raise TrajectoryError(
            f"unexpected image file {path.name!r} in {path.parent}; Bridge frames are named im_<t>.jpg"
        )
    return int(m.group(1))


def read_bridge_trajectory(
    folder: str | os.PathLike,
    camera: str = "images0",
    trajectory_id: str | None = None,
    gripper_threshold: float = GRIPPER_THRESHOLD,
) -> Trajectory:
    """Read one Bridge V2 raw trajectory folder.

    Expects ``<folder>/<camera>/im_0.jpg ...``, ``<folder>/policy_out.pkl`` (a list of per-step dicts
    whose ``actions`` entry has 7 floats) and ``<folder>/lang.txt`` whose first line is the
    instruction (UTF-8; a byte-order mark is dropped). Actions are reduced to [dx, dy, dz, gripper];
    the continuous gripper channel is binarised at ``gripper_threshold`` (``binarise_gripper``) and
    its raw values are kept in ``metadata['raw_gripper']``.

    Raises:
        TrajectoryError: naming the file and what is wrong with it (missing, not UTF-8, a frame
            that cannot be decoded, steps without 7 action values, ...).
    """
    from PIL import Image

    folder = Path(folder).expanduser()
    tid = trajectory_id or folder.name
    if not folder.is_dir():
        raise TrajectoryError(f"{folder} is not a directory")
    lang = folder / "lang.txt"
    if not lang.exists():
        raise TrajectoryError(f"{folder}: lang.txt is missing (its first line is the instruction)")
    try:
        lines = lang.read_text(
            encoding="utf-8-sig"
        ).splitlines()  # -sig: a byte-order mark is not part of the instruction
    except UnicodeDecodeError as exc:
        raise TrajectoryError(
            f"{lang} is not UTF-8 text (byte {exc.start} is {exc.object[exc.start : exc.start + 1]!r}); save it as UTF-8"
        ) from None
    instruction = lines[0].strip() if lines else ""
    if not instruction:
        raise TrajectoryError(f"{lang}: the first line is empty; it must hold the instruction")
    pkl = folder / "policy_out.pkl"
    if not pkl.exists():
        raise TrajectoryError(f"{folder}: policy_out.pkl is missing")
    try:
        with open(pkl, "rb") as fh:
            steps = pickle.load(fh)
    except Exception as exc:  # a truncated or foreign pickle
        raise TrajectoryError(f"{pkl}: cannot be unpickled ({type(exc).__name__}: {exc})") from None
    if not isinstance(steps, Sequence) or not steps:
        raise TrajectoryError(f"{pkl}: expected a non-empty list of per-step dicts, got {type(steps).__name__}")
    rows = []
    for t, step in enumerate(steps):
        if not isinstance(step, dict) or "actions" not in step:
            raise TrajectoryError(f"{pkl}: step {t} has no 'actions' key")
        try:
            a = np.asarray(step["actions"], dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise TrajectoryError(f"{pkl}: step {t} actions are not 7 numbers ({exc})") from None
        if a.shape != (7,):
            raise TrajectoryError(f"{pkl}: step {t} has {a.size} action values, expected 7")
        rows.append(a)
    cam = folder / camera
    if not cam.is_dir():
        raise TrajectoryError(f"{folder}: camera folder {camera!r} is missing")
    files = sorted((p for p in cam.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")), key=_frame_index)
    indices = [_frame_index(p) for p in files]
    if indices != list(range(len(files))):
        missing = sorted(set(range(max(indices, default=-1) + 1)) - set(indices))
        raise TrajectoryError(f"{cam}: frames are not contiguous from im_0 (missing {missing[:5]})")
    images = []
    for p in files:
        try:
            with Image.open(p) as im:
                images.append(np.asarray(im.convert("RGB")))
        except (
            OSError,
            SyntaxError,
            ValueError,
        ) as exc:  # truncated or not an image (PIL raises OSError, sometimes SyntaxError)
            raise TrajectoryError(
                f"{p}: the image cannot be read ({type(exc).__name__}: {exc}); re-export the frame or drop the trajectory"
            ) from None
    actions = np.stack(rows)[:, list(BRIDGE_ACTION_COLUMNS)]
    raw_gripper = actions[:, 3].copy()
    actions[:, 3] = binarise_gripper(raw_gripper, gripper_threshold)
    meta = {
        "source": "bridge_v2",
        "path": folder.name,
        "gripper_threshold": gripper_threshold,
        "raw_gripper": raw_gripper.tolist(),
    }
    return Trajectory(images, actions, instruction, tid, meta)


def write_bridge_trajectory(traj: Trajectory, folder: str | os.PathLike, camera: str = "images0") -> Path:
    """Write a trajectory as a Bridge V2 raw folder (7-D actions with zero rotations)."""
    from PIL import Image

    folder = Path(folder)
    (folder / camera).mkdir(parents=True, exist_ok=True)
    for t, im in enumerate(traj.images):
        Image.fromarray(im).save(folder / camera / f"im_{t}.jpg", quality=95)
    steps = []
    for a in traj.actions:
        steps.append({"actions": np.array([a[0], a[1], a[2], 0.0, 0.0, 0.0, a[3]], dtype=np.float64)})
    with open(folder / "policy_out.pkl", "wb") as fh:
        pickle.dump(steps, fh)
    (folder / "lang.txt").write_text(traj.instruction + "\n", encoding="utf-8")
    return folder


@dataclass(frozen=True)
class BridgeFolder:
    """A Bridge V2 raw trajectory on disk, read only when ``load()`` is called.

    ``relabel`` skips finished ids without reading their images and records a folder that fails
    to load as a failure instead of stopping the run.
    """

    path: Path
    trajectory_id: str
    camera: str = "images0"

    gripper_threshold: float = GRIPPER_THRESHOLD

    def load(self) -> Trajectory:
        return read_bridge_trajectory(
            self.path, self.camera, trajectory_id=self.trajectory_id, gripper_threshold=self.gripper_threshold
        )


def bridge_folders(root: str | os.PathLike, camera: str = "images0") -> list[BridgeFolder]:
    """Every Bridge raw trajectory under ``root`` (any folder holding ``policy_out.pkl``), unread.

    ``~`` is expanded. Raises ``FileNotFoundError`` when ``root`` is not a folder (a mistyped path
    would otherwise give an empty list).
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder: pass the folder that holds the Bridge V2 raw trajectories")
    return [
        BridgeFolder(
            pkl.parent,
            str(pkl.parent.relative_to(root)).replace(os.sep, "__") if pkl.parent != root else root.name,
            camera,
        )
        for pkl in sorted(root.rglob("policy_out.pkl"))
    ]


def read_bridge_folders(root: str | os.PathLike, camera: str = "images0") -> Iterable[Trajectory]:
    """Yield every Bridge raw trajectory under ``root``, read (raises on the first malformed one)."""
    for folder in bridge_folders(root, camera):
        yield folder.load()


# --- our format: a datasets dataset in parquet ------------------------------------------------


def trajectory_features():
    """The ``datasets.Features`` of a trajectory table."""
    import datasets

    return datasets.Features(
        {
            "trajectory_id": datasets.Value("string"),
            "instruction": datasets.Value("string"),
            "images": datasets.Sequence(datasets.Image()),
            "actions": datasets.Sequence(datasets.Sequence(datasets.Value("float64"))),
            "metadata": datasets.Value("string"),
        }
    )


def trajectories_to_dataset(trajectories: Iterable[Trajectory]):
    """A ``datasets.Dataset`` with one row per trajectory."""
    import datasets

    return datasets.Dataset.from_list([t.to_dict() for t in trajectories], features=trajectory_features())


def trajectory_from_row(row: dict) -> Trajectory:
    """Inverse of ``Trajectory.to_dict`` (accepts decoded PIL images or ``{'bytes': ...}`` dicts)."""
    from PIL import Image

    frames = []
    for im in row["images"]:
        if isinstance(im, dict):
            im = Image.open(io.BytesIO(im["bytes"]))
        frames.append(np.asarray(im.convert("RGB")))
    meta = row.get("metadata") or "{}"
    return Trajectory(
        frames,
        row["actions"],
        row["instruction"],
        row["trajectory_id"],
        json.loads(meta) if isinstance(meta, str) else dict(meta),
    )


def save_trajectories(trajectories: Iterable[Trajectory], path: str | os.PathLike) -> Path:
    """Write trajectories to one parquet file, atomically (temporary file, then rename)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        trajectories_to_dataset(trajectories).to_parquet(str(tmp))
    return path


def load_trajectories(path: str | os.PathLike) -> list[Trajectory]:
    """Read trajectories written by ``save_trajectories`` (a parquet file or a folder of them)."""
    import datasets

    path = Path(path).expanduser()
    files = sorted(str(p) for p in path.glob("*.parquet")) if path.is_dir() else [str(path)]
    if not files or not all(Path(f).exists() for f in files):
        raise FileNotFoundError(f"no trajectory parquet file at {path}")
    import pyarrow.parquet as pq

    for f in files:  # a clear error for a file that is not ours, before datasets' own
        try:
            columns = set(pq.read_schema(f).names)
        except Exception as exc:  # noqa: BLE001 - pyarrow raises several kinds for a damaged or foreign file
            raise TrajectoryError(f"{f} is not a readable parquet file ({type(exc).__name__}: {exc})") from None
        missing = {"trajectory_id", "instruction", "images", "actions"} - columns
        if missing:
            raise TrajectoryError(
                f"{f} is not a trajectory table: it lacks the column(s) {', '.join(sorted(missing))} (write one with save_trajectories)"
            )
    ds = datasets.load_dataset("parquet", data_files=files, split="train")
    ds = ds.cast(trajectory_features())
    return [trajectory_from_row(r) for r in ds]
