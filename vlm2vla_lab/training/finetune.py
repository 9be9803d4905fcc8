"""Fine-tuning a VLM into a VLA on D_lan (Sec. 3.2, App. E): LoRA or full, actions as language or tokens.

``finetune(base, data, method, representation, preset, seed)`` reads as the loop of notebook 03:
the SFT rows of Eq. (1) from D_lan (``trainer.sft_rows``), LoRA's config (``trainer.lora_config``),
TRL's ``SFTTrainer``, ``train(resume_from_checkpoint=...)``, the validation loss and held-out action
quality (``validation``), the weights saved. What a run folder holds, how a run resumes and how a
finished one loads is ``runs``.

Presets (``PRESETS``): ``paper`` is App. E verbatim (r=16, alpha=32, q/k/v/o/up/down/gate of the
language model only, AdamW 5e-5, linear decay, 1 epoch, effective batch 8, max length 1024; bf16 on
a GPU). ``teach`` and ``quick`` fit a tiny model on a CPU: the learning rate comes from the same
small sweep for every variant (``sweep_lr``), because a tiny model at the paper's 5e-5 barely moves
in a few hundred steps, and an unfair comparison (LoRA and full at the same rate) is easy to make.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

from ..core.actions import TokenActionCodec, check_representation
from ..core.errors import SettingsMismatch, UnknownName, UserInputError
from ..core.storage import append_jsonl, atomic_write_text
from .config import METHODS, PRESETS, REPRESENTATIONS, TrainConfig, train_config
from .runs import (
    adapter_bytes,
    check_run_folder,
    checkpoints,
    load_checkpoint,
    load_run,
    logged_train_loss,
    main_process,
    merge_and_export,
    read_run_metrics,
    resume_point,
    run_codec,
    run_config,
    run_dir,
    run_identity,
    run_record,
    run_recorder,
    save_run,
)
from .trainer import (
    default_codec,
    gradient_accumulation,
    label_mask_table,
    lora_config,
    lora_target_regex,
    new_token_ids,
    run_schedule,
    sft_collator,
    sft_config,
    sft_dataset,
    sft_rows,
    sft_trainer,
    split_dlan,
)
from .validation import action_quality

#: The training stage's entry: ``finetune`` and the sweep and launch around it, here; the parts a
#: notebook shows one by one (``trainer``) and what a run folder holds and loads (``runs``), re-exported.
__all__ = [
    "finetune",
    "sweep_lr",
    "launch_command",
    "adapter_bytes",
    "checkpoints",
    "default_codec",
    "gradient_accumulation",
    "label_mask_table",
    "load_checkpoint",
    "load_run",
    "lora_config",
    "lora_target_regex",
    "main_process",
    "merge_and_export",
    "new_token_ids",
    "read_run_metrics",
    "run_config",
    "run_dir",
    "sft_collator",
    "sft_dataset",
    "split_dlan",
]


def finetune(
    base="micro",
    data=None,
    method: str = "lora",
    representation: str = "language",
    preset: str | TrainConfig = "teach",
    seed: int = 0,
    out_dir: str | os.PathLike | None = None,
    lr: float | None = None,
    codec: TokenActionCodec | None = None,
    progress: bool = True,
    eval_every: int | None = None,
    stop_at: int | None = None,
) -> Path:
    """Fine-tune ``base`` on D_lan ``data`` and return the run folder (``runs``). A folder with a
    checkpoint resumes from it; one with a finished run returns at once.

    Args:
        base: a model name or folder for ``loader.load`` (``micro``, ``smollm2-135m``, a Gemma-3
            folder), or a loaded ``(model, processor)``.
        data: D_lan: ``AnnotatedTrajectory`` objects or a folder written by ``relabel``.
        method: 'lora' (PEFT, the language model's projections) or 'full' (every parameter).
        representation: 'language' (actions as text) or 'tokens' (digits -> ``codec``; default the
            paper's table for Gemma-3, else the base model's ten least likely tokens).
        preset: a ``PRESETS`` name or a ``TrainConfig``.
        lr: overrides the preset's learning rate (e.g. the one ``sweep_lr`` picked).
        eval_every: overrides ``TrainConfig.eval_every`` (steps between action evaluations).
        stop_at: end this call after that many optimiser steps (checkpointed), to continue later.

    Raises:
        UnknownName: an unknown method or representation.
        SettingsMismatch: ``out_dir`` holds a run with other settings or on other trajectories.
    """
    import torch

    from ..models.loader import load

    # the run: its settings and its folder
    if method not in METHODS:
        raise UnknownName(f"method must be one of {METHODS}, got {method!r}")
    check_representation(representation)
    if data is None:
        raise UserInputError("finetune needs D_lan data (AnnotatedTrajectory objects or a relabel folder)")
    cfg = train_config(preset)
    if eval_every is not None:
        cfg = replace(cfg, eval_every=eval_every)
    lr = lr if lr is not None else (cfg.lr if cfg.lr is not None else cfg.default_lr[method])
    out = Path(out_dir) if out_dir is not None else run_dir(base, method, representation, cfg, seed)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    identity = run_identity(cfg, base, method, representation, lr, seed)
    old = check_run_folder(out, identity)
    if old is not None and (out / "DONE").exists():
        return out
    writer = main_process()  # under accelerate every process trains; one writes the run's files

    # the rows: Eq. (1) and App. A.2's augmentations, of whole trajectories kept apart for validation
    model, processor = load(base) if isinstance(base, (str, os.PathLike)) else base
    train_dlan, val_dlan = split_dlan(data, cfg.val_fraction, seed)
    codec = run_codec(representation, codec, out, model, processor, writer)
    train_rows, val_rows = sft_rows(cfg, train_dlan, val_dlan, representation, codec, seed)
    record = run_record(identity, train_rows, val_rows, train_dlan, val_dlan)
    if old is not None and old.get("train_trajectories", record["train_trajectories"]) != record["train_trajectories"]:
        raise SettingsMismatch(f"{out} holds a run on other D_lan trajectories; pass another out_dir or delete it")

    # the method: LoRA's adapter on the language model (App. E), or every parameter
    peft_config = None
    if method == "lora":
        if cfg.new_token_rows:
            record["new_token_ids"] = new_token_ids(processor, train_rows + val_rows)
        peft_config = lora_config(cfg, model, record.get("new_token_ids"))
    elif cfg.new_token_rows:
        raise UserInputError("new_token_rows applies to LoRA; full fine-tuning trains every embedding row already")
    if writer:
        atomic_write_text(out / "config.json", json.dumps(record, indent=1, default=list))

    # the schedule, and the last whole checkpoint to go on from
    accum, total = run_schedule(cfg, len(train_rows), int(os.environ.get("WORLD_SIZE", "1")))  # set by torchrun
    checkpoint = resume_point(out, total)
    eval_rows = [r for r in val_rows if r["kind"] in ("action", "reactive")][: cfg.eval_actions]

    def quality(m, step):  # held-out action chunks; generation is local to a process, so one records
        if writer:
            was = m.training
            m.eval()
            append_jsonl(
                out / "metrics.jsonl",
                {"event": "actions", "step": step, **action_quality(m, processor, eval_rows, codec)},
            )
            m.train(was)

    finished = checkpoint is not None and checkpoint[0] >= total  # killed after the last checkpoint
    if finished:  # its weights are the checkpoint's (Trainer.train from there would train one step more)
        model, peft_config = checkpoint_weights(model, checkpoint[1], method), None
    trainer = sft_trainer(
        cfg,
        model,
        processor,
        train_rows,
        sft_config(cfg, out / "trainer", lr, accum, total, seed, progress),
        peft_config,
        [run_recorder(out, total, stop_at, cfg.eval_every, quality)],
        progress,
    )

    # training (LoRA: Eq. 1 on the completion tokens), resumed from the checkpoint if there is one
    if finished:
        from transformers import TrainerState

        trainer.state = TrainerState.load_from_json(str(checkpoint[1] / "trainer_state.json"))
        train_metrics = {"train_loss": logged_train_loss(out), "epoch": trainer.state.epoch}
    else:
        train_metrics = trainer.train(resume_from_checkpoint=str(checkpoint[1]) if checkpoint else None).metrics
    step = trainer.state.global_step
    if writer:
        numbers = {k: v for k, v in train_metrics.items() if isinstance(v, (int, float))}
        append_jsonl(out / "metrics.jsonl", {"event": "train_output", "step": step, **numbers})
    if step < total:
        return out  # stopped early (stop_at): resume with the same call

    # the validation loss (every process evaluates; the loss is gathered), action quality, the weights
    grouped = trainer.args.train_sampling_strategy == "group_by_length"
    val_loss = trainer.evaluate(sft_dataset(val_rows, processor, grouped))["eval_loss"] if val_rows else float("nan")
    if writer:
        append_jsonl(out / "metrics.jsonl", {"event": "val", "step": step, "val_loss": val_loss})
        quality(trainer.model, step)
        save_run(out, trainer.model, processor, method, step, val_loss)
    return out


def checkpoint_weights(model, checkpoint: Path, method: str):
    """The model at a trainer checkpoint, for a run killed after its last one: LoRA, ``model`` with
    the checkpoint's adapter (PEFT's ``from_pretrained``, trainable); full, the checkpoint's model."""
    if method == "lora":
        from peft import PeftModel

        return PeftModel.from_pretrained(model, str(checkpoint), is_trainable=True)
    from ..models.loader import load

    return load(str(checkpoint))[0]


def sweep_lr(
    base,
    data,
    method: str,
    representation: str,
    preset: str | TrainConfig = "teach",
    seed: int = 0,
    lrs=None,
    out_root: str | os.PathLike = "runs/sweep",
    progress: bool = False,
):
    """The same small sweep for every variant: ``sweep_steps`` steps at each learning rate, scored by
    the validation loss. Returns ``(best_lr, DataFrame[lr, val_loss, train_loss])``; finished points are reused."""
    import pandas as pd

    cfg = train_config(preset)
    lrs = tuple(lrs or cfg.sweep_lrs[method])
    short = replace(
        cfg, max_steps=cfg.sweep_steps, save_steps=0, eval_every=0, eval_actions=0, name=f"{cfg.name}-sweep"
    )
    rows = []
    for lr in lrs:
        out = (
            Path(out_root)
            / f"{run_dir(base if isinstance(base, (str, os.PathLike)) else 'model', method, representation, short, seed).name}_lr{lr:g}"
        )
        done = out / "DONE"
        if not done.exists():
            finetune(base, data, method, representation, short, seed, out_dir=out, lr=lr, progress=progress)
        logs, _ = read_run_metrics(out)
        rows.append(
            {
                "lr": lr,
                "val_loss": json.loads(done.read_text())["val_loss"],
                "train_loss": float(logs["loss"].iloc[-1]) if len(logs) else float("nan"),
            }
        )
    table = pd.DataFrame(rows)
    return float(table.loc[table["val_loss"].idxmin(), "lr"]), table


def launch_command(
    dlan_dir: str | os.PathLike,
    base: str = "google/gemma-3-12b-it",
    method: str = "lora",
    representation: str = "language",
    preset: str = "paper",
    num_gpus: int = 8,
    out_dir: str | os.PathLike | None = None,
    config_file: str = "configs/accelerate_zero2.yaml",
) -> list[str]:
    """The multi-GPU command (accelerate + DeepSpeed ZeRO-2, ``configs/``) for ``finetune``, as argv.
    With the paper preset the effective batch stays 8: 1 per GPU, gradient accumulation 8 / num_gpus."""
    if method not in METHODS or representation not in REPRESENTATIONS or preset not in PRESETS:
        raise UnknownName(f"method in {METHODS}, representation in {REPRESENTATIONS}, preset in {tuple(PRESETS)}")
    cmd = [
        "accelerate",
        "launch",
        "--config_file",
        config_file,
        "--num_processes",
        str(num_gpus),
        "-m",
        "vlm2vla_lab.cli",
        "finetune",
        str(dlan_dir),
        "--base",
        base,
        "--method",
        method,
        "--representation",
        representation,
        "--preset",
        preset,
    ]
    return cmd + (["--out-dir", str(out_dir)] if out_dir is not None else [])
