"""Every numbered notebook executes top to bottom in the quick preset (as d2l's CI does)."""
import pytest

from vlm2vla_lab.notebooks import execute_notebook, notebook_paths

NOTEBOOKS = notebook_paths(__import__("pathlib").Path(__file__).parents[1])


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_in_quick_preset(path, tmp_path):
    nb = execute_notebook(path, preset="quick", figures_dir=tmp_path, runs_dir=tmp_path / "runs")
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert errors == []
    assert list(tmp_path.glob("*.png")), "the notebook wrote no figure"
    for png in tmp_path.glob("*.png"):  # every figure has its data file in figures/data/
        data = tmp_path / "data" / png.stem
        assert data.with_suffix(".csv").exists() or data.with_suffix(".json").exists(), png.name


def test_there_is_a_notebook_to_run():
    assert any(p.name == "02_relabeling_walkthrough.ipynb" for p in NOTEBOOKS)
