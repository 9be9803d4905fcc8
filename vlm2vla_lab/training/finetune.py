"""Fine-tuning a VLM into a VLA on D_lan (Sec. 3.2, App. E): LoRA or full, actions as language or tokens.

``finetune(base, data, method, representation, preset, seed)`` builds the SFT rows of Eq. (1) from
D_lan (``sft.build_examples``), trains with TRL's ``SFTTrainer`` (PEFT's LoRA for ``method='lora'``)
and writes a run folder:

- ``config.json`` (everything that defines the run), ``codec.json`` (for ``representation='tokens'``);
- ``metrics.jsonl``: one JSON line per trainer log (loss, learning rate, epoch, step) and per
  action-quality evaluation (``event: 'actions'``: format-valid rate and displacement error of the
  generated chunks on held-out trajectories);
- ``adapter/`` (LoRA, standard PEFT format: ``PeftModel.from_pretrained(base, run/'adapter')``) or
  ``model/`` (full fine-tuning), each with the processor;
- ``trainer/checkpoint-*``: the trainer's checkpoints; an interrupted run resumes from the last one.

Presets (``PRESETS``): ``paper`` is App. E verbatim (r=16, alpha=32, q/k/v/o/up/down/gate of the
language model only, AdamW 5e-5, linear decay, 1 epoch, effective batch 8, max length 1024; bf16 on
a GPU). ``teach`` and ``quick`` fit a tiny model on a CPU: the learning rate comes from the same
small sweep for every variant (``sweep_lr``), because a tiny model at the paper's 5e-5 barely moves
in a few hundred steps, and an unfair comparison (LoRA and full at the same rate) is easy to make.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..core.actions import ActionParseError, TokenActionCodec, check_representation, chunk_displacement, parse_actions
from ..core.errors import SettingsMismatch, UnknownName, UserInputError
from ..core.storage import append_jsonl, atomic_dir, atomic_write_text, read_jsonl, rewrite_jsonl
from .config import LORA_TARGETS, METHODS, PRESETS, REPRESENTATIONS, TrainConfig, train_config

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
    """The token ids that the SFT ``rows`` use (prompt and completion text) and the mini-internet
    never does (``world.mini_internet_text``): for the micro base, rows its pretraining never trained
    as inputs, and only ever pushed down as outputs. A web-scale VLM has trained every English token;
    our mini-internet is small, so the title-case step names, brackets and plan phrases of D_lan are
    new to the micro base, and LoRA alone (frozen embeddings) must steer hidden states onto random
    rows. Training just those rows (``TrainConfig.new_token_rows``) leaves every row MiniBench
    uses as the base had it."""
    from ..data.sft import completion_text, prompt_text
    from ..models.loader import tokenizer_of
    from ..models.world import mini_internet_text

    tok = tokenizer_of(processor)
    seen = {i for text in mini_internet_text(n_scenes) for i in tok(text, add_special_tokens=False)["input_ids"]}
    used = {
        i
        for r in rows
        for text in (prompt_text(r), completion_text(r))
        for i in tok(text, add_special_tokens=False)["input_ids"]
    }
    return sorted(used - seen - set(tok.all_special_ids))


# --- action quality ------------------------------------------------------------------------------


def score_chunks(outputs, targets, codec: TokenActionCodec | None = None) -> dict:
    """Generated action texts against the demonstrations' chunk texts (both decoded with ``codec``
    for the token representation): ``valid`` (fraction that parse as a chunk), ``mae`` (mean absolute
    error of the chunk's total [dx, dy, dz] displacement in metres, over the valid ones), ``gripper``
    (fraction of valid chunks whose final gripper value is right), ``n``."""
    errors, grip, valid = [], [], 0
    for out, target_text in zip(outputs, targets, strict=True):
        if codec is not None:
            out, target_text = codec.decode(out), codec.decode(target_text)
        target = parse_actions(target_text)
        try:
            pred = parse_actions(out)
        except ActionParseError:
            continue
        valid += 1
        errors.append(float(np.abs(np.subtract(chunk_displacement(pred), chunk_displacement(target))).mean()))
        grip.append(float(round(pred[-1][3]) == round(target[-1][3])))
    n = len(targets)
    return {
        "valid": valid / n if n else float("nan"),
        "mae": float(np.mean(errors)) if errors else float("nan"),
        "gripper": float(np.mean(grip)) if grip else float("nan"),
        "n": n,
    }


def action_quality(
    model, processor, rows, codec: TokenActionCodec | None = None, max_new_tokens: int = 320, batch_size: int = 8
) -> dict:
    """Generate (greedy) the action chunk of each held-out ``action`` row and ``score_chunks`` it."""
    from ..data.sft import completion_text, prompt_text
    from ..models.loader import generate

    rows = [r for r in rows if r["kind"] in ("action", "reactive")]
    texts = [prompt_text(r) for r in rows]
    images = [r["images"] for r in rows]
    outs = []
    for s in range(0, len(rows), batch_size):
        outs += generate(
            model, processor, texts[s : s + batch_size], images[s : s + batch_size], max_new_tokens=max_new_tokens
        )
    return score_chunks(outs, [completion_text(r) for r in rows], codec)


# --- training ----------------------------------------------------------------------------------

#: Written into a trainer checkpoint folder once the trainer has saved all of it (``on_save``); a
#: folder without it was cut short by a kill and is removed before resuming.
CHECKPOINT_COMPLETE = "COMPLETE"


def complete_checkpoint(run_trainer_dir: Path) -> tuple[int, Path] | None:
    """The last whole trainer checkpoint of a run, ``(step, folder)``; removes the ones a kill cut short."""
    import shutil

    best = None
    first_process = int(os.environ.get("RANK", "0")) == 0  # under accelerate / torchrun, one process tidies
    for p in sorted(Path(run_trainer_dir).glob("checkpoint-*")):
        step = p.name.split("-", 1)[1]
        if not p.is_dir() or not step.isdigit():
            continue
        if not (p / CHECKPOINT_COMPLETE).exists():
            if first_process:
                shutil.rmtree(p, ignore_errors=True)
            continue
        if best is None or int(step) > best[0]:
            best = (int(step), p)
    return best


def _resumed_metrics(metrics: Path, step: int, total: int) -> None:
    """Keep what a run had logged up to its checkpoint at ``step``: the per-step logs and the
    in-training action evaluations. Everything after it (logged again when training resumes) and
    the end-of-run records are dropped, so no row appears twice."""
    keep = []
    for r in read_jsonl(metrics):
        if r.get("event") == "log" and r.get("step", 0) <= step and "loss" in r:  # the per-step training logs
            keep.append(r)
        elif r.get("event") == "actions" and r.get("step", 0) <= step and r.get("step", 0) < total:
            keep.append(r)
    rewrite_jsonl(metrics, keep)


def repeat_kinds(rows: list[dict], repeats: dict) -> list[dict]:
    """``rows`` with each row of kind k repeated ``repeats[k]`` times (default 1), in place of one; the
    trainer shuffles them. A repeat of 0 drops the kind."""
    for kind, n in repeats.items():
        if not isinstance(n, int) or n < 0:
            raise UserInputError(f"kind_repeats[{kind!r}] must be a whole number >= 0, got {n!r}")
    return [r for r in rows for _ in range(repeats.get(r["kind"], 1))]


def main_process() -> bool:
    """True in the one process that writes a run's files: always on one device; rank 0 under
    ``accelerate launch`` or torchrun (every process trains; only this one records and saves)."""
    return int(os.environ.get("RANK", "0")) == 0


def run_dir(
    base: str, method: str, representation: str, cfg: TrainConfig, seed: int, root: str | os.PathLike = "runs/finetune"
) -> Path:
    tag = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(str(base)).name)
    return Path(root) / f"{tag}_{method}_{representation}_{cfg.name}_s{seed}"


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


@dataclass
class TrainingJob:
    """A fine-tuning run set up by ``build_trainer``, for ``finetune`` to run.

    Attributes:
        out: the run folder.
        done: True when the folder holds a finished run (then nothing else is set).
        trainer: TRL's ``SFTTrainer`` on the training rows.
        processor, codec: the base's processor; the token codec (None for actions as language).
        total: the run's optimiser steps.
        checkpoint: ``(step, folder)`` of the last complete checkpoint, to resume from (or None).
        val_rows: the validation trajectories' SFT rows.
        quality: ``quality(step)`` scores held-out action chunks and appends them to ``metrics``.
        metrics: the run's ``metrics.jsonl``.
        method: 'lora' or 'full'.
    """

    out: Path
    done: bool = False
    trainer: object = None
    processor: object = None
    codec: TokenActionCodec | None = None
    total: int = 0
    checkpoint: tuple[int, Path] | None = None
    val_rows: list = field(default_factory=list)
    quality: object = None
    metrics: Path | None = None
    method: str = "lora"


def run_identity(cfg: TrainConfig, base, method: str, representation: str, lr: float, seed: int) -> dict:
    """What defines a run: every setting, the base's name, the method, representation, rate and seed."""
    base_name = str(base) if isinstance(base, (str, os.PathLike)) else getattr(base[0].config, "_name_or_path", "model")
    return {
        **asdict(cfg),
        "base": base_name,
        "method": method,
        "representation": representation,
        "lr": lr,
        "seed": seed,
    }


def check_run_folder(out: Path, identity: dict) -> dict | None:
    """The ``config.json`` a run folder already holds (None for a new folder).

    Raises:
        SettingsMismatch: the folder holds a run with other settings.
    """
    old = json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else None
    if old is not None:
        changed = sorted(
            k for k in identity if k in old and json.loads(json.dumps(identity[k], default=list)) != old[k]
        )
        if changed:
            raise SettingsMismatch(
                f"{out} holds a run with other settings ({', '.join(changed)}); pass another out_dir or delete it"
            )
    return old


def run_codec(representation: str, codec, out: Path, model, processor, writer: bool) -> TokenActionCodec | None:
    """The token codec of a run on token actions: the one given, the one the folder saved, or the base's
    default (``default_codec``), saved to ``codec.json``; None for actions as language."""
    if representation != "tokens":
        return None
    saved = out / "codec.json"
    codec = codec or (
        TokenActionCodec.from_json(saved.read_text()) if saved.exists() else default_codec(model, processor)
    )
    if writer:
        atomic_write_text(saved, codec.to_json())
    return codec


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


def run_rows(cfg: TrainConfig, train_dlan, val_dlan, representation: str, codec, seed: int) -> tuple[list, list]:
    """The SFT rows (Eq. 1 and App. A.2's augmentations, ``cfg.kinds``) of the training trajectories,
    each kind repeated as ``cfg.kind_repeats`` says, and of the validation trajectories."""
    from ..data.sft import build_examples

    kw = dict(representation=representation, codec=codec, kinds=cfg.kinds, action_prompt=cfg.action_prompt, seed=seed)
    return repeat_kinds(build_examples(train_dlan, **kw), cfg.kind_repeats), build_examples(val_dlan, **kw)


def run_record(identity: dict, train_rows, val_rows, train_dlan, val_dlan) -> dict:
    """A run's ``config.json``: its identity, how many rows it trains and validates on, the number of
    processes, and which trajectories went to training and to validation."""
    return {
        **identity,
        "n_train_rows": len(train_rows),
        "n_val_rows": len(val_rows),
        "processes": int(os.environ.get("WORLD_SIZE", "1")),
        "train_trajectories": [t.trajectory_id for t in train_dlan],
        "val_trajectories": [t.trajectory_id for t in val_dlan],
    }


def run_schedule(cfg: TrainConfig, n_rows: int, world: int = 1) -> tuple[int, int]:
    """``(gradient accumulation steps, optimiser steps)`` of a run on ``n_rows`` rows over ``world``
    processes: ``cfg.max_steps``, or ``cfg.epochs`` epochs of effective batches."""
    accum = gradient_accumulation(cfg, world)
    steps_per_epoch = max(1, int(np.ceil(n_rows / (cfg.batch_size * accum * world))))
    return accum, cfg.max_steps if cfg.max_steps > 0 else int(np.ceil(cfg.epochs * steps_per_epoch))


def run_recorder(metrics: Path, trainer_dir: Path, total: int, stop_at: int | None, quality_every: int, quality):
    """The trainer callback of a run: each log line to ``metrics``, a ``COMPLETE`` mark in every
    checkpoint once it is whole, action quality every ``quality_every`` steps, and a stop (with a
    checkpoint) at ``stop_at``."""
    from transformers import TrainerCallback

    class Record(TrainerCallback):
        def on_log(self, a, state, control, logs=None, **k):
            if logs and "train_runtime" not in logs and state.is_world_process_zero:  # the summary: train_output
                record = {k2: v for k2, v in logs.items() if isinstance(v, (int, float))}
                append_jsonl(metrics, {"event": "log", "step": state.global_step, **record})

        def on_save(self, a, state, control, **k):  # the trainer has written the whole checkpoint
            folder = trainer_dir / f"checkpoint-{state.global_step}"
            if folder.is_dir() and state.is_world_process_zero:
                atomic_write_text(folder / CHECKPOINT_COMPLETE, json.dumps({"step": state.global_step}))

        def on_step_end(self, a, state, control, **k):
            if stop_at is not None and state.global_step >= stop_at:
                control.should_save = True
                control.should_training_stop = True
            if quality_every and state.global_step % quality_every == 0 and state.global_step < total:
                quality(state.global_step)

    return Record()


def build_trainer(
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
) -> TrainingJob:
    """Set up a fine-tuning run (``finetune`` runs it): the run folder, the rows, TRL's ``SFTTrainer``.

    Args:
        base: a model name or folder for ``loader.load`` (``micro``, ``smollm2-135m``, a Gemma-3 folder).
        data: D_lan: ``AnnotatedTrajectory`` objects or a folder written by ``relabel``.
        method: 'lora' (PEFT, language model projections) or 'full' (every parameter).
        representation: 'language' (actions as text) or 'tokens' (digits -> ``codec``; default the
            paper's table for Gemma-3, else the base model's ten least likely tokens).
        preset: a ``PRESETS`` name or a ``TrainConfig``.
        lr: overrides the preset's learning rate (e.g. the one ``sweep_lr`` picked).
        stop_at: end this call after that many optimiser steps (checkpointed), to continue later.
    """
    import torch

    from ..models.loader import load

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
        return TrainingJob(out, done=True)  # finished: nothing to do

    # the rows (Eq. 1 and App. A.2's augmentations) of the training and validation trajectories
    model, processor = load(base) if isinstance(base, (str, os.PathLike)) else base
    train_dlan, val_dlan = split_dlan(data, cfg.val_fraction, seed)
    writer = main_process()
    codec = run_codec(representation, codec, out, model, processor, writer)
    train_rows, val_rows = run_rows(cfg, train_dlan, val_dlan, representation, codec, seed)
    eval_rows = [r for r in val_rows if r["kind"] in ("action", "reactive")][: cfg.eval_actions]
    record = run_record(identity, train_rows, val_rows, train_dlan, val_dlan)
    if old is not None and old.get("train_trajectories", record["train_trajectories"]) != record["train_trajectories"]:
        raise SettingsMismatch(f"{out} holds a run on other D_lan trajectories; pass another out_dir or delete it")
    if writer:
        atomic_write_text(out / "config.json", json.dumps(record, indent=1, default=list))

    # the method: LoRA's adapter (App. E), or every parameter
    peft_config = None
    if method == "lora":
        new_ids = None
        if cfg.new_token_rows:
            new_ids = record["new_token_ids"] = new_token_ids(processor, train_rows + val_rows)
            if writer:
                atomic_write_text(out / "config.json", json.dumps(record, indent=1, default=list))
        peft_config = lora_config(cfg, model, new_ids)
    elif cfg.new_token_rows:
        raise UserInputError("new_token_rows applies to LoRA; full fine-tuning trains every embedding row already")

    # the schedule, and where an interrupted run resumes
    accum, total = run_schedule(cfg, len(train_rows), int(os.environ.get("WORLD_SIZE", "1")))  # set by torchrun
    metrics, trainer_dir = out / "metrics.jsonl", out / "trainer"
    checkpoint = complete_checkpoint(trainer_dir)
    if checkpoint is None:
        metrics.unlink(missing_ok=True)
    else:
        _resumed_metrics(metrics, checkpoint[0], total)
    args = sft_config(cfg, trainer_dir, lr, accum, total, seed, progress)

    def quality(step):
        if not writer:  # generation is local to a process: the writer's sample is the record
            return
        m = trainer.model
        was = m.training
        m.eval()
        q = action_quality(m, processor, eval_rows, codec)
        m.train(was)
        append_jsonl(metrics, {"event": "actions", "step": step, **q})

    trainer_cls = _trainer_class(
        model_loss=not cfg.fused_loss, length_column=args.length_column_name if cfg.group_by_length else None
    )
    trainer = trainer_cls(
        model=model,
        args=args,
        train_dataset=sft_dataset(train_rows, processor, cfg.group_by_length),
        processing_class=processor,
        peft_config=peft_config,
        callbacks=[run_recorder(metrics, trainer_dir, total, stop_at, cfg.eval_every, quality)],
    )
    if not progress:  # quiet: no printed log dicts either (metrics.jsonl has them)
        from transformers.trainer_callback import PrinterCallback

        trainer.remove_callback(PrinterCallback)
    return TrainingJob(out, False, trainer, processor, codec, total, checkpoint, val_rows, quality, metrics, method)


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
    """Fine-tune ``base`` on D_lan ``data``; returns the run folder (resumes if it holds a checkpoint;
    returns at once if the run finished). Arguments as ``build_trainer``."""
    job = build_trainer(
        base, data, method, representation, preset, seed, out_dir, lr, codec, progress, eval_every, stop_at
    )
    out = job.out
    if job.done:
        return out
    trainer, metrics, processor, checkpoint = job.trainer, job.metrics, job.processor, job.checkpoint
    if checkpoint is not None and checkpoint[0] >= job.total:
        # killed after the last checkpoint: training is done. (Trainer.train resumed from a checkpoint
        # at max_steps trains one step more, so the weights are restored without it.)
        from transformers import TrainerState

        trainer._load_from_checkpoint(str(checkpoint[1]))
        trainer.state = TrainerState.load_from_json(str(checkpoint[1] / "trainer_state.json"))
        losses = [r["loss"] for r in read_jsonl(metrics) if r.get("event") == "log" and "loss" in r]
        train_metrics = {"train_loss": float(np.mean(losses)) if losses else float("nan"), "epoch": trainer.state.epoch}
    else:
        train_metrics = trainer.train(resume_from_checkpoint=str(checkpoint[1]) if checkpoint else None).metrics
    writer = main_process()
    if writer:
        append_jsonl(
            metrics,
            {
                "event": "train_output",
                "step": trainer.state.global_step,
                **{k: v for k, v in train_metrics.items() if isinstance(v, (int, float))},
            },
        )
    if trainer.state.global_step < job.total:
        return out  # stopped early (stop_at): resume with the same call
    val_rows = job.val_rows
    grouped = trainer.args.train_sampling_strategy == "group_by_length"
    # every process evaluates (the loss is gathered across them); one records and saves
    val_loss = trainer.evaluate(sft_dataset(val_rows, processor, grouped))["eval_loss"] if val_rows else float("nan")
    if not writer:
        return out
    append_jsonl(metrics, {"event": "val", "step": trainer.state.global_step, "val_loss": val_loss})
    job.quality(trainer.state.global_step)
    with atomic_dir(
        out / ("adapter" if method == "lora" else "model")
    ) as final:  # a kill mid-save leaves no half model
        trainer.model.save_pretrained(str(final))
        processor.save_pretrained(str(final))
    if method == "lora":
        append_jsonl(
            metrics,
            {"event": "adapter", "bytes": adapter_bytes(out), "trainable_params": trainable_parameters(trainer.model)},
        )
    atomic_write_text(out / "DONE", json.dumps({"steps": trainer.state.global_step, "val_loss": val_loss}))
    return out


def trainable_parameters(model) -> int:
    return int(sum(p.numel() for p in model.parameters() if p.requires_grad))


def adapter_bytes(run: str | os.PathLike) -> int:
    """Size of the saved LoRA weights (``adapter/adapter_model.safetensors``)."""
    path = Path(run) / "adapter" / "adapter_model.safetensors"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: not a finished LoRA run")
    return path.stat().st_size


def run_config(run: str | os.PathLike, needs_base: bool = False) -> dict:
    """A fine-tuning run folder's ``config.json``; a missing or unreadable file, or (``needs_base``,
    for a LoRA adapter) one that names no base model, is a ``UserInputError`` that says which."""
    path = Path(run) / "config.json"
    if not path.is_file():
        raise UserInputError(f"{run} is not a fine-tuning run folder: it has no config.json")
    try:
        cfg = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserInputError(f"{path} is not valid JSON ({exc.msg}, line {exc.lineno})") from exc
    if not isinstance(cfg, dict):
        raise UserInputError(f"{path} holds {type(cfg).__name__}, not the run's settings (a JSON object)")
    if needs_base and not cfg.get("base"):
        raise UserInputError(
            f"{path} names no base model ('base'): a LoRA adapter loads only onto the base it was "
            'trained from; add it, e.g. "base": "micro"'
        )
    return cfg


def load_run(run: str | os.PathLike, merge: bool = False):
    """``(model, processor, codec)`` of a finished run (LoRA: base + adapter, merged if ``merge``)."""
    from ..models.loader import load

    run = Path(run)
    cfg = run_config(run, needs_base=(run / "adapter").exists())
    codec = TokenActionCodec.from_json((run / "codec.json").read_text()) if (run / "codec.json").exists() else None
    if (run / "adapter").exists():
        model, processor = load(cfg["base"], adapter=run / "adapter")
        if merge:
            model = model.merge_and_unload()
    elif (run / "model").exists():
        model, processor = load(str(run / "model"))
    else:
        raise FileNotFoundError(f"{run} holds neither adapter/ nor model/: the run has not finished")
    return model, processor, codec


def merge_and_export(run: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Merge a LoRA run's adapter into its base and save a plain model folder (loadable by ``loader.load``)."""
    model, processor, codec = load_run(run, merge=True)
    out = Path(out)
    model.save_pretrained(str(out))
    processor.save_pretrained(str(out))
    if codec is not None:
        (out / "codec.json").write_text(codec.to_json())
    return out


def read_run_metrics(run: str | os.PathLike):
    """``(logs, actions)`` DataFrames of a run's ``metrics.jsonl``."""
    import pandas as pd

    rows = read_jsonl(Path(run) / "metrics.jsonl")
    logs = pd.DataFrame([r for r in rows if r["event"] == "log" and "loss" in r])
    actions = pd.DataFrame([r for r in rows if r["event"] == "actions"])
    return logs, actions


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
        raise ValueError(f"method in {METHODS}, representation in {REPRESENTATIONS}, preset in {tuple(PRESETS)}")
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


# --- the paper's comparison ------------------------------------------------------------------------


def checkpoints(run: str | os.PathLike) -> list[tuple[int, Path]]:
    """The trainer checkpoints of a run, ``[(step, folder)]`` in step order."""
    found = [
        (int(p.name.split("-")[1]), p)
        for p in (Path(run) / "trainer").glob("checkpoint-*")
        if p.name.split("-")[1].isdigit()
    ]
    return sorted(found)


def load_checkpoint(run: str | os.PathLike, checkpoint: str | os.PathLike, merge: bool = False):
    """``(model, processor)`` at a trainer checkpoint of a run (LoRA: the base plus that step's
    adapter, folded into the base if ``merge``)."""
    from ..models.loader import load

    run, checkpoint = Path(run), Path(checkpoint)
    cfg = run_config(run, needs_base=(checkpoint / "adapter_config.json").exists())
    if (checkpoint / "adapter_config.json").exists():
        model, processor = load(cfg["base"], adapter=checkpoint)
        return (model.merge_and_unload(), processor) if merge else (model, processor)
    return load(str(checkpoint))  # a full run's checkpoint holds the weights and the processor


# --- the shipped policies ------------------------------------------------------------------------
