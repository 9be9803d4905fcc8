"""Every numbered notebook executes top to bottom in the quick preset (as d2l's CI does)."""

import re
from pathlib import Path

import pytest

from vlm2vla_lab.teaching.notebooks import execute_notebook, notebook_paths

ROOT = Path(__file__).parents[1]
NOTEBOOKS = notebook_paths(ROOT)
IMAGES = ("*.png", "*.gif")
WRITTEN: dict[str, set[str]] = {}  # notebook -> the images it wrote (filled by the runs below)


def gallery() -> set[str]:
    """The images the figure gallery (docs/results.md) shows."""
    return set(re.findall(r'<img src="\.\./figures/([^"]+)"', (ROOT / "docs" / "results.md").read_text()))


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_in_quick_preset(path, tmp_path):
    nb = execute_notebook(path, preset="quick", figures_dir=tmp_path, runs_dir=tmp_path / "runs")
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"
    ]
    assert errors == []
    images = [p for pattern in IMAGES for p in tmp_path.glob(pattern)]
    assert images, "the notebook wrote no figure"
    for image in images:  # every figure has its data file in figures/data/
        data = tmp_path / "data" / image.stem
        assert data.with_suffix(".csv").exists() or data.with_suffix(".json").exists(), image.name
    WRITTEN[path.stem] = {p.name for p in images}
    if path.stem.startswith("02_"):
        assert_one_trajectory_per_walkthrough(tmp_path / "data")
    missing = WRITTEN[path.stem] - gallery()
    assert not missing, f"{path.name} writes {sorted(missing)}, which the gallery (docs/results.md) does not show"


def walkthrough_trajectories(data_dir: Path) -> dict[str, set[str]]:
    """Notebook 02's figure data that name the trajectory they show: file -> the trajectory ids in it."""
    import json

    import pandas as pd

    named = {}
    for name in ("02_trajectory_frames.json", "02_rule_segmentation.json"):
        named[name] = {json.loads((data_dir / name).read_text()).get("trajectory_id")}
    for name in ("02_trajectory_actions.csv", "02_merge_counts.csv"):
        named[name] = (
            set(pd.read_csv(data_dir / name)["trajectory_id"])
            if "trajectory_id" in pd.read_csv(data_dir / name)
            else {None}
        )
    return named


def assert_one_trajectory_per_walkthrough(data_dir: Path):
    """Notebook 02's walkthrough figures all show the one trajectory it follows, with its own steps."""
    import json

    import pandas as pd

    named = walkthrough_trajectories(data_dir)
    ids = set().union(*named.values())
    assert len(ids) == 1 and None not in ids, named
    segmentation = json.loads((data_dir / "02_rule_segmentation.json").read_text())
    counts = pd.read_csv(data_dir / "02_merge_counts.csv")
    assert counts["subtask"].tolist() == segmentation["steps"], (
        "the merge counts are not the walkthrough trajectory's subtasks"
    )
    assert len(pd.read_csv(data_dir / "02_trajectory_actions.csv")) == counts["raw actions"].sum()


def test_the_committed_walkthrough_figures_show_one_trajectory():
    """The committed notebook-02 figures (``make figures``) agree on the trajectory they show."""
    assert_one_trajectory_per_walkthrough(ROOT / "figures" / "data")


def test_the_walkthrough_check_catches_a_shadowed_trajectory(tmp_path):
    """The check fails on what notebook 02 once wrote: merge counts of another demonstration's steps."""
    import json

    import pandas as pd

    data = tmp_path / "data"
    data.mkdir()
    (data / "02_trajectory_frames.json").write_text(json.dumps({"trajectory_id": "a", "frames": [0]}))
    (data / "02_rule_segmentation.json").write_text(json.dumps({"trajectory_id": "a", "steps": ["Grasp the Spoon"]}))
    pd.DataFrame({"dx": [0.0], "trajectory_id": "a"}).to_csv(data / "02_trajectory_actions.csv", index=False)
    pd.DataFrame({"trajectory_id": ["a"], "subtask": ["Grasp the Green Pepper"], "raw actions": [1]}).to_csv(
        data / "02_merge_counts.csv", index=False
    )
    with pytest.raises(AssertionError, match="subtasks"):
        assert_one_trajectory_per_walkthrough(data)
    pd.DataFrame({"trajectory_id": ["b"], "subtask": ["Grasp the Spoon"], "raw actions": [1]}).to_csv(
        data / "02_merge_counts.csv", index=False
    )
    with pytest.raises(AssertionError):
        assert_one_trajectory_per_walkthrough(data)


@pytest.mark.notebook
def test_the_gallery_shows_exactly_the_images_the_notebooks_write(request):
    """No hand-made image in the gallery: each one is written by a notebook (and committed in figures/).
    Skipped only when a selection (-k) left some notebook out of this session; a notebook that ran
    and failed leaves its images out, and this fails."""
    ran = {
        item.callspec.params["path"].stem
        for item in request.session.items
        if item.originalname == "test_notebook_runs_in_quick_preset"
    }
    if ran != {p.stem for p in NOTEBOOKS}:
        pytest.skip("runs only after every notebook ran in this session (run the whole file)")
    assert set(WRITTEN) == ran, f"no figures recorded for {sorted(ran - set(WRITTEN))}: those notebooks failed"
    written = set().union(*WRITTEN.values())
    assert gallery() == written, (sorted(gallery() - written), sorted(written - gallery()))
    committed = {p.name for pattern in IMAGES for p in (ROOT / "figures").glob(pattern)}
    assert committed == written, (sorted(committed - written), sorted(written - committed))


def test_there_is_a_notebook_to_run():
    assert any(p.name == "02_relabeling_walkthrough.ipynb" for p in NOTEBOOKS)


def test_inner_progress_reads_tqdm_as_a_widget_and_as_a_stream():
    from vlm2vla_lab.teaching.notebooks import inner_progress_text

    left = {
        "msg_type": "comm_msg",
        "content": {"data": {"method": "update", "state": {"value": "finetune\u2007lora:\u2007\u200745%"}}},
    }
    right = {
        "msg_type": "comm_msg",
        "content": {
            "data": {"method": "update", "state": {"value": "\u200783/184\u2007[00:10&lt;00:12,\u2007\u20078.1it/s]"}}
        },
    }
    line, prev = inner_progress_text(left, "")
    assert line is None and prev == "finetune lora:  45%"
    line, prev = inner_progress_text(right, prev)
    assert line == "finetune lora:  45% 83/184 [00:10<00:12,  8.1it/s]"
    stream = {
        "msg_type": "stream",
        "content": {
            "name": "stderr",
            "text": "episodes:  10%|#  | 1/10 [00:01<00:09]\repisodes:  20%|## | 2/10 [00:02<00:08]",
        },
    }
    assert inner_progress_text(stream)[0] == "episodes:  20% 2/10 [00:02<00:08]"
    assert inner_progress_text({"msg_type": "stream", "content": {"name": "stdout", "text": "1/2 [x]"}})[0] is None
    assert inner_progress_text({"msg_type": "comm_msg", "content": {"data": {"state": {"value": 3}}}}, "kept") == (
        None,
        "kept",
    )


def test_make_figures_bar_shows_the_progress_bar_running_inside_a_cell(tmp_path, monkeypatch):
    """A long cell (a training run) is not a frozen bar: what its own tqdm says is shown beside the section."""
    import nbformat
    import tqdm.auto

    seen = []

    class Recording(tqdm.auto.tqdm):
        def set_postfix_str(self, s="", refresh=True):
            seen.append(s)
            return super().set_postfix_str(s, refresh)

    monkeypatch.setattr(tqdm.auto, "tqdm", Recording)
    nb = nbformat.v4.new_notebook()
    nb.cells = [
        nbformat.v4.new_markdown_cell("## 1. Training"),
        nbformat.v4.new_code_cell(
            "import time\nfrom tqdm.auto import tqdm\nfor _ in tqdm(range(20), desc='steps', mininterval=0):\n    time.sleep(0.02)"
        ),
    ]
    path = tmp_path / "t.ipynb"
    nbformat.write(nb, str(path))
    execute_notebook(path, preset="quick", progress=True, figures_dir=tmp_path)
    inner = [s for s in seen if s.startswith("1. Training · ")]
    assert inner, seen
    assert inner[-1].startswith("1. Training · steps: 100%") and "20/20 [" in inner[-1], inner[-1]


def test_inner_progress_reads_the_trainers_html_bar():
    from transformers.utils.notebook import html_progress_bar

    from vlm2vla_lab.teaching.notebooks import inner_progress_text

    page = (
        html_progress_bar(45, 184, "", "[ 45/184 00:10 < 00:12, 3.90 it/s, Epoch 0.73/3]")
        + "<table><tr><td>Step 40</td></tr></table>"
    )
    msg = {"msg_type": "update_display_data", "content": {"data": {"text/html": page}}}
    assert inner_progress_text(msg)[0] == "[ 45/184 00:10 < 00:12, 3.90 it/s, Epoch 0.73/3]"
    assert (
        inner_progress_text({"msg_type": "display_data", "content": {"data": {"text/html": "<b>[1/2]</b>"}}})[0] is None
    )


def _runs_writes(path):
    """(folder expression under RUNS, the call that writes it) for every ``out_dir=RUNS / ...`` in a notebook's code."""
    import ast

    import nbformat

    found = []
    for cell in nbformat.read(path, as_version=4).cells:
        if cell.cell_type != "code":
            continue
        try:
            tree = ast.parse(cell.source)
        except SyntaxError:
            continue
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            for kw in node.keywords:
                v = kw.value
                if (
                    kw.arg == "out_dir"
                    and isinstance(v, ast.BinOp)
                    and isinstance(v.op, ast.Div)
                    and ast.unparse(v.left) == "RUNS"
                ):
                    others = sorted(ast.unparse(k) for k in node.keywords if k.arg not in ("out_dir", "progress"))
                    found.append((ast.unparse(v.right), (ast.unparse(node.func), tuple(others))))
    return found


def test_notebooks_that_share_the_runs_folder_never_write_one_subfolder_two_ways():
    """make figures runs every notebook against one runs/ folder: a subfolder written by two different calls
    (other image size, shard size) makes the second notebook refuse it (SettingsMismatch) on a fresh clone."""
    writers: dict[str, set] = {}
    for path in NOTEBOOKS:
        for folder, call in _runs_writes(path):
            writers.setdefault(folder, set()).add(call)
    assert writers, "no notebook writes under RUNS: the check finds nothing"
    clashes = {folder: calls for folder, calls in writers.items() if len(calls) > 1}
    assert not clashes, clashes
