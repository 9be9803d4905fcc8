"""Pretraining the micro VLM on the mini-internet (the paper's 'internet-scale pretraining', in miniature).

``pretrain(config, seed)`` trains ``micro`` (or any Gemma-3-style VLM built by ``micro.build_micro``)
on question-answer items of ``world.corpus_items``: one user turn with the image and the question,
the answer as the target (labels are -100 on the prompt and image tokens). The loop:

- a progress bar, with loss and tokens/s;
- periodic MiniBench evaluation on a fixed subset (``eval_items``) through ``minibench.answer_minibench``;
- resumable checkpoints (model, optimiser, scheduler, step, RNG state) written atomically to the
  run folder every ``checkpoint_every`` steps; an interrupted run resumes from the last one;
- a run folder (``runs/pretrain/<name>_s<seed>/``) with ``config.json`` and ``metrics.jsonl``
  (one JSON line per log or eval event), which the plots read.

The staged recipe (``PRESETS['paper']``; real VLMs are built in stages too):

1. **Vision** (``vision_steps``): the SigLIP tower and the multimodal projector learn, with a linear
   head, what every image token's cell shows: which objects, cards, containers or the hand, and which
   colours (multi-hot targets from the simulator's segmentation rendering, ``world.token_targets``).
   Options, off in the shipped base and on in the candidate ``PRESETS['localise']``: a sine-cosine
   start for the patch positions (``vision_position_init``), targets that say where in the cell
   each class is (``vision_sub_cells``), and stage 1's own scenes with objects anywhere on the
   counter (``vision_scenes``, ``vision_jitter``); docs/history.md has what each bought.
   Stage 1 is checkpointed every ``checkpoint_every`` steps too, and a run cut off in it goes on
   from there.
2. **Language with a frozen tower** (``freeze_vision_steps``): the projector and the language model
   learn the question-answer items, on a curriculum (``phases``): first only the English presence
   questions ('Is there a X?'), then every question family that names what to look for
   (``CONDITIONED``) with the translation items, then everything, those families and the weakest
   ones (``UPWEIGHTED``) up-weighted (``family_weights``). Beside the scene items the corpus holds
   ``text_items`` extra text-only questions (``pretraining_items``), MiniBench's number questions
   left out.

Why staged: trained end to end from scratch, a model learns the text-only prior and never uses the
image. A fresh language model binds a question word to the objects quickly when the image tokens
carry them cleanly, and slowly from a weak tower (the diagnostic ladder, ``pretraining.ladder``, measures
it), so stage 1 makes the tokens clean and the curriculum teaches that binding alone first. The
measurements behind the recipe are in docs/history.md.
Images are rendered at the model's input size and normalised exactly as ``Gemma3ImageProcessorPil``
does (tested), so batches are built from cached uint8 scenes without calling the processor per step.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..core.errors import UnknownName, lookup
from ..core.storage import append_jsonl, atomic_dir, atomic_path, check_settings, read_jsonl, rewrite_jsonl
from ..models.micro import PROJECTOR_INIT_STD


@dataclass
class PretrainConfig:
    """Hyper-parameters of a pretraining run. Presets: ``PRESETS['quick' | 'teach' | 'paper']``."""

    name: str = "micro_base"
    n_scenes: int = 4000  # pretraining scenes (seeds 0..n_scenes-1, never MiniBench's)
    steps: int = 3000
    batch_size: int = 32
    lr: float = 1e-3
    vision_lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_steps: int = 100
    freeze_vision_steps: int = 0
    # stage 3: after ``steps`` (the cosine horizon), this many more steps at the final learning rate
    # (10% of lr and vision_lr) with every parameter training, the tower included (0: none)
    tune_steps: int = 0
    # stage 1: the vision tower and projector on dense per-token targets (0: skip)
    vision_steps: int = 0
    # how a fresh tower's patch positions start: "random" (SigLIP's default normal init) or "sincos2d"
    # (a fixed 2-D sine-cosine table, still trained afterwards; see ``sincos2d_positions``)
    vision_position_init: str = "random"
    # stage 1's fine targets: each token also says in which of its sub x sub sub-cells each class is (1: none)
    vision_sub_cells: int = 1
    # stage 1's own scenes (0: the question scenes): this many, from seed VISION_SEED_OFFSET, each
    # object, card and container up to vision_jitter (m) from its cell's centre (0.05: anywhere on the counter)
    vision_scenes: int = 0
    vision_jitter: float = 0.012
    # stage 1 also regresses where each object and the gripper are (world.position_targets, cm) from
    # the image tokens, through an attention head (PositionHead), with this weight (0: none); stage 1's
    # own scenes then put the gripper anywhere in the tasks' reach (RandomScene.WORKSPACE_BOX)
    vision_position_weight: float = 0.0
    # the share of stage 1's own scenes whose gripper is placed near one of the objects, low over the
    # counter (RandomScene.near: within 8 cm, 1.2-12 cm up), as a hand about to take something (0: none)
    vision_near: float = 0.0
    # how every scene is rendered: a name in sim.scene.RENDERINGS ("classic": the shipped base's)
    rendering: str = "classic"
    vision_batch_size: int = 64
    vision_stage_lr: float = 1e-3
    # curriculum: ((until_step, families), ...): before until_step only those question families
    # ('presence', or 'category/family' such as 'perception/presence' for the English ones) are
    # sampled; after the last phase, every item (weighted by family_weights, default 1)
    phases: tuple = ()
    family_weights: dict = field(default_factory=dict)
    # extra image-independent text questions (world.text_items) beside the scene items: the plain-text
    # share of the mini-internet, where copying and comparing numbers is learned (0: none)
    text_items: int = 0
    # web texts (world.web_texts: Python lists, headlines, physics and everyday prose) read as
    # 'Continue the text' items (world.continuation_items): the words of the paper's prompts that the
    # scene questions never use (0: none, as in the shipped base)
    web_items: int = 0
    # the pointing family (world.pointing_questions: 'Point to the carrot.' -> '(0.41, 0.62)', which
    # of two is closer to the gripper) in every question scene's items (False: none, as in the shipped base)
    pointing: bool = False
    eval_every: int = 500
    eval_items: int = 280  # MiniBench items (every k-th, so all categories) scored at each evaluation
    checkpoint_every: int = 500
    log_every: int = 25
    threads: int | None = None  # torch threads (None: torch's default)
    out_root: str = "runs/pretrain"
    micro: dict = field(default_factory=dict)  # MicroConfig overrides for a fresh model


#: Question families that name what to look for (an object, a colour, a card): the answer depends
#: on binding a word of the question to a place in the image.
PRESENCE = ("perception/presence",)  # English first: the other languages' names are learned later
CONDITIONED = ("presence", "colour", "which_colour", "left_of", "above")
TRANSLATION = ("name", "instruction")  # text items that teach the other languages' object names
#: Families the 10,000-step run left weakest (nearest 0.47, forward 0.61, larger 4/13, magnitude 0/11):
#: weighted like the conditioned ones in the last phase
UPWEIGHTED = ("nearest", "forward", "larger", "magnitude")

#: The staged recipe (see the module docstring): stage 1 dense vision targets, then the language
#: model learns with the tower frozen, on a curriculum that starts with the presence questions.
STAGED = dict(
    lr=3e-4,
    warmup_steps=200,
    vision_stage_lr=1e-3,
    vision_batch_size=64,
    family_weights={f: 2.0 for f in CONDITIONED + UPWEIGHTED},
)

PRESETS = {
    "quick": PretrainConfig(
        name="quick",
        n_scenes=60,
        steps=30,
        batch_size=8,
        eval_every=30,
        eval_items=28,
        checkpoint_every=15,
        log_every=5,
        warmup_steps=5,
    ),
    "teach": PretrainConfig(
        name="teach",
        n_scenes=1500,
        steps=1500,
        batch_size=32,
        eval_every=250,
        checkpoint_every=250,
        **{**STAGED, "warmup_steps": 100},
        vision_steps=500,
        freeze_vision_steps=1500,
        phases=((500, PRESENCE),),
    ),
    "paper": PretrainConfig(
        name="micro_base",
        n_scenes=6000,
        steps=12000,
        batch_size=32,
        eval_every=500,
        checkpoint_every=500,
        **STAGED,
        vision_steps=3000,
        freeze_vision_steps=12000,
        text_items=16000,
        phases=((1500, PRESENCE), (3500, CONDITIONED + TRANSLATION)),
    ),
}
#: The candidate next base (not run or shipped yet): the shipped recipe with the tower that did best in
#: single perception-probe runs (docs/history.md): 4 px patches (256 patches, pooled to 16 tokens), sine-cosine
#: patch positions, and a stage 1 with sub-cell targets on its own continuous scenes.
PRESETS["localise"] = replace(
    PRESETS["paper"],
    name="micro_base_localise",
    micro={"patch_size": 4},
    vision_position_init="sincos2d",
    vision_sub_cells=4,
    vision_scenes=24000,
    vision_jitter=0.05,
)
#: The base whose vision localises (candidate; its stage 1 is gated on the perception probe before the
#: long language stage): a convolutional stem in place of the patchify layer (``conv_stem``: 3 stride-2
#: convolutions to the same 8 x 8 grid, 2 encoder layers, pooled to 16 tokens), stage 1 on its own
#: continuous scenes with the gripper over the tasks' whole reach and each object's and the gripper's
#: position as regression targets, and the pointing and web families in the corpus. The rendering stays
#: 'classic': in the headroom sweep shadows did not lower the pixel CNN's near-goal error (docs/vision.md).
PRESETS["stem"] = replace(
    PRESETS["paper"],
    name="micro_base_stem",
    micro={"stem_channels": (32, 64, 128), "patch_size": 8, "vision_layers": 2},
    vision_position_init="sincos2d",
    vision_scenes=24000,
    vision_jitter=0.05,
    vision_position_weight=1.0,
    vision_stage_lr=3e-4,
    pointing=True,
    web_items=16000,
)
#: The 'stem' recipe with the tower that passed the tower search (docs/vision.md): each stem stage a
#: stride-1 convolution and 2 x 2 max-pooling (the pixel CNN's layers), and the projector drawn from a
#: normal of spread 1 / sqrt(128) instead of Gemma-3's zeros, which starve the tower trained from scratch.
PRESETS["pool"] = replace(
    PRESETS["stem"],
    name="micro_base_pool",
    micro={
        "stem_channels": (32, 64, 128),
        "stem_downsample": "maxpool",
        "patch_size": 8,
        "vision_layers": 2,
        "projector_init_std": PROJECTOR_INIT_STD,
    },
)


#: The 'pool' recipe with the stem initialised as PyTorch's nn.Conv2d is (``stem_init="pytorch"``, the
#: tower search's best) and 5,000 steps of stage 1: the stage 1 that came closest to gate 4 (passed on
#: the plain walk with seed 0, missed with seed 1; docs/vision.md, section 3). Not run or shipped as a base.
PRESETS["grasp"] = replace(
    PRESETS["pool"],
    name="micro_base_grasp",
    micro={**PRESETS["pool"].micro, "stem_init": "pytorch"},
    vision_steps=5000,
)

#: The 'grasp' recipe with half of stage 1's scenes holding the gripper near an object, low over the
#: counter (``vision_near``): the poses of a grasp's last chunks, which scenes with the gripper anywhere in
#: the reach seldom show. Stage 1 is gated on the perception probe (docs/vision.md, section 3).
PRESETS["reach"] = replace(PRESETS["grasp"], name="micro_base_reach", vision_near=0.5)
#: The 'reach' recipe with three times the stage 1 (15,000 steps on 48,000 scenes, about 20 epochs):
#: the stage 1 whose frozen tokens pass gate 4 in all four cells (approach states and the plain walk,
#: two seeds), read by the transformer reader fitted on 21,420 states (docs/vision.md, section 3);
#: at 10,000 steps seed 0 missed by 0.07 cm near the goal. Its stage-1 runs are
#: ``experiments/stage1_gate.py --presets reach --vision-steps 15000 --vision-scenes 48000``'s; the next base.
PRESETS["reach_long"] = replace(PRESETS["reach"], name="micro_base_reach_long", vision_steps=15000, vision_scenes=48000)


# --- data --------------------------------------------------------------------------------------


def normalise_images(images: np.ndarray):
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float32 in [-1, 1], as the micro processor does (mean = std = 0.5)."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
    return (x - 0.5) / 0.5


class QADataset:
    """Tokenised question-answer items over cached scene images.

    Each example: ``input_ids`` (prompt + answer + end of turn), the position where the answer
    starts, and the index of its scene image.
    """

    def __init__(self, items: list[dict], processor):
        from ..models.loader import chat_prompt

        tok = processor.tokenizer
        images, index = [], {}
        self.ids, self.starts, self.image_of, self.category, self.family = [], [], [], [], []
        end = tok.convert_tokens_to_ids("<end_of_turn>")
        prompts = {}
        for it in items:
            key = it["scene_seed"]
            if key not in index:
                index[key] = len(images)
                images.append(it["image"])
            q = it["question"]
            if q not in prompts:
                # the expanded prompt (image placeholder -> 16 image tokens) tokenised once per question text
                text = chat_prompt(processor, q, 1).replace(processor.boi_token, processor.full_image_sequence)
                prompts[q] = tok(text, add_special_tokens=False)["input_ids"]
            p = prompts[q]
            a = tok(it["answer"], add_special_tokens=False)["input_ids"]
            self.ids.append(p + a + [end])
            self.starts.append(len(p))
            self.image_of.append(index[key])
            self.category.append(it["category"])
            self.family.append(it.get("family", ""))
        self.images = np.stack(images)
        self.pad = tok.pad_token_id
        self.image_token = tok.convert_tokens_to_ids("<image_soft_token>")

    def __len__(self):
        return len(self.ids)

    def batch(self, idx):
        """A padded batch (right padding): input_ids, attention_mask, token_type_ids, labels, pixel_values."""
        import torch

        n = max(len(self.ids[i]) for i in idx)
        ids = torch.full((len(idx), n), self.pad, dtype=torch.long)
        labels = torch.full((len(idx), n), -100, dtype=torch.long)
        mask = torch.zeros((len(idx), n), dtype=torch.long)
        for r, i in enumerate(idx):
            seq = torch.tensor(self.ids[i])
            ids[r, : len(seq)] = seq
            mask[r, : len(seq)] = 1
            labels[r, self.starts[i] : len(seq)] = seq[self.starts[i] :]  # only the answer is a target
        token_type = (ids == self.image_token).long()
        return {
            "input_ids": ids,
            "attention_mask": mask,
            "token_type_ids": token_type,
            "labels": labels,
            "pixel_values": normalise_images(self.images[[self.image_of[i] for i in idx]]),
        }


# --- stage 1: the vision tower on dense targets -----------------------------------------------


def sincos2d_positions(n_side: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """(n_side * n_side, dim) 2-D sine-cosine position table (row-major patches, as SigLIP flattens
    them): a quarter of the dimensions each for sin(x), cos(x), sin(y), cos(y) over geometric
    frequencies (the ``sincos2d`` position embedding of ViT codebases such as big_vision and MAE)."""
    if dim % 4:
        raise ValueError(f"a 2-D sine-cosine table needs a width divisible by 4, got {dim}")
    rows, cols = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    quarter = dim // 4
    omega = 1.0 / temperature ** (np.arange(quarter) / quarter)
    x, y = cols.reshape(-1, 1) * omega, rows.reshape(-1, 1) * omega
    return np.concatenate([np.sin(x), np.cos(x), np.sin(y), np.cos(y)], axis=1).astype(np.float32)


def init_vision_positions(model, kind: str = "sincos2d") -> None:
    """Start the vision tower's (learned) patch-position embeddings from ``kind``: "sincos2d" or "random"
    (leave SigLIP's initialisation). In one run on the perception probe's states, a fresh tower trained
    end to end for 6 epochs located the carrot relative to the gripper to 6.7 cm from a sine-cosine
    start and to 11.6 cm from the random one. Single fresh-tower runs are fragile
    (docs/history.md)."""
    import torch

    if kind == "random":
        return
    if kind != "sincos2d":
        raise UnknownName(f"unknown vision_position_init {kind!r}; use 'random' or 'sincos2d'")
    emb = model.model.vision_tower.embeddings.position_embedding
    n_side = int(round(emb.weight.shape[0] ** 0.5))
    if n_side * n_side != emb.weight.shape[0]:
        raise ValueError(f"the tower has {emb.weight.shape[0]} patch positions, not a square grid")
    with torch.no_grad():
        emb.weight.copy_(torch.from_numpy(sincos2d_positions(n_side, emb.weight.shape[1])))


class VisionTargets:
    """Cached images and per-token multi-hot targets for vision pretraining: what each image token's
    cell shows (``world.token_targets``) and, with ``sub`` > 1, where in the cell (``world.fine_token_targets``,
    appended after them; ``n_coarse`` says where they start). With ``positions``, also where each
    object and the gripper are (``world.position_targets``: ``positions`` (N, K, 3) cm, ``present`` (N, K))."""

    def __init__(self, scenes, side: int, sub: int = 1, positions: bool = False):
        from ..models.world import fine_token_targets, position_targets, token_targets

        self.images = np.stack([sc.image for sc in scenes])
        self.targets = np.stack([token_targets(sc, side) for sc in scenes])
        self.n_coarse = self.targets.shape[2]
        if sub > 1:
            self.targets = np.concatenate(
                [self.targets, np.stack([fine_token_targets(sc, side, sub) for sc in scenes])], axis=2
            )
        self.positions = self.present = None
        if positions:
            pos, present = zip(*(position_targets(sc) for sc in scenes))
            self.positions, self.present = np.stack(pos), np.stack(present)

    def __len__(self):
        return len(self.images)


def vision_head(model, n_targets: int | None = None):
    """The linear probe that stage 1 trains beside the tower (image-token features -> targets);
    ``n_targets`` defaults to the coarse targets' width (classes and colours)."""
    import torch

    from ..sim.env import SEGMENT_CLASSES
    from ..sim.scene import COLOUR_RGBA

    return torch.nn.Linear(
        model.config.text_config.hidden_size, n_targets or len(SEGMENT_CLASSES) - 1 + len(COLOUR_RGBA)
    )


#: Positions are regressed in units of this many cm (about the counter's spread), so the loss is of order 1.
POSITION_SCALE_CM = 10.0


def position_head(model, n_targets: int):
    """Stage 1's position read-out: one learned query per thing (``world.POSITION_TARGETS``) attends over
    the image tokens (one cross-attention layer, 4 heads) and a linear map gives its (x, y, z): a
    read-out shaped like the language model's attention, so what it needs is in the tokens themselves."""
    import torch

    hidden = model.config.text_config.hidden_size

    class PositionHead(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.queries = torch.nn.Parameter(torch.randn(n_targets, hidden) * hidden**-0.5)
            self.attend = torch.nn.MultiheadAttention(hidden, 4 if hidden % 4 == 0 else 1, batch_first=True)
            self.norm = torch.nn.LayerNorm(hidden)
            self.out = torch.nn.Linear(hidden, 3)

        def forward(self, tokens):  # (B, T, hidden) -> (B, K, 3) in POSITION_SCALE_CM units about the counter's centre
            q = self.queries.expand(len(tokens), -1, -1)
            return self.out(self.norm(self.attend(q, tokens, tokens, need_weights=False)[0] + q))

    return PositionHead()


#: The counter's centre (cm, base frame): positions are regressed about it.
POSITION_CENTRE_CM = (35.0, 0.0, 5.0)


def position_loss(pred, positions, present):
    """Mean squared error of the present things' positions, in ``POSITION_SCALE_CM`` units."""
    import torch

    target = (positions - torch.tensor(POSITION_CENTRE_CM)) / POSITION_SCALE_CM
    err = ((pred - target) ** 2).sum(-1)
    return (err * present).sum() / present.sum().clamp(min=1)


def head_positions(model, head, images: np.ndarray, batch_size: int = 128) -> np.ndarray:
    """(N, K, 3) where the position head places each of ``world.POSITION_TARGETS`` in ``images``
    (cm, base frame), read from the model's image tokens."""
    import torch

    preds = []
    with torch.no_grad():
        for i in range(0, len(images), batch_size):
            tokens = model.model.get_image_features(normalise_images(images[i : i + batch_size])).pooler_output
            preds.append(head(tokens).numpy() * POSITION_SCALE_CM + np.array(POSITION_CENTRE_CM))
    return np.concatenate(preds)


def position_metrics(model, head, data: VisionTargets, batch_size: int = 128) -> dict:
    """Held-out error (cm) of the position head: the carrot's (x, y) and the gripper's (x, y, z), mean Euclidean."""
    from ..models.world import POSITION_TARGETS

    pred = head_positions(model, head, data.images, batch_size)
    c, g = POSITION_TARGETS.index("carrot"), len(POSITION_TARGETS) - 1
    has = data.present[:, c]
    carrot = np.linalg.norm(pred[has, c, :2] - data.positions[has, c, :2], axis=1)
    gripper = np.linalg.norm(pred[:, g] - data.positions[:, g], axis=1)
    return {"carrot_cm": float(carrot.mean()) if has.any() else float("nan"), "gripper_cm": float(gripper.mean())}


def vision_loss(logits, targets, n_coarse: int):
    """Stage 1's loss: binary cross-entropy on the coarse targets, plus the same on the fine ones when
    there are any (each averaged over its own entries, so adding the fine targets does not dilute the coarse)."""
    import torch

    bce = torch.nn.functional.binary_cross_entropy_with_logits
    loss = bce(logits[..., :n_coarse], targets[..., :n_coarse])
    if targets.shape[-1] > n_coarse:
        loss = loss + bce(logits[..., n_coarse:], targets[..., n_coarse:])
    return loss


def vision_metrics(model, head, data: VisionTargets, batch_size: int = 128) -> dict:
    """Held-out quality of the image-token features: binary cross-entropy per target, per-token F1
    of the multi-hot targets, and per-image accuracy of 'which objects are in the image' (a class is present when any token says so)."""
    import torch

    from ..sim.env import SEGMENT_CLASSES
    from ..sim.scene import OBJECTS

    obj = [SEGMENT_CLASSES.index(o) - 1 for o in OBJECTS]
    tp = fp = fn = 0
    exact, bce = [], []
    with torch.no_grad():
        for i in range(0, len(data), batch_size):
            x = normalise_images(data.images[i : i + batch_size])
            logits = head(model.model.get_image_features(x).pooler_output)[..., : data.n_coarse]
            coarse = data.targets[i : i + batch_size, :, : data.n_coarse]
            bce.append(
                float(
                    torch.nn.functional.binary_cross_entropy_with_logits(
                        logits, torch.from_numpy(coarse), reduction="sum"
                    )
                )
            )
            pred = (logits > 0).numpy()
            y = coarse > 0.5
            tp += int((pred & y).sum())
            fp += int((pred & ~y).sum())
            fn += int((~pred & y).sum())
            exact += list((pred[:, :, obj].any(1) == y[:, :, obj].any(1)).all(1))
    return {
        "loss": sum(bce) / data.targets[..., : data.n_coarse].size,
        "token_f1": 2 * tp / max(1, 2 * tp + fp + fn),
        "objects_exact": float(np.mean(exact)),
    }


def pretrain_vision(
    model,
    train: VisionTargets,
    steps: int,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    heldout: VisionTargets | None = None,
    eval_every: int = 250,
    log=None,
    progress: bool = True,
    head=None,
    position_weight: float = 0.0,
    pos_head=None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 500,
    stop_at: int | None = None,
):
    """Stage 1: train the SigLIP tower and the multimodal projector (with a linear head) to say,
    for every image token, what its cell shows (classes and colours; binary cross-entropy), and, when
    ``train`` holds fine targets, where in the cell (``vision_loss``). With ``position_weight`` > 0 (and
    ``train`` made with ``positions=True``) a ``position_head`` also regresses where each object and the
    gripper are (``position_loss``, weighted). Returns the head, or (head, position head) with positions;
    ``log(record)`` receives train and eval records.

    With ``checkpoint`` (a file) the stage saves everything it needs to go on (tower, projector, heads,
    optimiser, schedule, step, random states) there every ``checkpoint_every`` steps, atomically, and a
    call that finds the file resumes from it: a stage done in pieces equals one done at once. ``stop_at``
    ends the call after that many steps in total (checkpointed); it then returns ``None``."""
    import torch
    from tqdm.auto import tqdm

    head = head if head is not None else vision_head(model, train.targets.shape[2])
    if position_weight:
        if train.positions is None:
            raise ValueError("position_weight needs VisionTargets(..., positions=True)")
        pos_head = pos_head if pos_head is not None else position_head(model, train.positions.shape[1])
    params = (
        list(model.model.vision_tower.parameters())
        + list(model.model.multi_modal_projector.parameters())
        + list(head.parameters())
        + (list(pos_head.parameters()) if position_weight else [])
    )
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 50) * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(1.0, s / max(1, steps)))))
    )
    rng = np.random.default_rng(seed)
    trained = {"model": model, "head": head, **({"position_head": pos_head} if position_weight else {})}
    start = 0
    if checkpoint is not None and Path(checkpoint).exists():
        state = torch.load(checkpoint, weights_only=False)
        for key, module in trained.items():
            module.load_state_dict(state[key])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        start = state["step"]
    end = steps if stop_at is None else min(steps, stop_at)
    model.train()
    losses = []
    for step in tqdm(
        range(start + 1, end + 1), desc="stage 1: vision", initial=start, total=steps, disable=not progress
    ):
        idx = rng.integers(len(train), size=batch_size)
        tokens = model.model.get_image_features(normalise_images(train.images[idx])).pooler_output
        loss = vision_loss(head(tokens), torch.from_numpy(train.targets[idx]), train.n_coarse)
        if position_weight:
            loss = loss + position_weight * position_loss(
                pos_head(tokens), torch.from_numpy(train.positions[idx]), torch.from_numpy(train.present[idx]).float()
            )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if log and step % 25 == 0:
            log({"event": "vision_train", "step": step, "loss": float(np.mean(losses[-25:]))})
        if heldout is not None and (step % eval_every == 0 or step == steps):
            model.eval()
            rec = {"event": "vision_eval", "step": step, **vision_metrics(model, head, heldout)}
            if position_weight and heldout.positions is not None:
                rec.update(position_metrics(model, pos_head, heldout))
            model.train()
            if log:
                log(rec)
            if progress:
                tqdm.write(str(rec))
        if checkpoint is not None and (step % checkpoint_every == 0 or step == end):
            state = {key: module.state_dict() for key, module in trained.items()}
            state.update(
                optimizer=opt.state_dict(),
                scheduler=sched.state_dict(),
                step=step,
                rng=rng.bit_generator.state,
                torch_rng=torch.get_rng_state(),
            )
            _atomic_torch_save(state, Path(checkpoint))
    if end < steps:
        return None
    return (head, pos_head) if position_weight else head


# --- the loop ----------------------------------------------------------------------------------


def phase_pools(cfg: PretrainConfig, data: QADataset) -> list:
    """[(until_step, (item indices, sampling probabilities))] for the curriculum: one entry per
    phase, then the weighted whole (``(None, None)``: uniform over every item, no weights)."""
    family = np.array(data.family)
    qualified = np.array([f"{c}/{f}" for c, f in zip(data.category, data.family)])
    pools = []
    for until, families in cfg.phases:
        idx = np.nonzero(np.isin(family, list(families)) | np.isin(qualified, list(families)))[0]
        if not len(idx):
            raise ValueError(f"no pretraining items of the families {families}; known: {sorted(set(data.family))}")
        pools.append((until, (idx, None)))
    if cfg.family_weights:
        w = np.array([cfg.family_weights.get(f, 1.0) for f in data.family], float)
        pools.append((float("inf"), (np.arange(len(data)), w / w.sum())))
    else:
        pools.append((float("inf"), (None, None)))
    return pools


def pretraining_items(cfg: PretrainConfig, scenes, image_size: int) -> list[dict]:
    """The corpus of a run: the scene items of ``world.corpus_items``, ``cfg.web_items`` continuations of
    ``world.web_texts`` and ``cfg.text_items`` extra text questions. With extra text, MiniBench's number-comparison questions (``world.SKILL_FAMILIES``;
    the question alone fixes the answer) are dropped from both, so the benchmark tests the skill."""
    from ..models.world import SKILL_FAMILIES, corpus_items, text_items
    from .minibench import load_benchmark

    items = corpus_items(cfg.n_scenes, seed=0, image_size=image_size, scenes=scenes, pointing=cfg.pointing)
    if cfg.web_items:
        from ..models.world import continuation_items, web_texts

        items += continuation_items(web_texts(max(1, cfg.web_items // 4), seed=2), cfg.web_items, scenes, seed=3)
    if not cfg.text_items:
        return items
    bench = load_benchmark().select_columns(["question", "family"])
    held_out = {q for q, f in zip(bench["question"], bench["family"]) if f in SKILL_FAMILIES}
    items = [it for it in items if not (it.get("family") in SKILL_FAMILIES and it["question"] in held_out)]
    return items + text_items(cfg.text_items, scenes, seed=1, exclude=held_out)


def run_dir(config: PretrainConfig, seed: int) -> Path:
    return Path(config.out_root) / f"{config.name}_s{seed}"


def _atomic_torch_save(obj, path: Path):
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _log(path: Path, record: dict):
    append_jsonl(path, record)


def pretrain_config(config: PretrainConfig | str) -> PretrainConfig:
    """The ``PretrainConfig`` of a preset name (``UnknownName`` listing them otherwise), or ``config`` itself."""
    return config if isinstance(config, PretrainConfig) else lookup(PRESETS, config, "preset")


def eval_subset(n: int):
    """Every k-th MiniBench item, so that a small subset covers every category."""
    from .minibench import load_benchmark

    bench = load_benchmark()
    step = max(1, len(bench) // n)
    return bench.select(range(0, len(bench), step)[:n])


def initial_model(cfg: PretrainConfig, seed: int):
    """The model a run starts from: the untrained micro checkpoint, or a fresh micro model of
    ``cfg.micro``'s shape with the same tokenizer."""
    from ..models.loader import load
    from ..models.micro import MicroConfig, build_micro

    if cfg.micro:
        _, base_proc = load("micro-untrained")
        return build_micro(base_proc.tokenizer, MicroConfig(**cfg.micro), seed)
    return load("micro-untrained")


def warmup_cosine(cfg: PretrainConfig):
    """The learning-rate factor of step ``s``: a linear warm-up over ``cfg.warmup_steps``, then a
    cosine decay to 10% at ``cfg.steps`` (and 10% after, through ``cfg.tune_steps``)."""

    def factor(step):
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return 0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(1.0, t)))

    return factor


def optimiser(model, cfg: PretrainConfig):
    """``(AdamW, its schedule, the vision tower's parameters)``: the tower at ``cfg.vision_lr``, the rest
    at ``cfg.lr``, both on ``warmup_cosine``."""
    import torch

    vision = [p for n, p in model.named_parameters() if "vision_tower" in n]
    other = [p for n, p in model.named_parameters() if "vision_tower" not in n]
    opt = torch.optim.AdamW(
        [{"params": other, "lr": cfg.lr}, {"params": vision, "lr": cfg.vision_lr}], weight_decay=cfg.weight_decay
    )
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(cfg)), vision


def save_checkpoint(path: Path, model, opt, sched, step: int, rng: np.random.Generator) -> None:
    """Everything a run needs to go on exactly as if it had not stopped (weights, optimiser,
    schedule, step, both random states), written atomically."""
    import torch

    state = {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": step,
        "rng": rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(),
    }
    _atomic_torch_save(state, path)


def restore_checkpoint(path: Path, model, opt, sched, rng: np.random.Generator, metrics: Path) -> int:
    """Load ``save_checkpoint``'s state into the run's objects; returns its step. What was logged after
    the checkpoint is dropped from ``metrics`` (the run logs it again as it goes on)."""
    import torch

    state = torch.load(path, weights_only=False)
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    rng.bit_generator.state = state["rng"]
    torch.set_rng_state(state["torch_rng"])
    step = state["step"]
    rewrite_jsonl(
        metrics, [r for r in read_jsonl(metrics) if r["event"].startswith("vision_") or r.get("step", 0) <= step]
    )
    return step


#: stage 1's resumable state while it runs (``pretrain_vision``'s ``checkpoint``); removed once it is done
VISION_CHECKPOINT = "vision_checkpoint.pt"


def vision_stage(
    cfg: PretrainConfig, model, scenes, seed: int, out: Path, progress: bool, stop_at: int | None = None
) -> bool:
    """Stage 1 (``cfg.vision_steps``): the tower and projector learn what each image token's cell
    shows (``pretrain_vision`` on dense targets), scored on 200 held-out scenes; the result is kept in
    ``<run>/vision_stage.pt``, so that an interrupted run does not repeat it. While it runs it is
    checkpointed every ``cfg.checkpoint_every`` steps (``<run>/vision_checkpoint.pt``), and a stage cut
    off goes on from there. ``stop_at`` ends the call after that many stage-1 steps; returns whether the
    stage is done."""
    import torch

    from ..models.world import BENCH_SEED_OFFSET, VISION_SEED_OFFSET, RandomScene, render_scenes

    metrics = out / "metrics.jsonl"
    ckpt = out / VISION_CHECKPOINT
    if ckpt.exists() and metrics.exists():  # what was logged after the checkpoint is logged again
        done = torch.load(ckpt, weights_only=False)["step"]
        rewrite_jsonl(
            metrics, [r for r in read_jsonl(metrics) if not r["event"].startswith("vision_") or r["step"] <= done]
        )
    image_size = model.config.vision_config.image_size
    init_vision_positions(model, cfg.vision_position_init)
    side = int(round(model.config.mm_tokens_per_image**0.5))
    sub, positions = cfg.vision_sub_cells, bool(cfg.vision_position_weight)
    # with position targets the gripper is seen over the tasks' whole reach, down to the counter
    ee_box = RandomScene.WORKSPACE_BOX if positions else RandomScene.EE_BOX
    heldout_seeds = range(BENCH_SEED_OFFSET, BENCH_SEED_OFFSET + 200)
    heldout = VisionTargets(
        render_scenes(heldout_seeds, image_size, labels=True, rendering=cfg.rendering, ee_box=ee_box),
        side,
        sub,
        positions,
    )
    if cfg.vision_scenes:
        seeds = range(VISION_SEED_OFFSET, VISION_SEED_OFFSET + cfg.vision_scenes)
        scenes = render_scenes(
            seeds,
            image_size,
            progress,
            labels=True,
            jitter=cfg.vision_jitter,
            rendering=cfg.rendering,
            ee_box=ee_box,
            near=cfg.vision_near,
        )
    heads = pretrain_vision(
        model,
        VisionTargets(scenes, side, sub, positions),
        cfg.vision_steps,
        cfg.vision_batch_size,
        cfg.vision_stage_lr,
        seed,
        heldout,
        eval_every=max(1, cfg.vision_steps // 4),
        log=lambda r: _log(metrics, r),
        progress=progress,
        position_weight=cfg.vision_position_weight,
        checkpoint=ckpt,
        checkpoint_every=cfg.checkpoint_every,
        stop_at=stop_at,
    )
    if heads is None:
        return False
    head, pos_head = heads if positions else (heads, None)
    saved = {"model": model.state_dict(), "head": head.state_dict()}
    if pos_head is not None:
        saved["position_head"] = pos_head.state_dict()
    _atomic_torch_save(saved, out / "vision_stage.pt")
    ckpt.unlink()
    return True


def minibench_record(model, processor, bench, step: int) -> dict:
    """The ``eval`` line of ``metrics.jsonl``: MiniBench accuracy overall, per category and per question
    family on the run's fixed subset ``bench``."""
    from .minibench import answer_minibench

    model.eval()
    res = answer_minibench(model, processor, bench, progress=False)
    model.train()
    fam = {}
    for c, f, row in zip(bench["category"], bench["family"], res["predictions"]):
        fam.setdefault(f"{c}/{f}", []).append(row["correct"])
    return {
        "event": "eval",
        "step": step,
        "accuracy": res["overall"]["accuracy"],
        **{f"acc/{k}": v["accuracy"] for k, v in res["categories"].items()},
        **{f"family/{k}": float(np.mean(v)) for k, v in sorted(fam.items())},
    }


def batch_indices(pools, step: int, n_items: int, batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """The items of step ``step``: drawn from the curriculum phase it falls in (``phase_pools``), with
    that phase's weights, or uniformly from every item once the curriculum has ended."""
    pool, probs = next((pl for until, pl in pools if step < until), (None, None))
    if pool is None:
        return rng.integers(n_items, size=batch_size)
    return pool[rng.choice(len(pool), size=batch_size, p=probs)]


def use_stage1(stage1: str | os.PathLike, config, seed: int, out: str | os.PathLike) -> bool:
    """Put the stage-1 result of ``stage1`` (a finished stage-1 run folder) into the pretraining run
    folder ``out``, so that ``pretrain`` goes on from it. Refused (``SettingsMismatch``) when that stage 1
    was made with other settings than ``config`` and ``seed`` (its name, folder and threads aside),
    and (``UserInputError``) when it has not finished. Returns False, doing nothing, when ``out`` has begun already (its own
    stage 1 or language stage is there)."""
    import shutil

    from ..core.errors import SettingsMismatch, UserInputError

    src, out = Path(stage1).expanduser(), Path(out)
    if (out / "vision_stage.pt").exists() or (out / "checkpoint.pt").exists():
        return False
    if not (src / "vision_stage.pt").is_file() or not (src / "config.json").is_file():
        raise UserInputError(f"{src} is not a finished stage-1 run: it needs vision_stage.pt and config.json")
    made = json.loads((src / "config.json").read_text())
    want = json.loads(json.dumps({**asdict(pretrain_config(config)), "seed": seed}))  # as config.json has it
    free = ("name", "out_root", "threads")  # where a run is kept and on how many threads: not what it learns
    changed = sorted(k for k in set(made) | set(want) if k not in free and made.get(k) != want.get(k))
    if changed:
        raise SettingsMismatch(
            f"{src} holds a stage 1 made with other settings ({', '.join(changed)}); it cannot start this run"
        )
    log = (
        [r for r in read_jsonl(src / "metrics.jsonl") if r["event"].startswith("vision_")]
        if (src / "metrics.jsonl").exists()
        else []
    )
    rewrite_jsonl(out / "metrics.jsonl", log)
    with atomic_path(out / "vision_stage.pt") as tmp:
        shutil.copyfile(src / "vision_stage.pt", tmp)
    return True


def pretrain(
    config: PretrainConfig | str = "teach",
    seed: int = 0,
    out_dir: str | os.PathLike | None = None,
    model=None,
    processor=None,
    progress: bool = True,
    stop_at: int | None = None,
    extra_items=None,
    stage1: str | os.PathLike | None = None,
) -> Path:
    """Pretrain on the mini-internet; returns the run folder (resumes if it holds a checkpoint).

    ``stage1``: a finished stage-1 run folder (``vision_stage.pt``, ``config.json``, ``metrics.jsonl``,
    as ``tower_search.stage1_model`` leaves it, e.g. from ``experiments/stage1_gate.py``) made with
    this very config and seed but for its name: a run that has not started yet begins from it
    instead of repeating stage 1 (``use_stage1``).

    ``stop_at`` ends this call after that many steps in total (checkpointed), to continue later:
    a run done in pieces is identical to one done at once. ``extra_items`` (question-answer items with
    ``image`` and ``scene_seed``, e.g. ``world.continuation_items``) join the corpus; pass the same ones
    when resuming. With ``model`` (e.g. a loaded base) the run continues that model's training. When
    all ``steps + tune_steps`` are done the model and processor are saved to ``<run>/final``
    (loadable with ``loader.load``).
    """
    import torch
    from tqdm.auto import tqdm

    from ..models.micro import save_micro
    from ..models.world import render_scenes

    cfg = pretrain_config(config)
    out = Path(out_dir).expanduser() if out_dir else run_dir(cfg, seed)
    out.mkdir(parents=True, exist_ok=True)
    check_settings(
        out, {**asdict(cfg), "seed": seed}, name="config.json", what="a pretraining run", extendable=("tune_steps",)
    )
    if stage1 is not None:
        use_stage1(stage1, cfg, seed, out)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(seed)
    if model is None:
        model, processor = initial_model(cfg, seed)
    image_size = model.config.vision_config.image_size
    ckpt, vision_ckpt, metrics = out / "checkpoint.pt", out / "vision_stage.pt", out / "metrics.jsonl"
    run_stage1 = bool(cfg.vision_steps) and not ckpt.exists() and not vision_ckpt.exists()
    scenes = render_scenes(
        range(cfg.n_scenes), image_size, progress, labels=run_stage1 and not cfg.vision_scenes, rendering=cfg.rendering
    )
    data = QADataset(pretraining_items(cfg, scenes, image_size) + list(extra_items or ()), processor)
    bench = eval_subset(cfg.eval_items)
    pools = phase_pools(cfg, data)
    opt, sched, vision = optimiser(model, cfg)
    rng = np.random.default_rng(seed)

    # resume from the last checkpoint, or start: stage 1 (once), then the language stage from step 0
    step = 0
    if ckpt.exists():
        step = restore_checkpoint(ckpt, model, opt, sched, rng, metrics)
    else:
        keep_stage1 = bool(cfg.vision_steps) and not run_stage1  # stage 1 finished before an interruption
        # a run that never checkpointed starts over (from stage 1's result if that finished, or from
        # stage 1's own checkpoint, which trims its log itself)
        keep_vision_log = keep_stage1 or (out / VISION_CHECKPOINT).exists()
        if metrics.exists():
            rewrite_jsonl(
                metrics, [r for r in read_jsonl(metrics) if keep_vision_log and r["event"].startswith("vision_")]
            )
        if cfg.vision_steps:
            if keep_stage1:
                model.load_state_dict(torch.load(vision_ckpt, weights_only=False)["model"])
            else:
                vision_stage(cfg, model, scenes, seed, out, progress)
            torch.manual_seed(seed)
        del scenes

    # the language stage (the tower frozen for cfg.freeze_vision_steps), then cfg.tune_steps more
    model.train()
    total = cfg.steps + cfg.tune_steps
    bar = tqdm(total=total, initial=step, desc=f"pretrain {cfg.name}", unit="step", disable=not progress)
    tokens, t0, losses = 0, time.perf_counter(), []
    if step == 0:
        _log(metrics, minibench_record(model, processor, bench, step))
    end = total if stop_at is None else min(total, stop_at)
    while step < end:
        frozen = step < min(cfg.freeze_vision_steps, cfg.steps)
        for p in vision:
            p.requires_grad_(not frozen)
        batch = data.batch(batch_indices(pools, step, len(data), cfg.batch_size, rng))
        loss = model(**batch).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        step += 1
        tokens += int(batch["attention_mask"].sum())
        losses.append(float(loss.detach()))
        bar.update(1)
        if step % cfg.log_every == 0 or step == total:
            rec = {
                "event": "train",
                "step": step,
                "loss": float(np.mean(losses)),
                "lr": sched.get_last_lr()[0],
                "tokens_per_s": tokens / (time.perf_counter() - t0),
                "vision_frozen": frozen,
            }
            _log(metrics, rec)
            bar.set_postfix(loss=f"{rec['loss']:.3f}", tok_s=f"{rec['tokens_per_s']:.0f}")
            tokens, t0, losses = 0, time.perf_counter(), []
        if step % cfg.eval_every == 0 or step in (cfg.steps, total):
            rec = minibench_record(model, processor, bench, step)
            _log(metrics, rec)
            bar.set_postfix(acc=f"{rec['accuracy']:.3f}")
        if step % cfg.checkpoint_every == 0 or step == end:
            save_checkpoint(ckpt, model, opt, sched, step, rng)
    bar.close()
    if step < total:
        return out
    model.eval()
    with atomic_dir(out / "final") as final:  # a kill mid-save leaves no half model for ship_base to copy
        save_micro(model, processor, final)
    print(f"done: {out} (plot with vlm2vla_lab.pretraining.pretrain.read_metrics('{out}'))")
    return out


def read_metrics(run: str | os.PathLike):
    """(train, eval) DataFrames from a run folder's metrics.jsonl (or from a metrics file itself)."""
    import pandas as pd

    path = Path(run)
    path = path if path.is_file() else path / "metrics.jsonl"
    df = pd.DataFrame(read_jsonl(path))
    return df[df.event == "train"].dropna(axis=1, how="all"), df[df.event == "eval"].dropna(axis=1, how="all")


def ship_base(run: str | os.PathLike, out: str | os.PathLike | None = None, report: bool = True) -> Path:
    """Copy a finished run's model to ``data_samples/micro_base`` (weights, tokenizer, processor,
    config, the run's config.json and metrics.jsonl, and its MiniBench report beside the baselines)."""
    import shutil

    from ..models.micro import REPO_ROOT

    run = Path(run)
    if not (run / "final" / "config.json").exists():
        raise FileNotFoundError(f"{run} has no final model yet; finish the run first (pretrain resumes it)")
    out = Path(out) if out else REPO_ROOT / "data_samples" / "micro_base"
    with atomic_dir(out) as tmp:
        shutil.copytree(run / "final", tmp, dirs_exist_ok=True)
        for f in ("config.json", "metrics.jsonl"):
            shutil.copy(run / f, tmp / ("pretrain_" + f))
    if report:
        from .minibench import minibench_report

        saved = os.environ.get("VLM2VLA_MICRO")
        os.environ["VLM2VLA_MICRO"] = str(out)
        try:
            minibench_report("micro", progress=False).to_csv(out / "minibench_report.csv")
        finally:
            os.environ.pop("VLM2VLA_MICRO") if saved is None else os.environ.__setitem__("VLM2VLA_MICRO", saved)
    return out
