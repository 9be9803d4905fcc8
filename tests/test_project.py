"""Project hygiene: clean notebooks, environment.yml in sync, README quick start, CLI, CI entry point."""

import json
import os
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).parents[1]


def _name(req: str) -> str:
    return re.split(r"[<>=!~\[ ;]", req.strip(), maxsplit=1)[0].lower().replace("_", "-")


def test_committed_notebooks_carry_no_outputs():
    notebooks = sorted((ROOT / "notebooks").rglob("*.ipynb"))
    assert notebooks, "no notebooks found"
    for path in notebooks:
        nb = json.loads(path.read_text())
        for i, cell in enumerate(nb["cells"]):
            if cell["cell_type"] == "code":
                assert not cell.get("outputs"), f"{path.name} cell {i} has outputs: strip them before committing"
                assert cell.get("execution_count") is None, f"{path.name} cell {i} has an execution count"


def test_notebooks_have_title_goal_what_to_look_for_and_config_cell():
    """The intro says what to look for; the numbers come from a cell of the summary that prints this
    run's, and the runtimes only from docs/timings.md (one source for each number)."""
    import re

    for path in sorted((ROOT / "notebooks").glob("[0-9][0-9]*.ipynb")):
        cells = json.loads(path.read_text())["cells"]
        first = "".join(cells[0]["source"])
        assert first.startswith("# "), f"{path.name}: first cell must be the title"
        assert "**What to look for.**" in first and "docs/timings.md" in first, f"{path.name}: say what to look for"
        look = first[first.index("**What to look for.**") :]
        measured = re.findall(r"\d[\d,.]*\s*(?:%|cm|nats|min\b|s\b|seconds|minutes)|\b0\.\d+", look)
        assert not measured, f"{path.name}: the intro states measured numbers {measured}; print them in the summary"
        summary = next(
            k
            for k, c in enumerate(cells)
            if c["cell_type"] == "markdown" and "".join(c["source"]).startswith("## Summary")
        )
        printed = cells[summary + 1]
        assert printed["cell_type"] == "code" and "This run's numbers" in "".join(printed["source"]), (
            f"{path.name}: the summary needs a cell that prints this run's numbers"
        )
        assert any("".join(c["source"]).startswith("# CONFIG") for c in cells if c["cell_type"] == "code"), (
            f"{path.name}: needs a CONFIG cell"
        )


def test_each_notebook_has_one_papermill_parameters_cell_of_inputs_only():
    """One cell tagged ``parameters`` (papermill's convention) per notebook: PRESET and SEED and the
    user's other choices, assigned as constants; everything computed from them comes after it."""
    import ast

    for path in sorted((ROOT / "notebooks").glob("[0-9][0-9]*.ipynb")):
        cells = [c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]
        tagged = [c for c in cells if "parameters" in c.get("metadata", {}).get("tags", [])]
        assert len(tagged) == 1, f"{path.name}: {len(tagged)} cells tagged 'parameters'"
        tree = ast.parse("".join(tagged[0]["source"]))
        names = [t.id for node in tree.body if isinstance(node, ast.Assign) for t in node.targets]
        assert names[:2] == ["PRESET", "SEED"], f"{path.name}: the parameters cell assigns {names}"
        for node in tree.body:
            assert isinstance(node, (ast.Assign, ast.ImportFrom, ast.Import)), (
                f"{path.name}: the parameters cell only assigns inputs"
            )
            if isinstance(node, ast.Assign) and node.targets[0].id != "PRESET":
                assert isinstance(node.value, ast.Constant), (
                    f"{path.name}: {node.targets[0].id} is derived; move it below the parameters cell"
                )


@pytest.mark.notebook
def test_papermill_sets_a_notebooks_preset_and_seed(tmp_path, monkeypatch):
    """``papermill notebooks/02_... out.ipynb -p PRESET quick`` runs, and the values reach the notebook."""
    import pandas as pd
    import papermill

    monkeypatch.setenv("VLM2VLA_FIGURES_DIR", str(tmp_path / "figures"))
    monkeypatch.setenv("VLM2VLA_PRESET", "teach")  # papermill's value must win over the environment's
    out = tmp_path / "02.ipynb"
    papermill.execute_notebook(
        str(ROOT / "notebooks" / "02_relabeling_walkthrough.ipynb"),
        str(out),
        parameters={"PRESET": "quick", "SEED": 1},
        cwd=str(ROOT / "notebooks"),
        kernel_name="python3",
        progress_bar=False,
    )
    cells = json.loads(out.read_text())["cells"]
    injected = [c for c in cells if "injected-parameters" in c["metadata"].get("tags", [])]
    assert len(injected) == 1 and 'PRESET = "quick"' in "".join(injected[0]["source"])
    text = "".join(
        "".join(o.get("text", "")) for c in cells for o in c.get("outputs", []) if o.get("output_type") == "stream"
    )
    assert "over 20 trajectories" in text  # the quick preset's N_SCORED
    scores = pd.read_csv(tmp_path / "figures" / "data" / "02_segmentation_scores.csv")
    assert len(scores) == 20


@pytest.mark.notebook
def test_papermill_from_the_repository_root_writes_the_presets_figures_beside_the_gallery(tmp_path, monkeypatch):
    """``papermill notebooks/02_... build/02.ipynb -p PRESET quick`` run from the repository root (as
    docs/library.md writes it): the notebook finds its files, and its figures go to
    build/figures-quick, never over the committed teach figures in figures/."""
    import papermill

    monkeypatch.delenv("VLM2VLA_FIGURES_DIR", raising=False)
    monkeypatch.delenv("VLM2VLA_PRESET", raising=False)
    monkeypatch.setenv("VLM2VLA_RUNS_DIR", str(tmp_path / "runs"))
    committed = {p: p.read_bytes() for p in (ROOT / "figures").rglob("02_*") if p.is_file()}
    assert committed
    started = time.time()
    papermill.execute_notebook(
        str(ROOT / "notebooks" / "02_relabeling_walkthrough.ipynb"),
        str(tmp_path / "02.ipynb"),
        parameters={"PRESET": "quick"},
        cwd=str(ROOT),
        kernel_name="python3",
        progress_bar=False,
    )
    assert {p: p.read_bytes() for p in committed} == committed
    written = ROOT / "build" / "figures-quick" / "data" / "02_segmentation_scores.csv"
    assert written.exists() and written.stat().st_mtime >= started - 1


def _environment_yml():
    import importlib.util

    spec = importlib.util.spec_from_file_location("environment_yml", ROOT / "requirements" / "environment_yml.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_environment_yml_installs_the_tested_versions_of_pyproject_dependencies():
    """environment.yml is what ``make constraints`` writes: every direct dependency of [all] at its pin."""
    env_yml = _environment_yml()
    assert (ROOT / "environment.yml").read_text() == env_yml.render(), (
        "environment.yml is out of date: run make constraints"
    )
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = {_name(r) for r in project["dependencies"]}
    for group in ("sim", "train", "eval", "llm", "notebooks", "dev"):
        wanted |= {_name(r) for r in project["optional-dependencies"][group]}
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    pip = next(d for d in env["dependencies"] if isinstance(d, dict))["pip"]
    have = {_name(r): r.split("==", 1)[1] for r in pip if "==" in r}
    assert set(have) == wanted, (sorted(wanted - set(have)), sorted(set(have) - wanted))
    pins = env_yml.pins()
    assert all(pins[n].split("+")[0] == v for n, v in have.items()), "environment.yml and the constraints disagree"
    # the step pip cannot express in a conda file is the Makefile's own
    makefile = (ROOT / "Makefile").read_text()
    assert (
        f"--no-deps {' '.join(env_yml.NO_DEPS)}" in makefile
        and f"--no-deps {' '.join(env_yml.NO_DEPS)}" in (ROOT / "environment.yml").read_text()
    )


def test_constraints_are_a_lock_with_a_reason_for_every_pin_within_pyprojects_floors():
    from packaging.requirements import Requirement
    from packaging.version import Version

    lines = [
        line
        for line in (ROOT / "requirements" / "constraints.txt").read_text().splitlines()
        if line and not line.startswith("#")
    ]
    assert (
        "make constraints" in (ROOT / "requirements" / "constraints.txt").read_text()
    )  # generated, not frozen by hand
    assert all("# via" in line for line in lines), [line for line in lines if "# via" not in line][:3]
    pins = _environment_yml().pins()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    reqs += [
        Requirement(r) for g, rs in project["optional-dependencies"].items() if g not in ("all", "gpu") for r in rs
    ]
    for req in reqs:
        assert Version(pins[_name(req.name)]) in req.specifier, f"{req} but {pins[_name(req.name)]} is pinned"
    assert project["requires-python"] == ">=3.11"
    assert "jsonschema" not in {
        _name(r) for g in project["optional-dependencies"].values() for r in g
    }  # never imported by the code
    assert any(_name(r) == "deepspeed" for r in project["optional-dependencies"]["gpu"])


def test_constraints_pin_torch_and_exclude_torchvision():
    lines = [
        line.split("#")[0].strip() for line in (ROOT / "requirements" / "constraints.txt").read_text().splitlines()
    ]
    assert any(line.startswith("torch==2.13.0") for line in lines)
    assert not any(line.lower().startswith("torchvision") for line in lines)
    import torch

    assert torch.__version__.startswith("2.13.0")
    with pytest.raises(ImportError):
        import torchvision  # noqa: F401


def test_readme_quick_start_is_exactly_the_two_commands():
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```(?:bash|sh)?\n(.*?)```", quick, re.S)
    commands = [
        line.strip() for b in blocks for line in b.splitlines() if line.strip() and not line.strip().startswith("#")
    ]
    assert commands == ["make figures", "make test"]


def test_ci_runs_make_test():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in ci and "set -e" in ci


def test_cli_writes_samples_relabels_and_builds_sft(tmp_path):
    run = lambda *args: subprocess.run(
        [sys.executable, "-m", "vlm2vla_lab.cli", *map(str, args)], capture_output=True, text=True, check=True
    )
    out = run("samples", tmp_path / "t.parquet", "--n", "3", "--seed", "7", "--image-size", "16")
    assert "wrote 3 trajectories" in out.stdout
    out = run("relabel", tmp_path / "t.parquet", tmp_path / "dlan")
    assert "3 written, 0 already done, 0 failed" in out.stdout
    out = run("relabel", tmp_path / "t.parquet", tmp_path / "dlan")
    assert "0 written, 3 already done" in out.stdout
    out = run("sft", tmp_path / "dlan", tmp_path / "sft.parquet", "--representation", "tokens")
    n = int(re.search(r"wrote (\d+) SFT rows", out.stdout).group(1))
    import datasets

    ds = datasets.load_dataset("parquet", data_files=str(tmp_path / "sft.parquet"), split="train")
    assert ds.num_rows == n and "<unused6133>" in "".join(
        r[0]["content"][0]["text"] for r in ds.filter(lambda k: k == "action", input_columns="kind")["completion"]
    )
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlm2vla_lab.cli",
            "relabel",
            tmp_path / "t.parquet",
            tmp_path / "x",
            "--annotator",
            "bard",
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "unknown annotator" in bad.stderr
    out = run("demos", tmp_path / "demos", "--task", "pick_up_carrot", "--n", "2", "--image-size", "16")
    assert "1 shard(s)" in out.stdout
    out = run("relabel", tmp_path / "demos", tmp_path / "dlan2")
    assert "2 written" in out.stdout


def test_no_file_over_20_mb_is_tracked():
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    big = [f for f in files if (ROOT / f).exists() and (ROOT / f).stat().st_size > 20 * 2**20]
    assert big == []


def test_the_pinned_stack_is_what_is_installed():
    """make setup installs exactly the constraints' versions of the stack the code is tested with."""
    from importlib.metadata import version

    env_yml = _environment_yml()
    pins = {
        **env_yml.pins(),
        **dict(r.split("==") for r in env_yml.NO_DEPS),
    }  # the --no-deps packages are pinned by the Makefile
    for pkg in (
        "transformers",
        "trl",
        "peft",
        "datasets",
        "mujoco",
        "lmms-eval",
        "filelock",
        "accelerate",
        "jupyterlab",
        "ipywidgets",
        "papermill",
        "playwright",
    ):
        assert version(pkg) == pins[pkg], pkg
    import lmms_eval.evaluator  # noqa: F401  (filelock 4.x would break this import)
    import mujoco

    assert mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>").ngeom == 1


def test_make_lab_opens_jupyterlab_on_the_notebooks_with_the_preset():
    dry = subprocess.run(
        ["make", "-n", "lab", "PRESET=quick"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    assert "VLM2VLA_PRESET=quick .venv/bin/jupyter lab --notebook-dir=notebooks" in dry
    assert ("--allow-root" in dry) == (os.getuid() == 0)  # Jupyter refuses root without it
    dry = subprocess.run(
        ["make", "-n", "lab", "JUPYTER_ARGS=--port 8899"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    assert "--port 8899" in dry and ("--allow-root" in dry) == (os.getuid() == 0)  # options of one's own keep it
    out = subprocess.run(
        [str(Path(sys.executable).parent / "jupyter"), "lab", "--version"], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip().startswith("4.")


def test_gallery_thumbnails_link_to_their_full_figure_and_wide_ones_are_wider():
    """'Each thumbnail links to the full-size figure', and a wide figure is not squeezed into 220 px."""
    from PIL import Image

    page = (ROOT / "docs" / "results.md").read_text()
    images = re.findall(r'<img src="(\.\./figures/[^"]+)" width="(\d+)">', page)
    assert len(images) >= 20
    for src, width in images:
        assert f'<a href="{src}"><img src="{src}"' in page, f"{src} is not a link to itself"
        im = Image.open(ROOT / "docs" / src)
        if im.width / im.height >= 2.2 and not src.endswith(".gif"):
            assert int(width) >= 400, (
                f"{src} is {im.width / im.height:.1f} times as wide as high, shown {width} px wide"
            )


def test_the_code_is_formatted_and_linted_and_make_test_checks_it():
    """ruff format and ruff check pass (pyproject's settings), the notebooks name nothing undefined, and
    ``make test`` runs all three before the tests, so CI fails on any of them."""
    ruff = Path(sys.executable).parent / "ruff"
    for args in (["format", "--check", "."], ["check", "."], ["check", "--select", "F821,I", "notebooks"]):
        done = subprocess.run([str(ruff), *args], cwd=ROOT, capture_output=True, text=True)
        assert done.returncode == 0, f"ruff {' '.join(args)}:\n{done.stdout[-2000:]}{done.stderr[-500:]}"
    dry = subprocess.run(["make", "-n", "test"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    lines = [line for line in dry.splitlines() if "ruff" in line or "pytest" in line]
    assert [("ruff" in line) for line in lines] == [True, True, True, False], lines  # ruff first, then pytest
