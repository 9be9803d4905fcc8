"""Fine-tuning throughput: ``finetune``'s TRL ``SFTTrainer`` against a bare PyTorch loop on the same batches.

For LoRA and full fine-tuning of the shipped ``micro`` base on D_lan from simulator demonstrations:

- trainer: ``trainer.train()`` as ``finetune`` runs it, without checkpoints (collation, image processing, logging, the
  optimiser and scheduler), samples/s and tokens/s;
- bare loop, live data: the same dataloader (TRL's collator) feeding forward/backward/AdamW;
- bare loop, pre-collated: the same batches collated beforehand (compute only);
- the vision tower's share of a step (frozen under LoRA, so its features could be cached);
- one whole epoch with shuffled batches against length-grouped ones (``TrainConfig.group_by_length``):
  the share of each batch that is padding, and the wall time of the epoch (the same rows and steps);
- trainable parameters and the process's peak memory.

Run: ``python benchmarks/bench_train.py [--steps 30] [--demos 16] [--threads 2] [--epoch-only]``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import resource
import tempfile
import time
from pathlib import Path

import torch


def _bare(model, batches, lr):
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr)
    model.train()
    t0 = time.perf_counter()
    for b in batches:
        loss = model(**b).loss
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    return time.perf_counter() - t0


def _trainer(dlan, method, cfg, out):
    """``(trainer, steps)``: the trainer ``finetune`` builds for the micro base, from its parts, not run."""
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.training.trainer import lora_config, run_schedule, sft_config, sft_rows, sft_trainer, split_dlan

    model, processor = load("micro")
    train, val = split_dlan(dlan, cfg.val_fraction, seed=0)
    rows, _ = sft_rows(cfg, train, val, "language", None, seed=0)
    accum, total = run_schedule(cfg, len(rows))
    args = sft_config(
        cfg, Path(out), cfg.lr if cfg.lr is not None else cfg.default_lr[method], accum, total, seed=0, progress=False
    )
    peft = lora_config(cfg, model) if method == "lora" else None
    return sft_trainer(cfg, model, processor, rows, args, peft, progress=False), total


def _epoch(dlan, cfg):
    """One epoch of LoRA + language, shuffled then length-grouped batches: padding share and wall time."""
    epoch = dataclasses.replace(cfg, max_steps=-1, epochs=1.0)
    print(f"\none epoch, LoRA + language, batches of {cfg.batch_size}:")
    times = {}
    for grouped in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            trainer, total = _trainer(dlan, "lora", dataclasses.replace(epoch, group_by_length=grouped), tmp)
            real = padded = 0
            for b in trainer.get_train_dataloader():
                real, padded = real + int(b["attention_mask"].sum()), padded + b["input_ids"].numel()
            out = trainer.train()
            times[grouped] = out.metrics["train_runtime"]
            name = "length-grouped" if grouped else "shuffled"
            print(
                f"  {name:<15} {total} steps  padding {100 * (1 - real / padded):4.1f}% of the batch tokens  "
                f"{times[grouped]:6.1f} s  loss {out.metrics['train_loss']:.3f}"
            )
    print(f"  speed-up of length-grouped batches: {times[False] / times[True]:.2f}x")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--demos", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--epoch-only", action="store_true", help="only the shuffled vs length-grouped epoch")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from vlm2vla_lab.training import config, recipes, runs

    dlan = recipes.simulated_dlan(a.demos, seed=0)
    cfg = dataclasses.replace(
        config.PRESETS["teach"],
        max_steps=a.steps,
        save_steps=10**6,
        eval_actions=0,
        logging_steps=a.steps,
        name="bench",
    )
    print(f"{len(dlan)} trajectories; {a.steps} steps of {cfg.batch_size}; {a.threads} threads")
    for method in () if a.epoch_only else ("lora", "full"):
        with tempfile.TemporaryDirectory() as tmp:
            trainer, _ = _trainer(dlan, method, cfg, tmp)
            lr = trainer.args.learning_rate
            loader = trainer.get_train_dataloader()
            batches = [b for _, b in zip(range(a.steps), loader)]
            tokens = int(sum(b["attention_mask"].sum() for b in batches))
            samples = sum(len(b["input_ids"]) for b in batches)
            pristine = copy.deepcopy(trainer.model)
            # bare loop over pre-collated batches (compute only)
            t_pre = _bare(copy.deepcopy(pristine), batches, lr)
            # bare loop with live collation from the same dataloader
            live = copy.deepcopy(pristine)
            opt = torch.optim.AdamW([p for p in live.parameters() if p.requires_grad], lr=lr)
            live.train()
            t0 = time.perf_counter()
            for _, b in zip(range(a.steps), loader):
                live(**b).loss.backward()
                opt.step()
                opt.zero_grad(set_to_none=True)
            t_live = time.perf_counter() - t0
            # the vision tower's share
            inner = pristine.get_base_model() if hasattr(pristine, "get_base_model") else pristine
            with torch.no_grad():
                t0 = time.perf_counter()
                for b in batches:
                    inner.model.get_image_features(pixel_values=b["pixel_values"])
                t_vis = time.perf_counter() - t0
            # the trainer
            t0 = time.perf_counter()
            out = trainer.train()
            t_trainer = out.metrics.get("train_runtime", time.perf_counter() - t0)
            trainable = runs.trainable_parameters(trainer.model)
        print(f"\n{method}: {trainable:,} trainable parameters, {tokens / samples:.0f} tokens per sample")
        for name, t in (
            ("trainer (finetune)", t_trainer),
            ("bare loop, live collation", t_live),
            ("bare loop, pre-collated", t_pre),
        ):
            print(f"  {name:<28} {samples / t:7.1f} samples/s  {tokens / t:8.0f} tokens/s")
        print(f"  trainer overhead vs bare loop with the same data pipeline: {100 * (t_trainer / t_live - 1):+.1f}%")
        print(
            f"  data pipeline (collation + image processing) share of the bare loop: {100 * (1 - t_pre / t_live):.1f}%"
        )
        print(
            f"  vision tower forward: {100 * t_vis / t_pre:.1f}% of a pre-collated step (what caching its features could save at most)"
        )
    _epoch(dlan, cfg)
    print(f"\npeak memory (process): {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
