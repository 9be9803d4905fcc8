import json

import numpy as np
import pandas as pd

from vlm2vla_lab import plotting
from vlm2vla_lab.paper_examples import PEPPER_RAW
from vlm2vla_lab.relabel import RuleAnnotator
from vlm2vla_lab.widgets import frame_slider


def test_frame_slider_updates_frame_and_step_label(small_trajectories):
    traj = small_trajectories[0]
    steps = RuleAnnotator().annotate(traj)
    w = frame_slider(traj, steps)
    first = w.image.value
    assert "step 0" in w.label.value and steps[0].step_description in w.label.value
    grasp = next(s for s in steps if s.step_description.startswith("Grasp"))
    w.slider.value = grasp.start
    assert w.image.value != first
    assert grasp.step_description in w.label.value and f"t = {grasp.start}" in w.label.value
    w.slider.value = w.slider.max
    assert "(final frame)" in w.label.value
    assert w.slider.max == len(traj.images) - 1


def test_frame_slider_without_steps(small_trajectories):
    w = frame_slider(small_trajectories[1])
    assert "step" not in w.label.value and "action" in w.label.value


def test_save_figure_writes_image_and_data(tmp_path):
    fig = plotting.plot_merge(PEPPER_RAW)
    png = plotting.save_figure(fig, "merge", {"raw": np.asarray(PEPPER_RAW)}, tmp_path)
    assert png.exists() and png.stat().st_size > 5000
    assert json.loads((tmp_path / "data" / "merge.json").read_text())["raw"][1] == [-0.002, 0.0, -0.007, 1.0]
    fig = plotting.plot_actions(np.asarray(PEPPER_RAW), [0, 3], ["a", "b"])
    plotting.save_figure(fig, "acts", pd.DataFrame({"x": [1, 2]}), tmp_path)
    assert (tmp_path / "data" / "acts.csv").read_text().splitlines() == ["x", "1", "2"]


def test_figures_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("VLM2VLA_FIGURES_DIR", str(tmp_path / "f"))
    assert plotting.figures_dir("elsewhere") == tmp_path / "f" and (tmp_path / "f").is_dir()


def test_logprob_figure_and_list_cells_in_data(tmp_path):
    rng = np.random.default_rng(0)
    df = pd.DataFrame([{"model": m, "representation": r, "example_id": i, "logprob_per_token": rng.normal(mu, 0.2), "logprob_sum": rng.normal(mu * 20, 2),
                        "n_tokens": 20} for m in ("a", "b") for r, mu in (("language", -1.0), ("least_likely", -9.0)) for i in range(30)])
    fig = plotting.plot_logprobs(df)
    assert len(fig.axes) == 4 and fig.axes[0].get_title(loc="left") == "a"
    vlines = [ln.get_xdata() for ln in fig.axes[0].lines if len(ln.get_xdata()) == 2 and ln.get_xdata()[0] == ln.get_xdata()[1]]
    means = sorted(x[0] for x in vlines)
    assert np.allclose(means, sorted(df[df.model == "a"].groupby("representation")["logprob_per_token"].mean()))
    path = plotting.save_data(pd.DataFrame({"ci": [[0.1, 0.2]], "x": [1]}), "t", tmp_path)
    assert path == tmp_path / "data" / "t.csv" and json.loads(pd.read_csv(path)["ci"][0]) == [0.1, 0.2]
