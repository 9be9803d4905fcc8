"""Relabeling robot trajectories into D_lan (paper Sec. 3.2, App. A.1): the resumable job and D_lan I/O.

``relabel`` runs an annotator (``data.annotators``: the rule annotator or the paper's LLM route) over
many trajectories and writes D_lan as parquet shards, resumably; ``load_dlan`` reads it back, and
``annotate_trajectory`` annotates one trajectory in memory.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import SettingsMismatch, UserInputError
from ..core.storage import (
    TMP_SUFFIX,
    append_jsonl,
    atomic_path,
    check_settings,
    read_jsonl,
    read_pickle,
    rewrite_jsonl,
    write_pickle,
)
from .annotation import (
    AnnotatedTrajectory,
    Step,
    validate_annotation,
)
from .trajectories import Trajectory

__all__ = [
    "relabel",
    "RelabelReport",
    "load_dlan",
    "annotate_trajectory",
    "dlan_features",
    "trajectory_fingerprint",
    "annotator_settings",
]


# --- the annotator prompt ----------------------------------------------------------------------


# --- the rule-based annotator ------------------------------------------------------------------


# --- the LLM annotator -------------------------------------------------------------------------


# --- scoring an annotator against ground truth -----------------------------------------------


# --- D_lan on disk ----------------------------------------------------------------------------


def dlan_features():
    import datasets

    step = {
        "step_description": datasets.Value("string"),
        "reasoning": datasets.Value("string"),
        "main_movements": datasets.Value("string"),
        "actions": datasets.Sequence(datasets.Sequence(datasets.Value("float64"))),
        "start": datasets.Value("int64"),
    }
    return datasets.Features(
        {
            "trajectory_id": datasets.Value("string"),
            "instruction": datasets.Value("string"),
            "steps": [step],  # a list of structs (datasets.Sequence of a dict would want a dict of lists)
            "observations": datasets.Sequence(datasets.Image()),
            "annotator": datasets.Value("string"),
            "metadata": datasets.Value("string"),
            "fingerprint": datasets.Value("string"),  # trajectory_fingerprint of the source trajectory
        }
    )


def _dlan_row(traj: Trajectory, steps: list[Step], annotator_name: str) -> dict:
    """One D_lan row; observations stay arrays until the shard is written (``_shard_rows``)."""
    return {
        "trajectory_id": traj.trajectory_id,
        "instruction": traj.instruction,
        # keep the logged values at full precision; the annotator's copy matched them at 3 decimals
        "steps": [dict(s.to_dict(), actions=traj.actions[s.start : s.end].tolist()) for s in steps],
        "observations": [traj.frame(s.start) for s in steps] + [traj.frame(traj.num_steps)],
        "annotator": annotator_name,
        "metadata": json.dumps(traj.metadata, default=lambda o: o.item() if hasattr(o, "item") else str(o)),
        "fingerprint": trajectory_fingerprint(traj),
    }


def _shard_rows(rows: list[dict]) -> list[dict]:
    from PIL import Image

    return [dict(r, observations=[Image.fromarray(np.asarray(o)) for o in r["observations"]]) for r in rows]


def trajectory_fingerprint(traj: Trajectory) -> str:
    """A short hash of what a trajectory is (instruction, actions, frames): D_lan rows record it, so
    that a resumed ``relabel`` notices when an id now names a different trajectory."""
    from ..core.fingerprint import fingerprint

    actions = np.ascontiguousarray(traj.actions, dtype=np.float64).tobytes()
    frames = np.ascontiguousarray(traj.images).tobytes()
    return fingerprint(("trajectory", traj.instruction, traj.images.shape), (("actions", actions), ("frames", frames)))


def annotator_settings(annotator) -> dict:
    """What defines an annotator's output, for ``relabel.json``: its ``settings()`` if it has one,
    else its name, type, and the plain fields of a dataclass (counters left out), and its backend's
    model and temperature when it has a backend."""
    if hasattr(annotator, "settings"):
        return dict(annotator.settings())
    out = {"name": getattr(annotator, "name", type(annotator).__name__), "type": type(annotator).__name__}
    if dataclasses.is_dataclass(annotator):
        for f in dataclasses.fields(annotator):
            value = getattr(annotator, f.name)
            if f.name not in ("attempts", "retries") and isinstance(value, (int, float, str, bool, type(None))):
                out[f.name] = value
    backend = getattr(annotator, "backend", None)
    if backend is not None:
        out["backend"] = {k: getattr(backend, k) for k in ("model", "temperature") if hasattr(backend, k)} or type(
            backend
        ).__name__
    return out


@dataclass
class RelabelReport:
    """What a ``relabel`` run did. ``failures`` maps trajectory id -> reason."""

    out_dir: Path
    written: int = 0
    skipped: int = 0
    failed: int = 0
    failures: dict = field(default_factory=dict)
    seconds: float = 0.0

    def __str__(self):
        return f"relabel -> {self.out_dir}: {self.written} written, {self.skipped} already done, {self.failed} failed ({self.seconds:.1f} s)"


#: Version of the D_lan folder layout, recorded in ``relabel.json`` and checked on resume.
DLAN_FORMAT = 2


def _shard_index(path: Path) -> dict[str, str]:
    """trajectory id -> fingerprint of the rows of one finished shard."""
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=["trajectory_id", "fingerprint"])
    return dict(zip(table.column("trajectory_id").to_pylist(), table.column("fingerprint").to_pylist()))


class _Staging:
    """Annotated rows kept one file each (``out/staging/<hash>.pkl``) until their shard is written."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)

    def path(self, tid: str) -> Path:
        return self.folder / (hashlib.blake2b(tid.encode("utf-8"), digest_size=10).hexdigest() + ".pkl")

    def put(self, row: dict) -> None:
        write_pickle(self.path(row["trajectory_id"]), row)

    def get(self, tid: str) -> dict | None:
        path = self.path(tid)
        if not path.exists():
            return None
        row = read_pickle(path)
        return row if row["trajectory_id"] == tid else None

    def drop(self, tids) -> None:
        for tid in tids:
            self.path(tid).unlink(missing_ok=True)


def relabel(
    trajectories: Iterable,
    annotator,
    out_dir: str | os.PathLike,
    shard_size: int = 64,
    retry_failed: bool = False,
    progress: bool = True,
    total: int | None = None,
) -> RelabelReport:
    """Annotate trajectories into D_lan under ``out_dir``, resumably.

    Layout: ``out_dir/data/shard-NNNNN.parquet`` (one row per annotated trajectory, loadable with
    ``datasets.load_dataset('parquet', data_files=...)``), ``out_dir/failures.jsonl`` (trajectory
    id and reason for each one that could not be annotated) and ``out_dir/relabel.json`` (the
    annotator's settings).

    Nothing is lost and nothing is mixed:

    - each annotation is kept at once in ``out_dir/staging/`` (written atomically), so a Ctrl-C or a
      kill at any moment loses at most the trajectory being annotated; a shard is written whole
      (temporary file, then rename) from ``shard_size`` of them, in input order;
    - a rerun skips the trajectories already in a shard (and, unless ``retry_failed``, those recorded
      as failed), takes the staged ones back without annotating them again, and writes the same
      shards, byte for byte, as an uninterrupted run;
    - a rerun with another annotator or annotator settings raises ``SettingsMismatch`` before any
      work (another ``shard_size`` only groups the rows still to write differently); so does an id whose trajectory is not the one annotated
      under it before (rows record a ``fingerprint`` of the trajectory; lazy references are checked
      when they are read, so the ones skipped unread are not).

    Args:
        trajectories: ``Trajectory`` objects, or lazy references with ``trajectory_id`` and
            ``load()`` (e.g. ``trajectories.bridge_folders(root)``), which are read only when needed; one
            that fails to load is recorded as a failure.
        annotator: anything with ``annotate(trajectory) -> list[Step]`` (and optionally ``name``
            and ``settings()``).
    """
    import datasets
    from tqdm.auto import tqdm

    if isinstance(shard_size, bool) or not isinstance(shard_size, int) or shard_size < 1:
        raise UserInputError(f"shard_size must be an integer >= 1, got {shard_size!r}")
    out = Path(out_dir).expanduser()
    data_dir = out / "data"
    if not (out / "relabel.json").exists() and any(data_dir.glob("*.parquet")):
        raise SettingsMismatch(
            f"{out} holds D_lan shards but no relabel.json (an older layout); use another folder or delete it"
        )
    name = getattr(annotator, "name", type(annotator).__name__)
    check_settings(
        out, {"format": DLAN_FORMAT, "annotator": annotator_settings(annotator)}, name="relabel.json", what="D_lan"
    )
    shards = sorted(data_dir.glob("shard-*.parquet"))
    done = {tid: fp for p in shards for tid, fp in _shard_index(p).items()}
    fail_path = out / "failures.jsonl"
    failure_records = read_jsonl(fail_path)
    previous_failures = {r["trajectory_id"]: r for r in failure_records}
    prechecked = isinstance(trajectories, Sequence)
    if prechecked:  # check what can be checked before any work (and before anything is tidied)
        for traj in trajectories:
            if isinstance(traj, Trajectory):
                _check_same(out, traj, done, previous_failures)
    data_dir.mkdir(parents=True, exist_ok=True)
    for tmp in data_dir.glob("*" + TMP_SUFFIX):
        tmp.unlink()  # a shard cut short by a kill; its rows are still staged
    if fail_path.exists():
        rewrite_jsonl(fail_path, failure_records)  # without a line cut short by a kill
    staging = _Staging(out / "staging")
    staging.drop(done)  # rows staged before a kill that came just after their shard was written
    next_shard = 1 + max((int(p.stem.split("-")[1]) for p in shards), default=-1)
    report = RelabelReport(out)
    t0 = time.perf_counter()
    buffer: list[dict] = []
    seen: set[str] = set()

    def flush():
        nonlocal next_shard, buffer
        if not buffer:
            return
        path = data_dir / f"shard-{next_shard:05d}.parquet"
        with atomic_path(path) as tmp:
            datasets.Dataset.from_list(_shard_rows(buffer), features=dlan_features()).to_parquet(str(tmp))
        staging.drop(r["trajectory_id"] for r in buffer)
        next_shard += 1
        report.written += len(buffer)
        buffer = []

    bar = tqdm(trajectories, total=total, desc=f"relabel ({name})", unit="traj", disable=not progress)
    try:
        for traj in bar:
            tid = traj.trajectory_id
            if tid in seen:
                raise UserInputError(
                    f"trajectory id {tid!r} appears twice in the input; ids must be unique to resume safely"
                )
            seen.add(tid)
            if tid in done or (tid in previous_failures and not retry_failed):
                if isinstance(traj, Trajectory) and not prechecked:
                    _check_same(out, traj, done, previous_failures)
                report.skipped += 1
                continue
            row = staging.get(tid)
            if row is None:
                try:
                    if not isinstance(traj, Trajectory):
                        traj = traj.load()
                    steps = annotator.annotate(traj)
                    steps = validate_annotation(steps, traj)
                except Exception as exc:  # recorded, not fatal: one bad trajectory must not stop a long run
                    reason = f"{type(exc).__name__}: {exc}"
                    report.failed += 1
                    report.failures[tid] = reason
                    fp = trajectory_fingerprint(traj) if isinstance(traj, Trajectory) else None
                    append_jsonl(fail_path, {"trajectory_id": tid, "reason": reason, "fingerprint": fp}, sync=True)
                    continue
                row = _dlan_row(traj, steps, name)
                staging.put(row)
            elif isinstance(traj, Trajectory) and row["fingerprint"] != trajectory_fingerprint(traj):
                raise SettingsMismatch(
                    f"{out}: the annotation staged for {tid!r} was made from another trajectory of that id; use another folder or delete it"
                )
            buffer.append(row)
            if len(buffer) >= shard_size:
                flush()
            bar.set_postfix(
                written=report.written + len(buffer), failed=report.failed, refresh=False
            )  # shown at the next tick, with the count
        flush()
    finally:
        bar.close()
    report.seconds = time.perf_counter() - t0
    return report


def _check_same(out: Path, traj: Trajectory, done: dict, failures: dict) -> None:
    """Raise ``SettingsMismatch`` when ``out`` holds a row (or failure) for this id made from another trajectory."""
    tid = traj.trajectory_id
    old = done.get(tid) or (failures.get(tid) or {}).get("fingerprint")
    if old is not None and old != trajectory_fingerprint(traj):
        raise SettingsMismatch(
            f"{out} holds {tid!r} annotated from another trajectory of that id (other actions, frames or "
            "instruction, e.g. demonstrations made with another image size); use another folder or delete it"
        )


def load_dlan(out_dir: str | os.PathLike) -> list[AnnotatedTrajectory]:
    """Read D_lan written by ``relabel`` into ``AnnotatedTrajectory`` objects."""
    import datasets

    out_dir = Path(out_dir).expanduser()
    files = sorted(str(p) for p in (out_dir / "data").glob("shard-*.parquet"))
    if not files:
        raise FileNotFoundError(f"no D_lan shards under {out_dir / 'data'}; run relabel() first")
    ds = datasets.load_dataset("parquet", data_files=files, split="train")
    result = []
    for row in ds:
        steps = [Step.from_dict(s) for s in _unzip(row["steps"])]
        obs = [np.asarray(im.convert("RGB")) for im in row["observations"]]
        result.append(
            AnnotatedTrajectory(
                row["trajectory_id"], row["instruction"], steps, obs, json.loads(row["metadata"] or "{}")
            )
        )
    return result


def _unzip(steps):
    """datasets may give a Sequence of structs as a dict of lists; return a list of dicts."""
    if isinstance(steps, dict):
        keys = list(steps)
        return [dict(zip(keys, vals)) for vals in zip(*(steps[k] for k in keys))]
    return steps


def annotate_trajectory(trajectory: Trajectory, annotator) -> AnnotatedTrajectory:
    """Annotate one trajectory in memory (no files): the D_lan element ``relabel`` would write."""
    steps = validate_annotation(annotator.annotate(trajectory), trajectory)
    steps = [
        Step(s.step_description, s.reasoning, s.main_movements, trajectory.actions[s.start : s.end].tolist(), s.start)
        for s in steps
    ]
    obs = [trajectory.frame(s.start) for s in steps] + [trajectory.frame(trajectory.num_steps)]
    return AnnotatedTrajectory(trajectory.trajectory_id, trajectory.instruction, steps, obs, dict(trajectory.metadata))
