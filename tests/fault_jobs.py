"""The long jobs as the fault-injection tests run them (``faults.run_job``), small enough for CI.

Each takes the folder to work in; a rerun of the same call resumes what an earlier, killed run
left there. Everything is seeded, so an uninterrupted run in another folder is the reference.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from tiny import TINY

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")


def demos(folder, n=5):
    from vlm2vla_lab.sim import generate_demonstrations

    generate_demonstrations(
        ["pick_up_carrot"], n=n, seed=0, out_dir=Path(folder) / "demos", image_size=16, shard_size=2, progress=False
    )


def _trajectories():
    from vlm2vla_lab.data.synthetic import SyntheticConfig, synthetic_trajectories

    return synthetic_trajectories(12, seed=100, cfg=SyntheticConfig(image_size=32))


class FailingRule:
    """The rule annotator, failing on two ids (so that failures.jsonl is written too)."""

    name = "rule"

    def __init__(self):
        from vlm2vla_lab.data.annotators import RuleAnnotator

        self.inner = RuleAnnotator()

    def annotate(self, t):
        from vlm2vla_lab.data.annotation import AnnotationError

        if t.trajectory_id in ("synthetic_000102", "synthetic_000107"):
            raise AnnotationError(f"cannot segment {t.trajectory_id}")
        return self.inner.annotate(t)

    def settings(self):
        from vlm2vla_lab.data.relabel import annotator_settings

        return {"failing": ["synthetic_000102", "synthetic_000107"], **annotator_settings(self.inner)}


def relabel(folder):
    from vlm2vla_lab.data.relabel import relabel as run

    run(_trajectories(), FailingRule(), Path(folder) / "dlan", shard_size=4, progress=False)


def _tiny_base(folder: Path) -> str:
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.models.micro import build_micro, save_micro

    path = folder / "tiny_base"
    if not (path / "config.json").exists():
        tiny = TINY
        _, processor = load("micro-untrained")
        model, processor = build_micro(processor.tokenizer, tiny, seed=0)
        from vlm2vla_lab.core.storage import atomic_dir

        with atomic_dir(path) as tmp:
            save_micro(model, processor, tmp, tiny)
    return str(path)


def finetune(folder, base_dir=None):
    from vlm2vla_lab.data.annotators import RuleAnnotator
    from vlm2vla_lab.data.relabel import annotate_trajectory
    from vlm2vla_lab.training.config import PRESETS
    from vlm2vla_lab.training.finetune import finetune as run

    folder = Path(folder)
    base = _tiny_base(Path(base_dir) if base_dir else folder)
    dlan = [annotate_trajectory(t, RuleAnnotator()) for t in _trajectories()[:6]]
    run(base, dlan, "lora", "language", PRESETS["quick"], seed=0, out_dir=folder / "run", progress=False)


def pretrain(folder):
    from vlm2vla_lab.pretraining.pretrain import PRESETS
    from vlm2vla_lab.pretraining.pretrain import pretrain as run

    tiny = TINY
    cfg = dataclasses.replace(
        PRESETS["quick"],
        out_root=str(folder),
        micro=dataclasses.asdict(tiny),
        lr=3e-3,
        vision_lr=1e-3,
        steps=8,
        n_scenes=20,
        checkpoint_every=3,
        log_every=1,
        eval_every=4,
        eval_items=14,
        warmup_steps=2,
    )
    run(cfg, seed=0, out_dir=Path(folder) / "run", progress=False)


def suite(folder):
    from vlm2vla_lab.evaluation.closed_loop import run_suite
    from vlm2vla_lab.policy.policies import ExpertPolicy, RandomPolicy

    run_suite(
        {"random": RandomPolicy(), "expert": ExpertPolicy()},
        ["pick_up_carrot"],
        trials=3,
        seed=0,
        out=Path(folder) / "rows.jsonl",
        max_steps=25,
        progress=False,
    )
