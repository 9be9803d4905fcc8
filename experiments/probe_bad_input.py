"""Tries bad input the way a hostile but fair user would, and prints what each gets.

    .venv/bin/python experiments/probe_bad_input.py            # about two minutes

1. The command line: every case of ``tests/cli_cases.py`` run as a real process
   (``python -m vlm2vla_lab.cli``): exit status, lines on stderr, traceback or not, seconds.
2. The parsers on 1 MB adversarial strings: seconds per parser, beside the code-fence regex that
   ``parse_actions`` used before, timed on inputs 300 to 600 times shorter.
3. Values that the action format, ``Trajectory`` and ``validate_annotation`` must refuse.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def probe_cli():
    from cli_cases import CASES, make_fixtures

    print("## 1. Command line: user errors\n")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        make_fixtures(d)
        env = {k: v for k, v in os.environ.items() if k not in ("GEMINI_API_KEY", "GOOGLE_API_KEY")}
        per_area = defaultdict(list)
        print("| area | command | exit | stderr lines | traceback | s | message |")
        print("|---|---|---|---|---|---|---|")
        for area, args, phrase in CASES:
            argv = shlex.split(args.format(d=d))
            t = time.perf_counter()
            r = subprocess.run(
                [sys.executable, "-m", "vlm2vla_lab.cli", *argv], capture_output=True, text=True, cwd=ROOT, env=env
            )
            dt = time.perf_counter() - t
            lines = r.stderr.strip().splitlines()
            ok = r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr and phrase in r.stderr
            per_area[area].append(ok)
            shown = args.replace("{d}/", "")
            message = (lines[-1] if lines else "").replace(str(d) + "/", "").replace("|", "/")
            print(
                f"| {area} | `{shown}` | {r.returncode} | {len(lines)} | {'yes' if 'Traceback' in r.stderr else 'no'} | {dt:.1f} | {message[:140]} |"
            )
        print("\n| area | cases | one line, exit 2, no traceback |")
        print("|---|---|---|")
        for area, oks in per_area.items():
            print(f"| {area} | {len(oks)} | {sum(oks)} |")
        total = sum(len(v) for v in per_area.values())
        print(f"| all | {total} | {sum(sum(v) for v in per_area.values())} |\n")


def probe_parsers():
    from test_bad_input import ADVERSARIAL

    from vlm2vla_lab.core.actions import ActionParseError, parse_actions
    from vlm2vla_lab.data.annotation import AnnotationError, parse_annotation
    from vlm2vla_lab.policy.generation import PolicyOutputError, parse_subtasks
    from vlm2vla_lab.policy.verifiers import parse_verifier_json

    print("## 2. Parsers on 1 MB adversarial strings (seconds)\n")
    parsers = [
        ("parse_actions", parse_actions, ActionParseError),
        ("parse_annotation", parse_annotation, AnnotationError),
        ("parse_subtasks", parse_subtasks, PolicyOutputError),
        ("parse_verifier_json", parse_verifier_json, PolicyOutputError),
    ]
    print("| input | chars | " + " | ".join(p[0] for p in parsers) + " |")
    print("|---|---|" + "---|" * len(parsers))
    for name, text in ADVERSARIAL.items():
        cells = []
        for _, parse, error in parsers:
            t = time.perf_counter()
            try:
                parse(text)
                got = "parsed"
            except error:
                got = ""
            except Exception as exc:  # noqa: BLE001 - reported, not hidden: this is what the probe looks for
                got = f" {type(exc).__name__}!"
            cells.append(f"{time.perf_counter() - t:.3f}{got}")
        print(f"| {name} | {len(text):,} | " + " | ".join(cells) + " |")
    old_fence = re.compile(r"^\s*```[A-Za-z0-9_+-]*\s*\n?(.*?)\n?\s*```\s*$", re.S)  # parse_actions before this version
    print("\nThe fence regex parse_actions used before, on short inputs:\n")
    print("| input | chars | seconds |")
    print("|---|---|---|")
    for n in (400, 800, 1600):
        for label, text in (
            ("``` + spaces", "```" + " " * n),
            ("```python + newlines + x", "```python" + "\n" * n + "x"),
        ):
            t = time.perf_counter()
            old_fence.match(text)
            print(f"| {label} | {len(text):,} | {time.perf_counter() - t:.2f} |")
    print()


def probe_rules():
    import numpy as np

    from vlm2vla_lab.core.actions import parse_actions
    from vlm2vla_lab.core.errors import UserInputError
    from vlm2vla_lab.data.annotation import Step, validate_annotation
    from vlm2vla_lab.data.trajectories import Trajectory

    print("## 3. Values that must be refused\n")
    print("| input | result |")
    print("|---|---|")
    frames = np.zeros((3, 8, 8, 3), np.uint8)
    good = [[0.01, 0.0, 0.0, 1.0], [0.0, 0.0, -0.01, 1.0]]
    cases = [
        (f"parse_actions({t!r})", lambda t=t: parse_actions(t))
        for t in (
            "[[0, 0, 0, 2]]",
            "[[0, 0, 0, -1]]",
            "[[0, 0, 0, 0.5]]",
            "[[5, 0, 0, 1]]",
            "[[0x10, 0, 0, 1]]",
            "[[1_000, 0, 0, 1]]",
        )
    ]
    cases += [
        (
            "validate_annotation, a NaN action",
            lambda: validate_annotation(
                [Step("s", "", "", [[np.nan, 0, 0, 1.0], good[1]])], Trajectory(frames, good, "x")
            ),
        ),
        (
            "validate_annotation, an all-NaN step",
            lambda: validate_annotation([Step("s", "", "", [[np.nan] * 4, good[1]])], Trajectory(frames, good, "x")),
        ),
        ("Trajectory, complex actions", lambda: Trajectory(frames, np.array(good, complex), "x")),
        ("Trajectory, 0 x 0 frames", lambda: Trajectory(np.zeros((3, 0, 0, 3), np.uint8), good, "x")),
        ("Trajectory, gripper 0.5", lambda: Trajectory(frames, [[0, 0, 0, 0.5]] * 2, "x")),
    ]
    for name, call in cases:
        try:
            call()
            result = "ACCEPTED"
        except UserInputError as exc:
            result = f"{type(exc).__name__}: {str(exc)[:110]}"
        print(f"| {name} | {result.replace('|', '/')} |")
    images = frames.copy()
    t = Trajectory(images, good, "x")
    images[:] = 1
    print(f"| Trajectory keeps a reference to the caller's array | {'yes' if t.images.max() else 'no (copied)'} |\n")


if __name__ == "__main__":
    probe_rules()
    probe_parsers()
    probe_cli()
