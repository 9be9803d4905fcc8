import json

import numpy as np
import pandas as pd
import pytest

from vlm2vla_lab.core.paper_examples import PEPPER_RAW
from vlm2vla_lab.data.annotators import RuleAnnotator
from vlm2vla_lab.teaching import plotting
from vlm2vla_lab.teaching.widgets import frame_slider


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
    df = pd.DataFrame(
        [
            {
                "model": m,
                "representation": r,
                "example_id": i,
                "logprob_per_token": rng.normal(mu, 0.2),
                "logprob_sum": rng.normal(mu * 20, 2),
                "n_tokens": 20,
            }
            for m in ("a", "b")
            for r, mu in (("language", -1.0), ("least_likely", -9.0))
            for i in range(30)
        ]
    )
    fig = plotting.plot_logprobs(df)
    assert len(fig.axes) == 4 and fig.axes[0].get_title(loc="left") == "a"
    vlines = [
        ln.get_xdata()
        for ln in fig.axes[0].lines
        if len(ln.get_xdata()) == 2 and ln.get_xdata()[0] == ln.get_xdata()[1]
    ]
    means = sorted(x[0] for x in vlines)
    assert np.allclose(means, sorted(df[df.model == "a"].groupby("representation")["logprob_per_token"].mean()))
    path = plotting.save_data(pd.DataFrame({"ci": [[0.1, 0.2]], "x": [1]}), "t", tmp_path)
    assert path == tmp_path / "data" / "t.csv" and json.loads(pd.read_csv(path)["ci"][0]) == [0.1, 0.2]


def test_chunk_explorer_recounts_when_the_cap_or_subtask_changes(small_trajectories):
    from vlm2vla_lab.core.actions import merge_chunk
    from vlm2vla_lab.data.annotation import Step
    from vlm2vla_lab.teaching.widgets import chunk_explorer

    pepper = [Step("Grasp the Yellow Pepper", "", "", [list(a) for a in PEPPER_RAW])]
    w = chunk_explorer(small_trajectories[0], pepper)
    assert "<b>10</b> raw actions -> <b>4</b> merged" in w.summary.value
    drawn = w.plot.value
    assert drawn[:4] == b"\x89PNG"
    w.cap.value = 0.02
    assert w.plot.value != drawn
    assert f"-> <b>{len(merge_chunk(PEPPER_RAW, cap=0.02))}</b> merged at cap 0.020" in w.summary.value
    w.cap.value = 0.1
    assert f"-> <b>{len(merge_chunk(PEPPER_RAW, cap=0.1))}</b> merged" in w.summary.value
    steps = RuleAnnotator().annotate(small_trajectories[0])
    w = chunk_explorer(small_trajectories[0], steps)
    w.subtask.value = 2
    assert f"<b>{len(steps[2].actions)}</b> raw actions" in w.summary.value


def test_logprob_explorer_scores_both_representations_and_rejects_garbage():
    from vlm2vla_lab.core.paper_examples import PEPPER_MERGED_TEXT
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.models.logprobs import completion_logprobs, last_ids_codec
    from vlm2vla_lab.teaching.widgets import logprob_explorer

    model, processor = load("micro")
    codec = last_ids_codec(processor)
    w = logprob_explorer(model, processor, codec, "Predict the actions.", image=np.zeros((32, 32, 3), np.uint8))
    first = dict(w.result.scores)
    want = completion_logprobs(
        model, processor, ["Predict the actions."], [PEPPER_MERGED_TEXT], [[np.zeros((32, 32, 3), np.uint8)]]
    )
    assert first["language"] == pytest.approx(want[0]["logprob_per_token"], abs=1e-5)
    assert first["tokens"] < 0 and "gap" in w.result.value
    w.text.value = "[[0.1, 0.0, 0.0, 1.0]]"
    assert w.result.scores["language"] != first["language"]
    w.text.value = "move left a bit"
    assert w.result.scores == {} and "not an action chunk" in w.result.value


def test_rollout_player_steps_through_frames_and_overlays():
    from vlm2vla_lab.evaluation import closed_loop
    from vlm2vla_lab.policy.policies import ExpertPolicy
    from vlm2vla_lab.teaching.widgets import rollout_player

    row = closed_loop.run_episode(ExpertPolicy(), "pick_up_carrot", 0, 0, image_size=32, record=True, max_steps=12)
    w = rollout_player(row)
    assert w.slider.max == len(row["frames"]) - 1 and "pick_up_carrot" in w.label.value
    first, text = w.image.value, w.label.value
    w.slider.value = w.slider.max
    assert w.image.value != first and w.label.value != text and f"frame {w.slider.max}" in w.label.value
    with pytest.raises(ValueError, match="record=True"):
        rollout_player({"frames": None})


def test_plot_rates_keeps_one_colour_per_policy_across_figures():
    from matplotlib.colors import to_hex

    def colours(policies):
        table = pd.DataFrame(
            [
                {"task": t, "policy": p, "success_rate": 0.5, "ci_low": 0.3, "ci_high": 0.7}
                for t in ("a", "b")
                for p in policies
            ]
        )
        fig = plotting.plot_rates(table)
        ax = fig.axes[0]
        from matplotlib.container import BarContainer

        return {
            c.get_label(): to_hex(c.patches[0].get_facecolor()) for c in ax.containers if isinstance(c, BarContainer)
        }

    six = colours(["VLM2VLA (constrained)", "expert", "random", "VLM2VLA (unconstrained)"])
    three = colours(["VLM2VLA (unconstrained)", "VLM2VLA (constrained)", "someone new"])
    assert six["VLM2VLA (unconstrained)"] == three["VLM2VLA (unconstrained)"]
    assert six["VLM2VLA (constrained)"] == three["VLM2VLA (constrained)"]
    assert three["someone new"] not in six.values()
    legend = [
        t.get_text()
        for t in plotting.plot_rates(
            pd.DataFrame([{"task": "a", "policy": "expert", "success_rate": 1.0, "ci_low": 0.9, "ci_high": 1.0}])
        )
        .axes[0]
        .get_legend()
        .get_texts()
    ]
    assert legend == ["expert"]


def test_a_quick_pass_of_make_figures_never_writes_into_the_teach_figures(tmp_path):
    from vlm2vla_lab.teaching.notebooks import figures_dir_for

    assert figures_dir_for("teach", tmp_path) == tmp_path / "figures"
    assert figures_dir_for("quick", tmp_path) == tmp_path / "build" / "figures-quick"
    assert figures_dir_for("paper", tmp_path) == tmp_path / "build" / "figures-paper"
    with pytest.raises(ValueError, match="preset"):
        figures_dir_for("fast", tmp_path)


def test_a_notebook_opened_in_the_quick_preset_keeps_out_of_the_teach_figures(tmp_path, monkeypatch):
    """As in `make lab PRESET=quick`: no VLM2VLA_FIGURES_DIR, only the preset; the notebooks ask for ../figures."""
    monkeypatch.delenv("VLM2VLA_FIGURES_DIR", raising=False)
    (tmp_path / "notebooks").mkdir()
    monkeypatch.chdir(tmp_path / "notebooks")
    monkeypatch.setenv("VLM2VLA_PRESET", "quick")
    assert plotting.figures_dir("../figures").resolve() == (tmp_path / "build" / "figures-quick").resolve()
    assert not (tmp_path / "figures").exists()
    monkeypatch.setenv("VLM2VLA_PRESET", "teach")
    assert plotting.figures_dir("../figures").resolve() == (tmp_path / "figures").resolve()
    assert (
        plotting.figures_dir("../elsewhere").resolve() == (tmp_path / "elsewhere").resolve()
    )  # only the gallery's folder moves


def test_a_notebook_finds_the_repository_from_notebooks_from_the_root_and_in_a_copy(tmp_path):
    from pathlib import Path

    import pytest

    from vlm2vla_lab.teaching.notebooks import repo_root

    root = Path(__file__).parents[1]
    assert repo_root(root) == repo_root(root / "notebooks") == root.absolute()
    copy = tmp_path / "copy"
    (copy / "notebooks").mkdir(parents=True)
    (copy / "data_samples").symlink_to(root / "data_samples")  # as the browser test's copy has it
    assert repo_root(copy / "notebooks") == copy.absolute()
    (tmp_path / "elsewhere").mkdir()
    with pytest.raises(FileNotFoundError, match="not inside a vlm2vla-lab checkout"):
        repo_root(tmp_path / "elsewhere" / "deeper")
