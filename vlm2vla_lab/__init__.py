"""vlm2vla_lab: reproduce 'Actions as Language' (VLM2VLA) end to end on a CPU.

One subpackage per pipeline stage, lowest first: ``core`` (actions as language and as tokens, the
prompts, storage), ``data`` (trajectories, relabeling into D_lan, SFT rows), ``sim`` (the MuJoCo
mini-kitchen), ``models`` (the base VLM, the mini-internet, MiniBench, pretraining), ``training``
(LoRA and full fine-tuning), ``policy`` (acting), ``evaluation`` (closed loop, VQA retention) and
``teaching`` (the notebooks' presets, figures, widgets and exercises). docs/architecture.md maps them.

The package's top level keeps the action and trajectory types. The flat module names of earlier
versions (``vlm2vla_lab.train``, ``vlm2vla_lab.evaluate``, ...) still resolve as attributes
(``from vlm2vla_lab import train``), with a ``DeprecationWarning`` that names the new module.
"""

from .core.actions import (
    ActionParseError,
    TokenActionCodec,
    describe_motion,
    direction_label,
    format_actions,
    merge_chunk,
    parse_actions,
)
from .data.annotation import AnnotatedTrajectory, AnnotationError, Step, parse_annotation, validate_annotation
from .data.trajectories import Trajectory, TrajectoryError

__version__ = "0.1.0"
__all__ = [
    "ActionParseError",
    "TokenActionCodec",
    "describe_motion",
    "direction_label",
    "format_actions",
    "merge_chunk",
    "parse_actions",
    "AnnotatedTrajectory",
    "AnnotationError",
    "Step",
    "parse_annotation",
    "validate_annotation",
    "Trajectory",
    "TrajectoryError",
]

#: earlier versions' flat modules -> where each now lives
MOVED = {
    "actions": "core.actions",
    "errors": "core.errors",
    "paper_examples": "core.paper_examples",
    "progress": "core.progress",
    "prompts": "core.prompts",
    "storage": "core.storage",
    "annotation": "data.annotation",
    "relabel": "data.relabel",
    "sft": "data.sft",
    "synthetic": "data.synthetic",
    "ladder": "models.ladder",
    "logprobs": "models.logprobs",
    "pretrain": "models.pretrain",
    "vision_probe": "models.vision_probe",
    "world": "models.world",
    "train": "training.finetune",
    "constrained": "policy.constrained",
    "evaluate": "evaluation.closed_loop",
    "diagnose": "evaluation.diagnose",
    "lmms_plugin": "evaluation.lmms_plugin",
    "transfer": "evaluation.transfer",
    "vqa": "evaluation.vqa",
    "exercises": "teaching.exercises",
    "notebooks": "teaching.notebooks",
    "plotting": "teaching.plotting",
    "widgets": "teaching.widgets",
}


def __getattr__(name: str):
    if name in MOVED:
        import importlib
        import warnings

        warnings.warn(f"vlm2vla_lab.{name} is now vlm2vla_lab.{MOVED[name]}", DeprecationWarning, stacklevel=2)
        return importlib.import_module(f".{MOVED[name]}", __name__)
    raise AttributeError(f"module 'vlm2vla_lab' has no attribute {name!r}")
