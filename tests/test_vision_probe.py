"""The perception probe: states, read-outs and the table they make."""

import numpy as np
import pandas as pd
import pytest

from vlm2vla_lab.pretraining.vision_probe import (
    CAPTURE_RADIUS_CM,
    QUANTITIES,
    READERS,
    ProbeStates,
    cnn_predict,
    probe_verdict,
    random_walk_states,
    ridge_predict,
    vision_probe,
)


def test_random_walk_states_hold_a_carrot_and_are_deterministic():
    a = random_walk_states(12, steps=3, image_size=32)
    b = random_walk_states(12, steps=3, image_size=32)
    assert len(a) > 0 and a.images.shape[1:] == (32, 32, 3)
    assert np.array_equal(a.images, b.images) and np.allclose(a.gripper, b.gripper)
    # positions are in cm, on the counter: the carrot is where the layout put it, the gripper moves
    assert np.all(np.abs(a.target[:, 1]) < 40) and np.all((a.target[:, 0] > 5) & (a.target[:, 0] < 80))
    first = a.episode == a.episode[0]
    assert np.ptp(a.gripper[first], axis=0).max() > 0.5  # the random steps moved it
    assert np.allclose(a.quantity(QUANTITIES[0]), a.target - a.gripper[:, :2])
    with pytest.raises(ValueError, match="unknown quantity"):
        a.quantity("the spoon")


def test_ridge_recovers_a_linear_map_and_picks_its_alpha():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 10))
    w = rng.normal(size=(10, 2))
    y = x @ w + 3.0
    pred, alpha = ridge_predict(x[:300], y[:300], x[300:])
    assert alpha == 1.0  # the least shrinkage wins on noiseless data
    assert np.abs(pred - y[300:]).max() < 0.05


def test_ridge_is_the_closed_form_with_an_unshrunk_intercept():
    """scikit-learn's Ridge on standardised features is the textbook solution, (X'X + aI) w = X'y with
    the intercept's row left unshrunk, so the library is used for the job it does, not a different one."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(200, 30)) * rng.uniform(0.1, 5, 30) + rng.normal(size=30)
    y = x @ rng.normal(size=(30, 2)) + rng.normal(size=(200, 2))
    pred, alpha = ridge_predict(x[:150], y[:150], x[150:], alphas=(50.0,))
    mu, sd = x[:150].mean(0), x[:150].std(0)
    xs = np.c_[(x[:150] - mu) / sd, np.ones(150)]
    reg = 50.0 * np.eye(31)
    reg[-1, -1] = 0.0
    w = np.linalg.solve(xs.T @ xs + reg, xs.T @ y[:150])
    assert alpha == 50.0
    np.testing.assert_allclose(pred, np.c_[(x[150:] - mu) / sd, np.ones(50)] @ w, atol=1e-8)


def test_cnn_reference_locates_a_bright_square():
    rng = np.random.default_rng(0)
    n = 600
    pos = rng.integers(2, 28, size=(n, 2))
    images = np.zeros((n, 32, 32, 3), np.uint8)
    for im, (r, c) in zip(images, pos):
        im[r - 2 : r + 2, c - 2 : c + 2] = 255
    pred = cnn_predict(images[:500], pos[:500].astype(float), images[500:], epochs=8)
    mean_error = np.linalg.norm(pos[500:] - pos[:500].mean(0), axis=1).mean()
    assert np.linalg.norm(pred - pos[500:], axis=1).mean() < 0.3 * mean_error


def test_vision_probe_table_on_the_micro_base():
    from vlm2vla_lab.models.loader import load

    model, _ = load("micro")
    states = random_walk_states(40, steps=4, image_size=model.config.vision_config.image_size)
    table = vision_probe(model, states=states, reader_epochs=1, cnn_epochs=1, tower_epochs=1, progress=False)
    assert list(table["quantity"].unique()) == list(QUANTITIES) and list(table["reader"].unique()) == list(READERS)
    test = states.episode >= np.unique(states.episode)[int(round(len(np.unique(states.episode)) * 0.8))]
    for q in QUANTITIES:  # the mean reader's row is the error of the training rows' mean, computed here again
        y = states.quantity(q)
        expected = np.linalg.norm(y[test] - y[~test].mean(0), axis=1).mean()
        row = table[(table["quantity"] == q) & (table["reader"] == READERS[0])]
        assert row["error_cm"].item() == pytest.approx(expected)
        err = np.linalg.norm(y[test] - y[~test].mean(0), axis=1)  # within the carrot's measured capture radius
        assert row["within_capture"].item() == pytest.approx((err <= CAPTURE_RADIUS_CM).mean())
    assert (table["n_test"] == test.sum()).all() and (table["n_train"] == (~test).sum()).all()
    assert table["within_capture"].between(0, 1).all()
    text = probe_verdict(table)
    assert f"capture radius of {CAPTURE_RADIUS_CM} cm" in text and "small CNN" in text and "end to end" in text
    # the end-to-end reader trains a copy: the model's own tower is untouched
    again = vision_probe(model, states=states, reader_epochs=0, cnn_epochs=0, progress=False)
    same = table[table["reader"] == READERS[1]].reset_index(drop=True)
    assert np.allclose(again[again["reader"] == READERS[1]]["error_cm"].to_numpy(), same["error_cm"].to_numpy())


def test_probe_states_need_two_episodes():
    one = ProbeStates(np.zeros((3, 8, 8, 3), np.uint8), np.zeros((3, 3)), np.zeros((3, 2)), np.zeros(3, int))

    class Fake:
        class config:
            class vision_config:
                image_size = 8

    with pytest.raises(ValueError, match="at least two episodes"):
        vision_probe(Fake(), states=one)


def test_probe_figure_shows_its_table():
    import matplotlib

    matplotlib.use("Agg")
    import pandas as pd

    from vlm2vla_lab.teaching.plotting import plot_vision_probe

    rows = [
        {"quantity": q, "reader": r, "error_cm": 1.0 + i + 10 * k}
        for k, q in enumerate(QUANTITIES)
        for i, r in enumerate(READERS)
    ]
    table = pd.DataFrame(rows)
    fig = plot_vision_probe(table)
    ax = fig.axes[0]
    heights = sorted(round(p.get_height(), 6) for p in ax.patches)
    assert heights == sorted(table["error_cm"].round(6))
    assert [t.get_text() for t in ax.get_legend().get_texts()] == list(READERS)
    assert any(abs(line.get_ydata()[0] - CAPTURE_RADIUS_CM) < 1e-9 for line in ax.get_lines())


def test_shipped_probe_table_says_what_the_readme_says():
    """The committed figure data and the numbers of docs/results.md are the same measurement."""
    from pathlib import Path

    import pandas as pd

    root = Path(__file__).resolve().parents[1]
    table = pd.read_csv(root / "figures" / "data" / "05_vision_probe.csv")
    t = table[table["quantity"] == QUANTITIES[0]].set_index("reader")["error_cm"]
    assert t[READERS[4]] < t[READERS[3]] < t[READERS[2]] < t[READERS[1]] < t[READERS[0]]
    readme = (root / "docs" / "results.md").read_text()
    for reader, words in [
        (READERS[0], "always guessing the mean: {:.1f} cm"),
        (READERS[1], "{:.1f} cm (linear)"),
        (READERS[2], "{:.1f} cm (two transformer layers)"),
        (READERS[3], "this very target: {:.1f} cm"),
        (READERS[4], "64 px pixels: {:.1f} cm"),
    ]:
        assert words.format(t[reader]) in readme, words.format(t[reader])
    front = (root / "README.md").read_text()  # the README's one sentence of it
    assert f"place the carrot {t[READERS[2]]:.1f} cm off" in front and f"within {t[READERS[4]]:.1f} cm" in front


def test_image_tokens_normalise_as_the_processor_does():
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.pretraining.vision_probe import image_tokens

    model, processor = load("micro")
    images = random_walk_states(6, steps=2, image_size=model.config.vision_config.image_size).images
    ours, theirs = image_tokens(model, images), image_tokens(model, images, processor=processor)
    assert ours.shape == (len(images), model.config.mm_tokens_per_image, model.config.text_config.hidden_size)
    assert np.allclose(ours, theirs, atol=1e-4)


def test_error_by_distance_splits_by_the_true_distance():
    from vlm2vla_lab.pretraining.vision_probe import error_by_distance

    truth = np.array([[1.0, 0.0], [2.0, 0.0], [20.0, 0.0], [0.0, 30.0]])
    pred = truth + np.array([[4.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    got = error_by_distance(pred, truth).set_index("distance_cm")
    assert list(got.index) == ["0-3", "15-25", "25-inf"]  # empty bins are left out
    assert got.loc["0-3", "states"] == 2 and got.loc["0-3", "error_cm"] == pytest.approx(2.5)
    assert got.loc["0-3", "within_3_cm"] == pytest.approx(0.5) and got.loc["25-inf", "error_cm"] == 0.0
    with pytest.raises(ValueError, match="differ in shape"):
        error_by_distance(pred[:, :1], truth)


def test_regressor_schedule_is_checked_and_cosine_decays_to_zero():
    import torch

    from vlm2vla_lab.pretraining.vision_probe import train_regressor

    x, y = torch.randn(64, 3), np.random.default_rng(0).normal(size=(64, 2))
    with pytest.raises(ValueError, match="schedule must be"):
        train_regressor(torch.nn.Linear(3, 2), x, y, x, 1, 0, 16, "t", False, schedule="linear")
    seen = []
    real = torch.optim.Adam.step

    def spy(self, *a, **k):
        seen.append(self.param_groups[0]["lr"])
        return real(self, *a, **k)

    torch.optim.Adam.step = spy
    try:
        train_regressor(torch.nn.Linear(3, 2), x, y, x, 5, 0, 16, "t", False, lr=0.1, schedule="cosine")
        cosine = list(seen)
        seen.clear()
        train_regressor(torch.nn.Linear(3, 2), x, y, x, 5, 0, 16, "t", False, lr=0.1)
    finally:
        torch.optim.Adam.step = real
    assert (
        len(cosine) == 20 and cosine[0] == pytest.approx(0.1) and max(cosine) == pytest.approx(0.1)
    )  # 1 warm-up step of 20
    assert cosine[-1] < 0.01 and all(a >= b for a, b in zip(cosine, cosine[1:]))
    assert seen == [pytest.approx(0.1)] * 20  # the constant default


def test_the_rendering_sweep_scores_each_option_on_the_same_states_and_resumes(tmp_path):
    from vlm2vla_lab.pretraining.vision_probe import random_walk_states, rendering_sweep, sweep_summary

    out = tmp_path / "sweep.csv"
    options = [("classic", 32), ("shadows", 32), ("classic", 48)]
    table = rendering_sweep(options, n_episodes=40, cnn_epochs=1, out=out, progress=False, approach=0.5)
    assert list(zip(table["rendering"], table["image_size"])) == options
    assert table["test_states"].nunique() == 1 and table["train_states"].nunique() == 1  # the same states
    assert (table["error_cm"] > 0).all() and (table["near_states"] > 0).all()
    # the states are the same under every rendering: only the images differ
    a = random_walk_states(6, image_size=32, approach=0.5)
    b = random_walk_states(6, image_size=48, approach=0.5, rendering="shadows")
    assert np.array_equal(a.gripper, b.gripper) and np.array_equal(a.episode, b.episode)
    again = rendering_sweep(options, n_episodes=40, cnn_epochs=1, out=out, progress=False, approach=0.5)
    assert again["error_cm"].tolist() == table["error_cm"].tolist()  # resumed: nothing measured again
    summary = sweep_summary(table)
    assert summary["near_error_cm"].is_monotonic_increasing and len(summary) == 3
    # rows of other states (a plain walk: approach 0, or rows written before the column) never share a row
    walk = table.iloc[:1].assign(approach=float("nan"), near_error_cm=99.0)
    both = sweep_summary(pd.concat([table, walk], ignore_index=True))
    assert len(both) == 4 and both.iloc[-1]["approach"] == 0.0 and both.iloc[-1]["near_error_cm"] == 99.0


def test_approach_states_end_near_the_carrot_and_leave_the_plain_walk_as_it_was():
    from vlm2vla_lab.pretraining.vision_probe import NEAR_GOAL_CM, QUANTITIES, random_walk_states

    plain = random_walk_states(40, steps=4, image_size=16)
    assert np.array_equal(plain.images, random_walk_states(40, steps=4, image_size=16, approach=0.0).images)
    near = lambda s: (np.linalg.norm(s.quantity(QUANTITIES[0]), axis=1) < NEAR_GOAL_CM).mean()  # noqa: E731
    mixed = random_walk_states(40, steps=4, image_size=16, approach=0.5)
    assert near(mixed) > near(plain) + 0.15
