"""The perception probe: can the image features that a policy reads locate the gripper and its target?

The policy diagnostic (``diagnose.py``) can say that the action chunks limit success; this probe asks
the question below them. A hierarchical VLA sees the scene only through the image tokens of its
base's vision tower, which LoRA leaves frozen. An action chunk that moves the gripper onto the carrot
needs the displacement from the gripper to the carrot to within the carrot's capture radius (3.0 cm,
measured in the simulator by ``sim.grasp.grasp_capture``).
So, on states that no policy was trained on (the training task's scenes with a carrot, seeds from
``VISION_PROBE_SEED``, the gripper moved by random steps so that it is seen everywhere), each reader
is fitted on the same training rows and scored on held-out episodes:

- *mean of the training rows*: the error of always predicting the average (the floor to beat);
- *frozen image tokens, linear*: ridge regression on the flattened image-token features
  (``get_image_features``), the regularisation chosen on a validation split: what the features
  carry in a form a light read-out can use;
- *frozen image tokens, transformer*: two transformer layers over the image tokens (with learned
  positions and a summary token), trained on the same rows: a reader shaped like the language
  model that reads those tokens, so its error is about the best a policy could do from them;
- *vision tower trained end to end* (only with ``tower_epochs``): a copy of the base's own vision tower
  and projector, trained with the transformer reader on the target itself: what this tower's
  architecture can learn to carry, whatever its pretraining asked of it;
- *pixels, small CNN*: a three-layer convolutional network trained on the raw images: what the image
  itself holds at the model's resolution (the reference).

The targets are the displacement from the gripper to the carrot (x, y) and the gripper's position
(x, y, z), in centimetres. If the features are far from the pixels' reference, the vision tower,
not the fine-tuning, is what an action chunk cannot get past. ``vision_probe()`` returns the table;
``vlm2vla-lab probe-vision`` writes it.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from ..core.errors import UnknownName

#: First episode seed of the probe's scenes (training-task layouts): disjoint from the robot data's
#: seeds (100,000+), the evaluation seeds (0-89, 1,000+) and the policy diagnostic's (5,000+).
VISION_PROBE_SEED = 7000
#: The carrot's measured capture radius (cm, ``sim.grasp.grasp_capture``): a grasp point this close lifts
#: it (in every direction; 5 cm along it; the eggplant and the fish 2.0 cm). The probe's share of
#: predictions this close to the truth is ``within_capture``. (The oracle verifier's 1.5 cm,
#: ``OracleVerifier.xy_tol``, is another quantity: when a 'Move Above' subtask counts as done.)
CAPTURE_RADIUS_CM = 3.0
#: First episode seed of the extra states a reader may be fitted on beside the probe's own training
#: episodes (``tower_search.frozen_token_scores``'s ``fit_states``): disjoint from every probe and
#: evaluation seed above, so the held-out episodes stay the probe's.
READER_FIT_SEED = 300_000
#: States whose true gripper-to-carrot offset is under this (cm) are 'near the goal': the last chunks
#: of an approach, where a closed loop must converge.
NEAR_GOAL_CM = 6.0
#: The readers, in the table's order.
READERS = (
    "mean of the training rows",
    "frozen image tokens, linear",
    "frozen image tokens, transformer",
    "vision tower trained end to end",
    "pixels, small CNN",
)
#: The quantities probed (cm).
QUANTITIES = ("carrot - gripper (x, y)", "gripper (x, y, z)")


@dataclass
class ProbeStates:
    """Images and what is true in them (cm): one row per state."""

    images: np.ndarray  # (N, H, W, 3) uint8
    gripper: np.ndarray  # (N, 3)
    target: np.ndarray  # (N, 2) the carrot's x, y
    episode: np.ndarray  # (N,) episode index

    def __len__(self):
        return len(self.images)

    def quantity(self, name: str) -> np.ndarray:
        if name == QUANTITIES[0]:
            return self.target - self.gripper[:, :2]
        if name == QUANTITIES[1]:
            return self.gripper
        raise UnknownName(f"unknown quantity {name!r}; choose from {QUANTITIES}")


def random_walk_states(
    n_episodes: int,
    seed: int = VISION_PROBE_SEED,
    steps: int = 12,
    image_size: int = 64,
    max_step: float = 0.03,
    rendering=None,
    progress: bool = False,
    approach: float = 0.0,
) -> ProbeStates:
    """States of the training task's scenes that hold a carrot: the gripper starts where the layout
    puts it and moves by uniform random steps of up to ``max_step`` m per axis (gripper open), so
    that the probe sees it over the workspace. Deterministic in ``seed``; the states (positions,
    episodes) do not depend on ``image_size`` or ``rendering`` (``sim.scene.Rendering`` or its name),
    only their images do.

    ``approach``: the share of episodes that first move the gripper (unrecorded) to a random point
    within ``NEAR_GOAL_CM`` of the carrot, between the counter and 10 cm above it, and then walk by
    steps of a third of ``max_step``: the last chunks of a grasp, which a plain walk seldom reaches
    (about 3% of its states are near the goal). 0 leaves the walk exactly as before."""
    from tqdm.auto import tqdm

    from ..sim import make_env

    env = make_env("training", seed=seed, image_size=image_size, rendering=rendering)
    rng = np.random.default_rng(seed)
    images, gripper, target, episode = [], [], [], []
    try:
        for e in tqdm(range(n_episodes), desc="probe states", disable=not progress):
            obs, info = env.reset(seed=seed + e)
            if "carrot" not in info["objects"]:
                continue
            step = max_step
            if approach and rng.random() < approach:
                r, a = NEAR_GOAL_CM / 100 * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
                goal = np.r_[
                    np.asarray(info["objects"]["carrot"][:2]) + r * np.r_[np.cos(a), np.sin(a)], rng.uniform(0.012, 0.1)
                ]
                for _ in range(25):
                    delta = goal - np.asarray(obs["ee_pos"], float)
                    if np.abs(delta).max() < 0.003:
                        break
                    obs, _, _, _, info = env.step(np.r_[np.clip(delta, -max_step, max_step), 1.0])
                step = max_step / 3
            for _ in range(steps):
                images.append(obs["image"])
                gripper.append(np.asarray(obs["ee_pos"], float) * 100)
                target.append(np.asarray(info["objects"]["carrot"][:2], float) * 100)
                episode.append(e)
                obs, _, terminated, truncated, info = env.step(np.r_[rng.uniform(-step, step, 3), 1.0])
                if terminated or truncated:
                    break
    finally:
        env.close()
    if not images:
        raise ValueError(f"none of the {n_episodes} probe scenes holds a carrot; use more episodes")
    return ProbeStates(np.stack(images), np.stack(gripper), np.stack(target), np.asarray(episode))


def image_tokens(model, images: np.ndarray, batch_size: int = 256, processor=None) -> np.ndarray:
    """(N, tokens, hidden) image-token features: the projector's output, what the language model reads.
    Pixels go through ``processor``'s image processor when given, else the micro processor's
    normalisation (mean = std = 0.5, no resizing)."""
    import torch

    from .pretrain import normalise_images

    was_training = model.training
    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(images), batch_size):
            batch = images[i : i + batch_size]
            pixels = (
                processor.image_processor(images=list(batch), return_tensors="pt")["pixel_values"]
                if processor is not None
                else normalise_images(batch)
            )
            f = model.get_image_features(pixel_values=pixels.to(model.dtype))
            f = f if torch.is_tensor(f) else f.pooler_output
            out.append(f.float().numpy())
    model.train(was_training)
    return np.concatenate(out)


def ridge_predict(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_test: np.ndarray,
    alphas=(1.0, 10.0, 100.0, 1000.0),
    val_fraction: float = 0.2,
) -> tuple[np.ndarray, float]:
    """Ridge regression (scikit-learn's ``Ridge``, intercept not shrunk) on features standardised over
    the training rows: alpha picked on the last ``val_fraction`` of the training rows, then refitted on
    all of them. Returns (test predictions, alpha)."""
    from sklearn.linear_model import Ridge
    from sklearn.preprocessing import StandardScaler

    scaler = StandardScaler().fit(x_train)  # one scaling, of every training row, for the choice and the refit
    x_train, x_test = scaler.transform(x_train), scaler.transform(x_test)

    def fit(x, y, alpha):
        return Ridge(alpha=alpha).fit(x, y)

    n_val = max(1, int(len(x_train) * val_fraction))
    fit_x, fit_y, val_x, val_y = x_train[:-n_val], y_train[:-n_val], x_train[-n_val:], y_train[-n_val:]
    errors = {a: float(np.linalg.norm(fit(fit_x, fit_y, a).predict(val_x) - val_y, axis=1).mean()) for a in alphas}
    alpha = min(errors, key=errors.get)
    return fit(x_train, y_train, alpha).predict(x_test), alpha


def train_regressor(
    net,
    x,
    y,
    x_test,
    epochs: int,
    seed: int,
    batch_size: int,
    desc: str,
    progress: bool,
    lr: float = 1e-3,
    schedule: str = "constant",
):
    """Fit ``net`` to standardised targets with the mean squared error (Adam, ``lr``); test predictions.
    ``schedule``: "constant" (the probe's tables), or "cosine": a linear warm-up over the first 5% of the
    steps, then a cosine decay to zero, as towers are trained from scratch."""
    import torch
    from tqdm.auto import tqdm

    if schedule not in ("constant", "cosine"):
        raise ValueError(f"schedule must be 'constant' or 'cosine', got {schedule!r}")
    y = torch.from_numpy(np.asarray(y, np.float32))
    mean, scale = y.mean(0), y.std(0) + 1e-6  # every axis counts alike
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    per_epoch = max(1, len(x) // batch_size)
    total, warmup = epochs * per_epoch, max(1, epochs * per_epoch // 20)

    def factor(step):
        if schedule == "constant":
            return 1.0
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + np.cos(np.pi * min(1.0, (step - warmup) / max(1, total - warmup))))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    rng = np.random.default_rng(seed)
    for _ in tqdm(range(epochs), desc=desc, disable=not progress):
        net.train()
        for idx in np.array_split(rng.permutation(len(x)), per_epoch):
            loss = ((net(x[idx]) - (y[idx] - mean) / scale) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
    net.eval()
    with torch.no_grad():
        return torch.cat([net(x_test[i : i + 512]) for i in range(0, len(x_test), 512)]).mul(scale).add(mean).numpy()


def token_reader(n_tokens: int, hidden: int, n_out: int, layers: int = 2):
    """Two transformer layers (4 heads, dropout 0.1) over (N, tokens, hidden) image tokens, with learned
    positions and a summary token read by a linear head: a reader shaped like a small language model."""
    import torch

    heads = 4 if hidden % 4 == 0 else 1

    class Reader(torch.nn.Module):
        def __init__(self):
            super().__init__()
            layer = torch.nn.TransformerEncoderLayer(hidden, heads, 2 * hidden, 0.1, batch_first=True)
            self.encoder = torch.nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
            self.pos = torch.nn.Parameter(torch.zeros(n_tokens, hidden))
            self.summary = torch.nn.Parameter(torch.zeros(1, 1, hidden))
            self.head = torch.nn.Linear(hidden, n_out)

        def forward(self, x):
            x = torch.cat([self.summary.expand(len(x), 1, hidden), x + self.pos], 1)
            return self.head(self.encoder(x)[:, 0])

    return Reader()


def token_reader_predict(
    tokens_train: np.ndarray,
    y_train: np.ndarray,
    tokens_test: np.ndarray,
    epochs: int = 30,
    seed: int = 0,
    batch_size: int = 64,
    progress: bool = False,
) -> np.ndarray:
    """``token_reader`` trained on frozen tokens (standardised); test predictions."""
    import torch

    torch.manual_seed(seed)
    mu, sd = tokens_train.mean((0, 1)), tokens_train.std((0, 1)) + 1e-6

    def tensor(t):
        return torch.from_numpy(((t - mu) / sd).astype(np.float32))

    reader = token_reader(*tokens_train.shape[1:], y_train.shape[1])
    return train_regressor(
        reader, tensor(tokens_train), y_train, tensor(tokens_test), epochs, seed, batch_size, "token reader", progress
    )


def tower_predict(
    model,
    images_train: np.ndarray,
    y_train: np.ndarray,
    images_test: np.ndarray,
    epochs: int = 8,
    seed: int = 0,
    batch_size: int = 64,
    lr: float = 3e-4,
    progress: bool = False,
    schedule: str = "constant",
) -> np.ndarray:
    """A copy of ``model``'s vision tower and projector with a ``token_reader`` on top, all trained on
    the target (Adam, ``lr``): the ceiling of this tower's architecture on the probe. ``model`` is untouched."""
    import copy

    import torch

    from .pretrain import normalise_images

    torch.manual_seed(seed)
    tower = copy.deepcopy(model.model.vision_tower)
    projector = copy.deepcopy(model.model.multi_modal_projector)
    tokens = model.config.mm_tokens_per_image
    reader = token_reader(tokens, model.config.text_config.hidden_size, y_train.shape[1])

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.tower, self.projector, self.reader = tower, projector, reader

        def forward(self, pixels):
            return self.reader(self.projector(self.tower(pixel_values=pixels).last_hidden_state))

    net = Net()
    return train_regressor(
        net,
        normalise_images(images_train),
        y_train,
        normalise_images(images_test),
        epochs,
        seed,
        batch_size,
        "vision tower",
        progress,
        lr=lr,
        schedule=schedule,
    )


def cnn_predict(
    images_train: np.ndarray,
    y_train: np.ndarray,
    images_test: np.ndarray,
    epochs: int = 20,
    seed: int = 0,
    batch_size: int = 64,
    progress: bool = False,
) -> np.ndarray:
    """A small CNN (three conv layers, 32-64-64 channels, max-pooling, a 256-unit head) trained from the
    pixels: the reference for what the image holds."""
    import torch

    torch.manual_seed(seed)
    side = images_train.shape[1] // 8
    net = torch.nn.Sequential(
        torch.nn.Conv2d(3, 32, 3, padding=1),
        torch.nn.ReLU(),
        torch.nn.MaxPool2d(2),
        torch.nn.Conv2d(32, 64, 3, padding=1),
        torch.nn.ReLU(),
        torch.nn.MaxPool2d(2),
        torch.nn.Conv2d(64, 64, 3, padding=1),
        torch.nn.ReLU(),
        torch.nn.MaxPool2d(2),
        torch.nn.Flatten(),
        torch.nn.Linear(64 * side * side, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, y_train.shape[1]),
    )

    def tensor(images):
        return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0

    return train_regressor(
        net, tensor(images_train), y_train, tensor(images_test), epochs, seed, batch_size, "pixel CNN", progress
    )


def vision_probe(
    model="micro",
    n_episodes: int = 3000,
    seed: int = VISION_PROBE_SEED,
    steps: int = 12,
    test_fraction: float = 0.2,
    reader_epochs: int = 30,
    cnn_epochs: int = 20,
    tower_epochs: int = 0,
    states: ProbeStates | None = None,
    progress: bool = True,
):
    """The probe's table: one row per (quantity, reader) with the mean Euclidean error on the held-out
    episodes (cm) and the share within the carrot's capture radius (``within_capture``). ``model``: a loaded VLM or a name for ``loader.load``;
    ``reader_epochs=0`` / ``cnn_epochs=0`` leave the transformer reader / the pixel reference out;
    ``tower_epochs > 0`` adds the tower trained end to end (minutes per epoch on a CPU; Gemma-3-style
    models, micro normalisation). Returns a ``pandas.DataFrame``."""
    import pandas as pd

    processor = None
    if isinstance(model, str):
        from ..models.loader import load

        model, processor = load(model)
    if states is None:
        states = random_walk_states(n_episodes, seed, steps, image_size=model.config.vision_config.image_size)
    episodes = np.unique(states.episode)
    if len(episodes) < 2:
        raise ValueError("the probe needs states from at least two episodes (one to fit, one to test)")
    first_test = episodes[min(len(episodes) - 1, max(1, int(round(len(episodes) * (1 - test_fraction)))))]
    test = states.episode >= first_test
    tokens = image_tokens(model, states.images, processor=processor)
    feats = tokens.reshape(len(tokens), -1)
    rows = []
    for q in QUANTITIES:
        y = states.quantity(q)
        preds = {READERS[0]: np.broadcast_to(y[~test].mean(0), y[test].shape)}
        preds[READERS[1]], alpha = ridge_predict(feats[~test], y[~test], feats[test])
        if reader_epochs:
            preds[READERS[2]] = token_reader_predict(
                tokens[~test], y[~test], tokens[test], epochs=reader_epochs, seed=seed, progress=progress
            )
        if tower_epochs:
            preds[READERS[3]] = tower_predict(
                model,
                states.images[~test],
                y[~test],
                states.images[test],
                epochs=tower_epochs,
                seed=seed,
                progress=progress,
            )
        if cnn_epochs:
            preds[READERS[4]] = cnn_predict(
                states.images[~test], y[~test], states.images[test], epochs=cnn_epochs, seed=seed, progress=progress
            )
        for reader, p in preds.items():
            err = np.linalg.norm(p - y[test], axis=1)
            rows.append(
                {
                    "quantity": q,
                    "reader": reader,
                    "error_cm": float(err.mean()),
                    "median_cm": float(np.median(err)),
                    "within_capture": float((err <= CAPTURE_RADIUS_CM).mean()),
                    "n_train": int((~test).sum()),
                    "n_test": int(test.sum()),
                    "ridge_alpha": alpha if reader == READERS[1] else float("nan"),
                }
            )
    return pd.DataFrame(rows)


def error_by_distance(
    predicted: np.ndarray, truth: np.ndarray, edges_cm=(0, 3, 6, 10, 15, 25, np.inf), within_cm: float = 3.0
):
    """The probe's error split by how far the carrot truly is from the gripper (``truth`` is the
    displacement, cm): a closed loop converges only if the error shrinks as the gripper gets close,
    so the first bins are the ones that decide a grasp. One row per bin: states, mean and median
    error, and the share within ``within_cm`` (the carrot's measured capture radius by default)."""
    import pandas as pd

    predicted, truth = np.asarray(predicted, float), np.asarray(truth, float)
    if predicted.shape != truth.shape:
        raise ValueError(f"predicted {predicted.shape} and truth {truth.shape} differ in shape")
    err, dist = np.linalg.norm(predicted - truth, axis=1), np.linalg.norm(truth, axis=1)
    rows = []
    for lo, hi in zip(edges_cm[:-1], edges_cm[1:]):
        m = (dist >= lo) & (dist < hi)
        if m.any():
            rows.append(
                {
                    "distance_cm": f"{lo:g}-{hi:g}",
                    "states": int(m.sum()),
                    "error_cm": float(err[m].mean()),
                    "median_cm": float(np.median(err[m])),
                    f"within_{within_cm:g}_cm": float((err[m] <= within_cm).mean()),
                }
            )
    return pd.DataFrame(rows)


def near_goal_scores(predicted: np.ndarray, truth: np.ndarray, near_cm: float = NEAR_GOAL_CM) -> dict:
    """What decides a grasp, from held-out predictions of the gripper-to-carrot offset (cm): the mean
    error overall and on the states nearer than ``near_cm``, and the share of those within the
    carrot's capture radius (``CAPTURE_RADIUS_CM``)."""
    predicted, truth = np.asarray(predicted, float), np.asarray(truth, float)
    if predicted.shape != truth.shape:
        raise ValueError(f"predicted {predicted.shape} and truth {truth.shape} differ in shape")
    err, near = np.linalg.norm(predicted - truth, axis=1), np.linalg.norm(truth, axis=1) < near_cm
    return {
        "error_cm": float(err.mean()),
        "near_error_cm": float(err[near].mean()) if near.any() else float("nan"),
        "near_within_capture": float((err[near] <= CAPTURE_RADIUS_CM).mean()) if near.any() else float("nan"),
        "near_states": int(near.sum()),
        "test_states": len(err),
    }


def held_out_split(episode: np.ndarray, test_fraction: float = 0.2) -> np.ndarray:
    """(N,) bool: True for the states of the last ``test_fraction`` of the episodes (held out whole)."""
    episodes = np.unique(episode)
    if len(episodes) < 2:
        raise ValueError("the probe needs states from at least two episodes (one to fit, one to test)")
    first_test = episodes[min(len(episodes) - 1, max(1, int(round(len(episodes) * (1 - test_fraction)))))]
    return episode >= first_test


def row_value(row: dict, key: str, default: float = 0.0) -> float:
    """A result row's setting ``key``; ``default`` for rows written before the setting existed (a
    missing column, or the NaN a CSV gives it)."""
    value = row.get(key, default)
    return default if value is None or value != value else float(value)


def row_approach(row: dict) -> float:
    """A result row's ``approach`` share (rows written before the option existed: 0, a plain walk)."""
    return row_value(row, "approach")


#: The headroom sweep's options: (rendering name in ``sim.scene.RENDERINGS``, image size in px).
SWEEP_OPTIONS = (
    ("classic", 64),
    ("shadows", 64),
    ("counter", 64),
    ("counter+shadows", 64),
    ("classic", 96),
    ("classic", 128),
)


def rendering_sweep(
    options=SWEEP_OPTIONS,
    n_episodes: int = 1500,
    seed: int = VISION_PROBE_SEED,
    steps: int = 12,
    cnn_epochs: int = 15,
    model_seeds=(0,),
    test_fraction: float = 0.2,
    out=None,
    progress: bool = True,
    approach: float = 0.5,
):
    """The image's headroom under each rendering: the pixel CNN (``cnn_predict``) fitted on the same
    probe states (same seeds, so the same positions; ``approach`` of the episodes end near the carrot,
    ``random_walk_states``) rendered as each option says, scored on the same held-out episodes by ``near_goal_scores``. ``options``: (rendering, image size) pairs. One row per
    option and model seed; with ``out`` (a CSV path) each row is appended as it is measured and rows
    already there are not measured again, so an interrupted sweep resumes. Returns a ``pandas.DataFrame``."""
    import pandas as pd

    from ..core.storage import atomic_write_text

    done = pd.read_csv(out) if out is not None and os.path.exists(out) else pd.DataFrame()
    rows = done.to_dict("records")
    for rendering, size in options:
        todo = [
            m
            for m in model_seeds
            if not any(
                r["rendering"] == rendering
                and r["image_size"] == size
                and r["model_seed"] == m
                and r["episodes"] == n_episodes
                and row_approach(r) == approach
                for r in rows
            )
        ]
        if not todo:
            continue
        t0 = time.perf_counter()
        states = random_walk_states(
            n_episodes, seed, steps, image_size=size, rendering=rendering, progress=progress, approach=approach
        )
        render_s = time.perf_counter() - t0
        test = held_out_split(states.episode, test_fraction)
        y = states.quantity(QUANTITIES[0])
        for m in todo:
            t0 = time.perf_counter()
            pred = cnn_predict(
                states.images[~test], y[~test], states.images[test], epochs=cnn_epochs, seed=m, progress=progress
            )
            rows.append(
                {
                    "rendering": rendering,
                    "image_size": size,
                    "model_seed": m,
                    "episodes": n_episodes,
                    "approach": approach,
                    "train_states": int((~test).sum()),
                    "cnn_epochs": cnn_epochs,
                    **near_goal_scores(pred, y[test]),
                    "render_s": round(render_s, 1),
                    "fit_s": round(time.perf_counter() - t0, 1),
                }
            )
            if out is not None:
                atomic_write_text(out, pd.DataFrame(rows).to_csv(index=False))
    return pd.DataFrame(rows)


def sweep_summary(table):
    """The sweep's rows per option (and per ``approach`` share, so that different states never share a
    row): mean and spread (standard deviation over model seeds) of the near-goal error, sorted best
    first; within one set of states the first row is the rendering to choose."""
    table = table.assign(approach=[row_approach(r) for r in table.to_dict("records")])
    g = table.groupby(["approach", "rendering", "image_size"])
    out = g.agg(
        error_cm=("error_cm", "mean"),
        near_error_cm=("near_error_cm", "mean"),
        near_error_sd=("near_error_cm", "std"),
        near_within_capture=("near_within_capture", "mean"),
        near_states=("near_states", "first"),
        seeds=("model_seed", "count"),
    )
    return out.sort_values("near_error_cm").reset_index()


def probe_verdict(table) -> str:
    """One sentence: how far the frozen features leave the gripper-to-carrot displacement, against the
    pixels' reference and the carrot's measured capture radius."""
    t = table[table["quantity"] == QUANTITIES[0]].set_index("reader")["error_cm"]
    best = min((r for r in READERS[1:3] if r in t), key=lambda r: t[r])
    text = (
        f"Read from the frozen image tokens ({best.split(', ')[-1]} read-out), the carrot's place relative to the gripper is "
        f"off by {t[best]:.1f} cm on average (always guessing the mean: {t[READERS[0]]:.1f} cm"
    )
    if READERS[3] in t:
        text += f"; the same tower trained end to end on it: {t[READERS[3]]:.1f} cm"
    if READERS[4] in t:
        text += f"; a small CNN on the same pixels: {t[READERS[4]]:.1f} cm"
    return text + f"), against the carrot's measured capture radius of {CAPTURE_RADIUS_CM} cm."
