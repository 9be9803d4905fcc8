"""Every user error on the command line: one line naming the argument and what is allowed, exit
status 2, no traceback, nothing done; tracebacks only with --debug (or for a bug)."""

import shlex
from pathlib import Path

import pytest
from cli_cases import CASES, make_fixtures

from vlm2vla_lab.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    make_fixtures(d)
    return d


def _snapshot(d):
    return {str(p.relative_to(d)): p.stat().st_mtime_ns for p in d.rglob("*")}


@pytest.mark.parametrize("area, args, phrase", CASES, ids=[c[1].replace("{d}/", "") for c in CASES])
def test_a_user_error_is_one_line_with_exit_status_2(fixtures, capsys, monkeypatch, area, args, phrase):
    monkeypatch.chdir(ROOT)
    monkeypatch.delenv("GEMINI_API_KEY", raising=False)
    monkeypatch.delenv("GOOGLE_API_KEY", raising=False)
    before = _snapshot(fixtures)
    status = main(shlex.split(args.format(d=fixtures)))
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert status == 2, (out, err)
    assert len(lines) == 1 and ": error: " in lines[0] and "Traceback" not in err, err
    assert phrase in lines[0], lines[0]
    assert lines[0].startswith("vlm2vla-lab" + ("" if area == "any" else f" {area}")), lines[0]
    assert _snapshot(fixtures) == before  # nothing was written, nothing was changed


def test_debug_shows_the_traceback(fixtures, capsys):
    assert main(["--debug", "relabel", str(fixtures / "missing"), str(fixtures / "o")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].endswith("does not exist")


def test_a_bug_keeps_its_traceback(monkeypatch):
    import vlm2vla_lab.data.synthetic as synthetic

    def broken(*a, **k):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(synthetic, "synthetic_trajectories", broken)
    with pytest.raises(ZeroDivisionError):
        main(["samples", "unused.parquet"])


def test_version_and_module_entry_point():
    import subprocess
    import sys

    from vlm2vla_lab import __version__

    out = subprocess.run([sys.executable, "-m", "vlm2vla_lab", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == f"vlm2vla-lab {__version__}"
    bad = subprocess.run(
        [sys.executable, "-m", "vlm2vla_lab", "demos", "x", "--n", "-5"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "'--n'" in bad.stderr


def test_no_command_writes_a_committed_file_unless_told_to():
    """Every default output path of the CLI is under runs/ or build/ (both ignored by git): shipping
    to data_samples/ or figures/ is asked for by name (the Makefile's targets do)."""
    from pathlib import Path

    import typer

    from vlm2vla_lab.cli import app

    outputs = {}
    for name, command in typer.main.get_command(app).commands.items():
        for param in command.params:
            writes = param.name in ("ship", "out", "out_dir", "site_dir")
            if writes or (isinstance(param.default, Path) and str(param.default) != "."):  # '.': figures reads it
                outputs[f"{name} --{param.name}"] = param.default
    assert len(outputs) >= 8
    committed = {k: v for k, v in outputs.items() if v is not None and Path(v).parts[0] not in ("runs", "build")}
    assert committed == {}
