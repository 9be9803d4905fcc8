"""The parts ``finetune`` is made of: D_lan's split and SFT rows, the method (LoRA's config, the new
token rows, the token codec), the schedule, TRL's ``SFTConfig`` and ``SFTTrainer``, the dataset and
collator. Each is a small function of the run's ``TrainConfig``, tested on its own."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core.actions import TokenActionCodec
from ..core.errors import UserInputError
from .config import LORA_TARGETS, TrainConfig, train_config

# --- data --------------------------------------------------------------------------------------


def _as_dlan(data):
    from ..data.relabel import load_dlan

    if isinstance(data, (str, os.PathLike)):
        return load_dlan(data)
    data = list(data)
    if not data:
        raise UserInputError("no D_lan trajectories to train on")
    if not hasattr(data[0], "steps"):
        raise TypeError(
            f"data must be D_lan (AnnotatedTrajectory objects or a folder written by relabel), got {type(data[0]).__name__}"
        )
    return data


def split_dlan(dlan, val_fraction: float = 0.1, seed: int = 0):
    """Train and validation trajectories (whole trajectories held out, chosen by ``seed``)."""
    dlan = _as_dlan(dlan)
    n_val = int(round(len(dlan) * val_fraction)) if len(dlan) > 1 else 0
    n_val = min(max(n_val, 1 if val_fraction > 0 and len(dlan) > 1 else 0), len(dlan) - 1)
    order = np.random.default_rng(seed).permutation(len(dlan))
    val = set(order[:n_val].tolist())
    return [t for i, t in enumerate(dlan) if i not in val], [t for i, t in enumerate(dlan) if i in val]


def repeat_kinds(rows: list[dict], repeats: dict) -> list[dict]:
    """``rows`` with each row of kind k repeated ``repeats[k]`` times (default 1), in place of one; the
    trainer shuffles them. A repeat of 0 drops the kind."""
    for kind, n in repeats.items():
        if not isinstance(n, int) or n < 0:
            raise UserInputError(f"kind_repeats[{kind!r}] must be a whole number >= 0, got {n!r}")
    return [r for r in rows for _ in range(repeats.get(r["kind"], 1))]


def sft_rows(cfg: TrainConfig, train_dlan, val_dlan, representation: str, codec, seed: int) -> tuple[list, list]:
    """The SFT rows (Eq. 1 and App. A.2's augmentations, ``cfg.kinds``) of the training trajectories,
    each kind repeated as ``cfg.kind_repeats`` says, and of the validation trajectories."""
    from ..data.sft import build_examples

    kw = dict(representation=representation, codec=codec, kinds=cfg.kinds, action_prompt=cfg.action_prompt, seed=seed)
    return repeat_kinds(build_examples(train_dlan, **kw), cfg.kind_repeats), build_examples(val_dlan, **kw)


# --- the method --------------------------------------------------------------------------------


def default_codec(model, processor) -> TokenActionCodec:
    """The paper's table for a Gemma-3 vocabulary, else the model's own ten least likely tokens."""
    from ..models.loader import tokenizer_of
    from ..models.logprobs import least_likely_tokens

    tok = tokenizer_of(processor)
    gemma = TokenActionCodec.gemma3()
    if len(tok) > max(gemma.token_ids) and tok.convert_ids_to_tokens(list(gemma.token_ids)) == list(gemma.tokens):
        return gemma
    return least_likely_tokens(model, tok)[1]


def lora_target_regex(model) -> str:
    """PEFT ``target_modules`` (a full-match regex): the projections of the language model only."""
    names = [n for n, _ in model.named_modules()]
    inner = "|".join(LORA_TARGETS)
    for part in ("language_model", "text_model"):  # Gemma-3, PaliGemma, Qwen2.5-VL / Idefics3 (SmolVLM)
        if any(f".{part}." in f".{n}." for n in names):
            return rf".*\b{part}\..*\.({inner})"
    if getattr(model.config, "vision_config", None) is not None:
        raise ValueError(
            f"cannot tell the language model apart in {type(model).__name__}; pass LoRA target_modules yourself"
        )
    return rf".*\.({inner})"  # a text-only language model


def new_token_ids(processor, rows, n_scenes: int = 2000) -> list[int]:
    """The token ids that the SFT ``rows`` use (prompt and completion text) and the micro base's
    pretraining never shows as inputs (``micro.pretraining_token_ids``): rows it never trained as
    inputs, and only ever pushed down as outputs. A web-scale VLM has trained every English token;
    our mini-internet is small, so the title-case step names, brackets and plan phrases of D_lan are
    new to the micro base, and LoRA alone (frozen embeddings) must steer hidden states onto random
    rows. Training just those rows (``TrainConfig.new_token_rows``) leaves every row MiniBench
    uses as the base had it."""
    from ..data.sft import completion_text, prompt_text
    from ..models.loader import tokenizer_of
    from ..models.micro import pretraining_token_ids

    tok = tokenizer_of(processor)
    seen = pretraining_token_ids(processor, n_scenes)
    used = {
        i
        for r in rows
        for text in (prompt_text(r), completion_text(r))
        for i in tok(text, add_special_tokens=False)["input_ids"]
    }
    return sorted(used - seen - set(tok.all_special_ids))


def lora_config(cfg: TrainConfig, model, trainable_token_indices: list[int] | None = None):
    """PEFT's ``LoraConfig`` of App. E: rank ``cfg.lora_r``, alpha ``cfg.lora_alpha``, on the language
    model's projections only (``lora_target_regex``); ``trainable_token_indices`` also trains those
    embedding rows (``TrainConfig.new_token_rows``)."""
    from peft import LoraConfig

    extra = {"trainable_token_indices": trainable_token_indices} if trainable_token_indices is not None else {}
    return LoraConfig(
        r=cfg.lora_r,
        lora_alpha=cfg.lora_alpha,
        lora_dropout=cfg.lora_dropout,
        target_modules=lora_target_regex(model),
        task_type="CAUSAL_LM",
        bias="none",
        **extra,
    )


# --- the schedule and the trainer ------------------------------------------------------------------


def gradient_accumulation(cfg: TrainConfig, world: int = 1) -> int:
    """Accumulation steps that keep the effective batch (App. E: 8) over ``world`` processes."""
    if not cfg.effective_batch:
        return cfg.grad_accum
    if cfg.effective_batch % (cfg.batch_size * world):
        raise ValueError(
            f"effective batch {cfg.effective_batch} is not a multiple of {cfg.batch_size} per device x {world} devices"
        )
    return cfg.effective_batch // (cfg.batch_size * world)


def sft_config(cfg: TrainConfig, trainer_dir: Path, lr: float, accum: int, total: int, seed: int, progress: bool):
    """TRL's ``SFTConfig`` of a run: loss on the completion only, bf16 on a GPU, checkpoints every
    ``cfg.save_steps`` (or at the end), no evaluation during training (``metrics.jsonl`` has it)."""
    import torch
    from trl import SFTConfig

    cuda = torch.cuda.is_available()
    return SFTConfig(
        output_dir=str(trainer_dir),
        per_device_train_batch_size=cfg.batch_size,
        per_device_eval_batch_size=cfg.batch_size,
        gradient_accumulation_steps=accum,
        learning_rate=lr,
        lr_scheduler_type=cfg.scheduler,
        warmup_steps=cfg.warmup_steps,
        weight_decay=cfg.weight_decay,
        num_train_epochs=cfg.epochs,
        max_steps=total,
        max_length=cfg.max_length,
        logging_steps=cfg.logging_steps,
        save_strategy="steps",
        save_steps=cfg.save_steps or total,
        save_total_limit=None,
        seed=seed,
        data_seed=seed,
        report_to=[],
        use_cpu=not cuda,
        bf16=cuda,
        dataloader_num_workers=0,
        disable_tqdm=not progress,
        completion_only_loss=True,
        activation_checkpointing=cfg.gradient_checkpointing,
        eval_strategy="no",
        save_only_model=False,
        train_sampling_strategy="group_by_length" if cfg.group_by_length else "random",
    )


def run_schedule(cfg: TrainConfig, n_rows: int, world: int = 1) -> tuple[int, int]:
    """``(gradient accumulation steps, optimiser steps)`` of a run on ``n_rows`` rows over ``world``
    processes: ``cfg.max_steps``, or ``cfg.epochs`` epochs of effective batches."""
    accum = gradient_accumulation(cfg, world)
    steps_per_epoch = max(1, int(np.ceil(n_rows / (cfg.batch_size * accum * world))))
    return accum, cfg.max_steps if cfg.max_steps > 0 else int(np.ceil(cfg.epochs * steps_per_epoch))


def _trainer_class(model_loss: bool = True, length_column: str | None = None):
    """TRL's ``SFTTrainer`` (its data preparation, vision collator, completion-only labels, PEFT),
    with, if ``model_loss``, the model's own cross-entropy as the loss (``transformers.Trainer.
    compute_loss``), normalised by the same number of completion tokens, instead of TRL's chunked LM
    head and its extra metrics; and with ``length_column`` kept for the length-grouped sampler
    (TRL keeps only a vision dataset's message and image columns)."""
    from transformers import Trainer
    from trl import SFTTrainer

    class VLM2VLASFTTrainer(SFTTrainer):
        if model_loss:

            def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
                inputs["use_cache"] = False
                return Trainer.compute_loss(
                    self, model, inputs, return_outputs=return_outputs, num_items_in_batch=num_items_in_batch
                )

        def _set_signature_columns_if_needed(self):
            super()._set_signature_columns_if_needed()
            if length_column and length_column not in self._signature_columns:
                self._signature_columns = [*self._signature_columns, length_column]

    return VLM2VLASFTTrainer


def sft_trainer(cfg: TrainConfig, model, processor, rows, args, peft_config=None, callbacks=(), progress: bool = True):
    """TRL's ``SFTTrainer`` (``_trainer_class``) on the SFT ``rows`` with the ``SFTConfig`` ``args``
    (``sft_config``), PEFT's ``peft_config`` (None: train ``model`` as it is) and ``callbacks``; quiet
    (no printed log dicts: ``metrics.jsonl`` has them) unless ``progress``."""
    from transformers.trainer_callback import PrinterCallback

    trainer_cls = _trainer_class(
        model_loss=not cfg.fused_loss, length_column=args.length_column_name if cfg.group_by_length else None
    )
    trainer = trainer_cls(
        model=model,
        args=args,
        train_dataset=sft_dataset(rows, processor, cfg.group_by_length),
        processing_class=processor,
        peft_config=peft_config,
        callbacks=list(callbacks),
    )
    if not progress:
        trainer.remove_callback(PrinterCallback)
    return trainer


def row_lengths(rows, processor) -> list[int]:
    """Each SFT row's text length in tokens (prompt and completion, images not counted: every row
    of one D_lan has the same image tokens), for length-grouped batches."""
    from ..data.sft import completion_text, prompt_text

    tok = getattr(processor, "tokenizer", processor)
    return [len(tok(prompt_text(r) + completion_text(r), add_special_tokens=False)["input_ids"]) for r in rows]


def sft_dataset(rows, processor, grouped: bool = False):
    """The trainer's dataset of SFT rows; with ``grouped``, a ``length`` column for the length-grouped
    samplers (transformers groups the evaluation batches by length too)."""
    from ..data.sft import examples_to_dataset

    data = examples_to_dataset(rows)
    return data.add_column("length", row_lengths(rows, processor)) if grouped else data


def sft_collator(processor, cfg: TrainConfig | str = "teach"):
    """The collator ``SFTTrainer`` batches these rows with: TRL's vision collator, which tokenises the
    prompt and the completion with the chat template, processes the images, and sets the label of
    every prompt and padding token to -100, so that the loss (Eq. 1) is on the completion only."""
    from trl.trainer.sft_trainer import DataCollatorForVisionLanguageModeling

    return DataCollatorForVisionLanguageModeling(
        processor, max_length=train_config(cfg).max_length, completion_only_loss=True
    )


def label_mask_table(batch, tokenizer, row: int = 0):
    """One row per token of a collated batch's ``row``: its id, its text, and whether the loss is on it
    (``trained``: its label is not -100). Padding is left out."""
    import pandas as pd

    ids = batch["input_ids"][row]
    keep = batch["attention_mask"][row].bool()
    labels = batch["labels"][row]
    return pd.DataFrame(
        {
            "token_id": ids[keep].tolist(),
            "token": [tokenizer.decode([i]) for i in ids[keep].tolist()],
            "trained": (labels[keep] != -100).tolist(),
        }
    )
