"""Fine-tuning settings (paper App. E): ``TrainConfig`` and its presets.

``paper`` is App. E verbatim (LoRA r=16, alpha=32 on the language model's q/k/v/o/up/down/gate
projections only, AdamW 5e-5, linear decay, 1 epoch, effective batch 8, max length 1024; bf16 on a
GPU). ``teach`` and ``quick`` fit a tiny model on a CPU: the learning rate comes from the same small
sweep for every variant (``finetune.sweep_lr``), because a tiny model at the paper's 5e-5 barely
moves in a few hundred steps, and LoRA and full fine-tuning at one shared rate is an unfair comparison.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..core.actions import REPRESENTATIONS  # noqa: F401  (the training configs' representations)
from ..core.errors import lookup

#: App. E: LoRA on the language model's attention and MLP projections only (SigLIP has q/k/v too).
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "up_proj", "down_proj", "gate_proj")


METHODS = ("lora", "full")


@dataclass
class TrainConfig:
    """Hyper-parameters of one fine-tuning run. Presets: ``PRESETS['quick' | 'teach' | 'paper']``."""

    name: str = "teach"
    lr: float | None = None  # None: ``default_lr[method]``
    default_lr: dict = field(default_factory=lambda: {"lora": 5e-5, "full": 5e-5})
    epochs: float = 1.0
    max_steps: int = -1  # > 0 overrides epochs
    batch_size: int = 8  # per device
    grad_accum: int = 1
    effective_batch: int | None = None  # if set, grad_accum = effective_batch / (batch_size x devices)
    max_length: int = 1024
    lora_r: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.0
    scheduler: str = "linear"
    warmup_steps: int = 0
    weight_decay: float = 0.0
    kinds: tuple = ("subtask", "motion", "action", "completion", "direction")
    # rows of these kinds appear this many times per epoch (e.g. {"action": 3}): the policy's own
    # stages can get more steps than App. A.2's augmentations (completion, direction) without more epochs
    kind_repeats: dict = field(default_factory=dict)
    action_prompt: str = "inference"
    val_fraction: float = 0.1  # trajectories held out for the validation loss and action quality
    eval_actions: int = 32  # held-out action rows generated at each action evaluation
    eval_every: int = 0  # steps between action evaluations (0: at the end only)
    save_steps: int = 0  # checkpoint every N steps (0: at the end only)
    logging_steps: int = 10
    # TRL's fused, chunked LM-head loss (with entropy and token-accuracy metrics): saves memory for a
    # 262k vocabulary on a GPU; on this CPU with a small vocabulary the model's own loss was 1.2x faster
    fused_loss: bool = False
    gradient_checkpointing: bool = False  # TRL's default is on: it recomputes the forward in backward (memory for time)
    sweep_lrs: dict = field(default_factory=lambda: {"lora": (3e-4, 1e-3, 3e-3), "full": (1e-4, 3e-4, 1e-3)})
    sweep_steps: int = 60
    threads: int | None = None
    # LoRA only: also train the embedding rows (tied to the LM head) of the tokens that the robot rows
    # use and the base never saw in pretraining (PEFT's trainable_token_indices; ``new_token_ids``)
    new_token_rows: bool = False
    # batches of rows of similar length (transformers' LengthGroupedSampler: megabatches of 50
    # batches, shuffled, each sorted by length). D_lan's rows run from a short subtask answer to a
    # chunk of hundreds of tokens, so a shuffled batch is more than half padding; grouping skips most
    # of it (the rows and their number of steps are the same, their order is not): an epoch 2.8x
    # sooner here (benchmarks/bench_train.py). Off by default: each batch then holds mostly one kind
    # of row, and in notebook 03's teach runs the 40-step sweeps picked other rates and full
    # fine-tuning ended at validation loss 1.81 instead of 0.68 (LoRA + language 2.51 instead of 2.31)
    group_by_length: bool = False


PRESETS = {
    "paper": TrainConfig(
        name="paper",
        default_lr={"lora": 5e-5, "full": 5e-5},
        epochs=1.0,
        batch_size=1,
        effective_batch=8,
        max_length=1024,
        eval_actions=256,
        save_steps=500,
        logging_steps=10,
        fused_loss=True,
        gradient_checkpointing=True,
        sweep_lrs={"lora": (5e-5,), "full": (5e-5,)},
    ),
    "teach": TrainConfig(
        name="teach",
        default_lr={"lora": 1e-3, "full": 3e-4},
        epochs=1.0,
        batch_size=8,
        max_length=512,
        eval_actions=48,
        save_steps=50,
        logging_steps=10,
        sweep_steps=40,
        sweep_lrs={"lora": (1e-3, 3e-3), "full": (3e-4, 1e-3)},
    ),
    "quick": TrainConfig(
        name="quick",
        default_lr={"lora": 1e-3, "full": 3e-4},
        max_steps=6,
        batch_size=2,
        max_length=384,
        eval_actions=2,
        save_steps=3,
        logging_steps=1,
        sweep_lrs={"lora": (1e-3, 3e-3), "full": (3e-4, 1e-3)},
        sweep_steps=2,
    ),
}


def train_config(preset: str | TrainConfig) -> TrainConfig:
    """The ``TrainConfig`` of a preset name (``UnknownName`` listing them otherwise), or ``preset`` itself."""
    return preset if isinstance(preset, TrainConfig) else lookup(PRESETS, preset, "preset")
