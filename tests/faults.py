"""Fault injection for the long jobs: run a job in a child process and SIGKILL it at a chosen call.

A ``Kill`` names a function by import path (``'os:replace'``, ``'torch:save'``,
``'transformers.trainer_callback:TrainerState.save_to_json'``), a substring that the text of its
arguments must contain, which matching call (``nth``) and when:

- ``before``: the process dies as the call starts (e.g. a temporary file written, not renamed);
- ``after``: it dies as the call returns (e.g. a shard renamed into place, nothing after it done);
- ``during``: the call runs, then the file it wrote is cut short, then the process dies: the state
  of a kill in the middle of a write (a whole new file is cut to half; an append loses half of
  what it added).

The job is a function in ``tests/fault_jobs.py`` called with a folder and keyword arguments.
The kill is real: ``os.kill(os.getpid(), SIGKILL)``, nothing is flushed or cleaned up; with
``signal='SIGINT'`` it is a Ctrl-C instead, which the job may handle on its way out.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent

_CHILD = r"""
import importlib, json, os, signal, sys
sys.path.insert(0, sys.argv[1])
kill = json.loads(os.environ["FAULT_KILL"])
if kill:
    module, attr = kill["target"].split(":")
    owner = importlib.import_module(module)
    *path, name = attr.split(".")
    for p in path:
        owner = getattr(owner, p)
    original = getattr(owner, name)
    seen = [0]

    def _paths(args, kwargs):
        return [str(a) for a in list(args) + list(kwargs.values()) if isinstance(a, (str, os.PathLike)) and os.path.isfile(str(a))]

    def _text(a):  # paths and plain records as text; anything else (tensors, models) by its type
        if isinstance(a, (str, os.PathLike, int, float)):
            return str(a)
        if isinstance(a, dict):
            try:
                return json.dumps(a, default=lambda o: "?")
            except (TypeError, ValueError):
                return "dict"
        return type(a).__name__

    def wrapper(*args, **kwargs):
        hit = kill["match"] in " ".join(_text(a) for a in list(args) + list(kwargs.values()))
        if hit:
            seen[0] += 1
        now = hit and seen[0] == kill["nth"]
        sig = getattr(signal, kill["signal"])
        if now and kill["when"] == "before":
            os.kill(os.getpid(), sig)
        sizes = {p: os.path.getsize(p) for p in _paths(args, kwargs)} if now else {}
        result = original(*args, **kwargs)
        if now and kill["when"] == "during":
            for p in _paths(args, kwargs):
                size, before = os.path.getsize(p), sizes.get(p, 0)
                os.truncate(p, before + max(1, (size - before) // 2) if size > before else size // 2)
        if now:
            os.kill(os.getpid(), sig)  # SIGINT: a KeyboardInterrupt raised right here, as Ctrl-C would
        return result

    setattr(owner, name, wrapper)
import signal
# a Ctrl-C reaches the job as in a terminal, even when the tests run in the background (a shell
# starts background jobs with SIGINT ignored, and Python then installs no KeyboardInterrupt handler)
signal.signal(signal.SIGINT, signal.default_int_handler)
import fault_jobs
getattr(fault_jobs, sys.argv[2])(sys.argv[3], **json.loads(sys.argv[4]))
"""


@dataclass(frozen=True)
class Kill:
    target: str
    match: str = ""
    nth: int = 1
    when: str = "before"  # before | after | during
    signal: str = "SIGKILL"  # or SIGINT: Ctrl-C, which the job may handle


def run_job(job: str, folder, kill: Kill | None = None, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    """Run ``fault_jobs.<job>(folder, **kwargs)`` in a child process, killed as ``kill`` says."""
    env = dict(os.environ, FAULT_KILL=json.dumps(asdict(kill) if kill else None), HF_HUB_OFFLINE="1", TQDM_DISABLE="1")
    return subprocess.run(
        [sys.executable, "-c", _CHILD, str(HERE), job, str(folder), json.dumps(kwargs)],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def killed(result: subprocess.CompletedProcess, kill: Kill) -> bool:
    if kill.signal == "SIGKILL":
        return result.returncode == -9
    return result.returncode in (-2, 130) or "KeyboardInterrupt" in result.stderr


def run_killed_chain(job: str, folder, kills: list[Kill], **kwargs) -> list[int]:
    """Run the job once per kill (each run resuming the last), then once to the end; returns the
    exit codes. Fails if a kill point was never reached or the last run failed."""
    codes = []
    for kill in kills:
        r = run_job(job, folder, kill, **kwargs)
        codes.append(r.returncode)
        assert killed(r, kill), (
            f"{job}: {kill} was never reached (exit {r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
        )
    r = run_job(job, folder, None, **kwargs)
    codes.append(r.returncode)
    assert r.returncode == 0, f"{job} did not finish after the kills:\n{r.stderr[-4000:]}"
    return codes
