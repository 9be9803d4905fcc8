"""Files that survive an interruption: atomic writes, JSON-lines logs, settings checked on resume.

Every long job (demos, relabel, pretrain, finetune, run_suite) writes through these helpers, so
that a job killed at any instant (Ctrl-C or SIGKILL) leaves either the old file or the new one,
never half of one, and resumes from what it wrote:

- ``atomic_path`` / ``atomic_write_text`` / ``atomic_dir``: write to a temporary name beside the
  target, then ``os.replace`` it into place (a rename is atomic on one file system);
- ``append_jsonl`` / ``read_jsonl`` / ``rewrite_jsonl``: append-only logs whose reader drops a last
  line cut short by a kill;
- ``write_pickle`` / ``read_pickle``: finished work items staged until their shard is written;
- ``check_settings``: the settings a folder was made with, written on the first run and compared
  on every later one (``SettingsMismatch`` names the differing keys);
- ``deferred_interrupt``: a Ctrl-C that arrives while a file is being renamed into place takes
  effect right after it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import threading
from pathlib import Path

from .errors import SettingsMismatch

TMP_SUFFIX = ".tmp"


def tmp_path(path: str | os.PathLike) -> Path:
    """The temporary name ``atomic_path`` writes ``path`` under (``<name>.tmp`` beside it)."""
    path = Path(path)
    return path.with_name(path.name + TMP_SUFFIX)


@contextlib.contextmanager
def deferred_interrupt():
    """Hold a SIGINT (Ctrl-C) that arrives inside the block until the block ends, then raise it.

    Used around the few lines that move finished files into place, so that a Ctrl-C never leaves
    a job between 'written' and 'recorded'. Outside the main thread it does nothing (signal
    handlers can only be set there).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []
    previous = signal.signal(signal.SIGINT, lambda *a: received.append(a))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if received:
        raise KeyboardInterrupt


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path to write ``path``'s new content to; on success it replaces ``path``.

    If the block raises, the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    try:
        yield tmp
        with deferred_interrupt():
            os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def atomic_write_json(path: str | os.PathLike, value, indent: int | None = 1) -> Path:
    """Write ``value`` as JSON to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(value, indent=indent, default=_json_default) + "\n")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike):
    """Yield a temporary folder to fill; on success it replaces the folder ``path``.

    A kill while filling leaves ``path`` as it was (and a ``<name>.tmp`` folder that the next
    call clears). Replacing an existing folder takes two renames (old aside, new in); a kill
    between them leaves no ``path``, which a resumable job simply writes again.
    """
    path = Path(path)
    tmp, old = tmp_path(path), path.with_name(path.name + ".old")
    for stale in (tmp, old):
        if stale.exists():
            shutil.rmtree(stale)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        with deferred_interrupt():
            if path.exists():
                os.replace(path, old)
            os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_pickle(path: str | os.PathLike, value) -> Path:
    """Keep a Python object on disk, compressed, atomically: the staging of finished work items
    (an episode, an annotation) until the shard that holds them is written."""
    import pickle
    import zlib

    with atomic_path(path) as tmp:
        tmp.write_bytes(zlib.compress(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL), 1))
    return Path(path)


def read_pickle(path: str | os.PathLike):
    """The object ``write_pickle`` kept at ``path`` (only ever read back by the job that wrote it)."""
    import pickle
    import zlib

    return pickle.loads(zlib.decompress(Path(path).read_bytes()))


def _json_default(obj):
    if hasattr(obj, "item"):  # numpy scalars
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"a value of type {type(obj).__name__} is not JSON-serialisable")


def append_jsonl(path: str | os.PathLike, record: dict, sync: bool = False) -> None:
    """Append one JSON line to ``path`` (``sync``: flush it to disk before returning)."""
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(record, default=_json_default) + "\n")
        if sync:
            fh.flush()
            os.fsync(fh.fileno())


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The records of a JSON-lines file, in order; ``[]`` if it does not exist.

    A last line cut short by a kill is dropped. A malformed line anywhere else means the file was
    damaged some other way, and raises ``UserInputError`` naming the line.
    """
    from .errors import UserInputError

    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text(encoding="utf-8", errors="replace").split("\n")
    records = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if i >= len(lines) - 1:  # the last line, without its newline: cut short by a kill
                break
            raise UserInputError(
                f"{path}: line {i + 1} is not JSON; the file is damaged (delete it, or that line, to go on)"
            ) from None
    return records


def rewrite_jsonl(path: str | os.PathLike, records) -> Path:
    """Replace a JSON-lines file by ``records``, atomically."""
    return atomic_write_text(path, "".join(json.dumps(r, default=_json_default) + "\n" for r in records))


def _plain(value):
    return json.loads(json.dumps(value, default=_json_default))


def check_settings(
    folder: str | os.PathLike,
    settings: dict,
    name: str = "settings.json",
    what: str = "this job",
    extendable: tuple[str, ...] = (),
) -> dict:
    """Record ``settings`` in ``folder/name`` on the first run; on later runs raise
    ``SettingsMismatch`` if any key differs from what is recorded there.

    Keys in ``extendable`` (numbers that only lengthen a job, such as extra training steps) may
    grow: the record is then updated. Returns the settings as recorded (JSON values). A key present
    on one side only counts as a difference, so that a folder made by another version of a job is
    never silently reused.
    """
    folder = Path(folder)
    path = folder / name
    new = _plain(settings)
    if path.exists():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            raise SettingsMismatch(
                f"{path} is not valid JSON; delete {folder} (or the file) to start {what} again"
            ) from None
        grows = {
            k
            for k in extendable
            if isinstance(old.get(k), (int, float)) and isinstance(new.get(k), (int, float)) and new[k] >= old[k]
        }
        diff = sorted(
            k for k in set(old) | set(new) if old.get(k, "<missing>") != new.get(k, "<missing>") and k not in grows
        )
        if diff:
            shown = "; ".join(
                f"{k}: {old.get(k, '<missing>')!r} there, {new.get(k, '<missing>')!r} now" for k in diff[:4]
            )
            more = f" (and {len(diff) - 4} more)" if len(diff) > 4 else ""
            raise SettingsMismatch(
                f"{folder} holds {what} made with other settings ({shown}{more}); use the same settings, another folder, or delete it"
            )
        if old != new:  # an extendable key grew
            atomic_write_json(path, new)
        return new
    atomic_write_json(path, new)
    return new
