"""Run folders of fine-tuning: what defines a run, where it resumes, what it leaves, how it loads.

A run folder (``finetune``'s ``out_dir``) holds:

- ``config.json``: the run's identity (every setting, the base, method, representation, rate and
  seed; ``run_identity``) and its record (rows, processes, which trajectories trained and validated;
  ``run_record``). A folder that holds another run's settings is refused (``check_run_folder``).
- ``codec.json`` for actions as tokens (``run_codec``).
- ``metrics.jsonl``: one line per trainer log and per action evaluation (``RunRecorder``).
- ``trainer/checkpoint-*``: the trainer's checkpoints, each marked ``COMPLETE`` once whole; a kill
  mid-save leaves an unmarked one, removed before resuming (``resume_point``).
- ``adapter/`` (LoRA, standard PEFT format) or ``model/`` (full fine-tuning), with the processor,
  and ``DONE`` (``save_run``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..core.actions import TokenActionCodec
from ..core.errors import SettingsMismatch, UserInputError
from ..core.storage import append_jsonl, atomic_dir, atomic_write_text, read_jsonl, rewrite_jsonl
from .config import TrainConfig

#: Written into a trainer checkpoint folder once the trainer has saved all of it (``on_save``); a
#: folder without it was cut short by a kill and is removed before resuming.
CHECKPOINT_COMPLETE = "COMPLETE"


def main_process() -> bool:
    """True in the one process that writes a run's files: always on one device; rank 0 under
    ``accelerate launch`` or torchrun (every process trains; only this one records and saves)."""
    return int(os.environ.get("RANK", "0")) == 0


def run_dir(
    base: str, method: str, representation: str, cfg: TrainConfig, seed: int, root: str | os.PathLike = "runs/finetune"
) -> Path:
    """The default run folder of a run: ``<root>/<base>_<method>_<representation>_<preset>_s<seed>``."""
    tag = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(str(base)).name)
    return Path(root) / f"{tag}_{method}_{representation}_{cfg.name}_s{seed}"


# --- identity ----------------------------------------------------------------------------------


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


def run_codec(representation: str, codec, out: Path, model, processor, writer: bool) -> TokenActionCodec | None:
    """The token codec of a run on token actions: the one given, the one the folder saved, or the base's
    default (``trainer.default_codec``), saved to ``codec.json``; None for actions as language."""
    if representation != "tokens":
        return None
    from .trainer import default_codec

    saved = out / "codec.json"
    codec = codec or (
        TokenActionCodec.from_json(saved.read_text()) if saved.exists() else default_codec(model, processor)
    )
    if writer:
        atomic_write_text(saved, codec.to_json())
    return codec


# --- resuming ----------------------------------------------------------------------------------


def complete_checkpoint(run_trainer_dir: Path) -> tuple[int, Path] | None:
    """The last whole trainer checkpoint of a run, ``(step, folder)``; removes the ones a kill cut short."""
    best = None
    first_process = main_process()  # under accelerate / torchrun, one process tidies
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


def resume_metrics(metrics: Path, step: int, total: int) -> None:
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


def resume_point(out: Path, total: int) -> tuple[int, Path] | None:
    """Where a run in ``out`` goes on from: its last whole checkpoint ``(step, folder)``, with
    ``metrics.jsonl`` cut back to it; None (and no metrics) for a run that starts afresh."""
    metrics = out / "metrics.jsonl"
    checkpoint = complete_checkpoint(out / "trainer")
    if checkpoint is None:
        metrics.unlink(missing_ok=True)
    else:
        resume_metrics(metrics, checkpoint[0], total)
    return checkpoint


def logged_train_loss(out: Path) -> float:
    """The mean of the training losses ``metrics.jsonl`` logged (NaN if none)."""
    losses = [r["loss"] for r in read_jsonl(out / "metrics.jsonl") if r.get("event") == "log" and "loss" in r]
    return float(np.mean(losses)) if losses else float("nan")


def run_recorder(out: Path, total: int, stop_at: int | None, quality_every: int, quality):
    """The trainer callback of a run: each log line to ``metrics.jsonl``, a ``COMPLETE`` mark in every
    checkpoint once it is whole, ``quality(model, step)`` every ``quality_every`` steps before the
    last, and a stop (with a checkpoint) at ``stop_at``."""
    from transformers import TrainerCallback

    metrics, trainer_dir = out / "metrics.jsonl", out / "trainer"

    class RunRecorder(TrainerCallback):
        def on_log(self, args, state, control, logs=None, **kwargs):
            if logs and "train_runtime" not in logs and state.is_world_process_zero:  # the summary: train_output
                record = {k: v for k, v in logs.items() if isinstance(v, (int, float))}
                append_jsonl(metrics, {"event": "log", "step": state.global_step, **record})

        def on_save(self, args, state, control, **kwargs):  # the trainer has written the whole checkpoint
            folder = trainer_dir / f"checkpoint-{state.global_step}"
            if folder.is_dir() and state.is_world_process_zero:
                atomic_write_text(folder / CHECKPOINT_COMPLETE, json.dumps({"step": state.global_step}))

        def on_step_end(self, args, state, control, model=None, **kwargs):
            if stop_at is not None and state.global_step >= stop_at:
                control.should_save = True
                control.should_training_stop = True
            if quality_every and state.global_step % quality_every == 0 and state.global_step < total:
                quality(model, state.global_step)

    return RunRecorder()


# --- what a finished run leaves ------------------------------------------------------------------


def save_run(out: Path, model, processor, method: str, steps: int, val_loss: float) -> None:
    """The trained weights (``adapter/`` or ``model/``, with the processor; a kill mid-save leaves no
    half model), the adapter's size in ``metrics.jsonl``, and ``DONE``."""
    with atomic_dir(out / ("adapter" if method == "lora" else "model")) as final:
        model.save_pretrained(str(final))
        processor.save_pretrained(str(final))
    if method == "lora":
        append_jsonl(
            out / "metrics.jsonl",
            {"event": "adapter", "bytes": adapter_bytes(out), "trainable_params": trainable_parameters(model)},
        )
    atomic_write_text(out / "DONE", json.dumps({"steps": steps, "val_loss": val_loss}))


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
