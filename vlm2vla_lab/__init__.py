"""vlm2vla_lab: reproduce 'Actions as Language' (VLM2VLA) end to end on a CPU.

One subpackage per pipeline stage, lowest first: ``core`` (actions as language and as tokens, the
prompts, storage), ``data`` (trajectories, relabeling into D_lan, SFT rows), ``sim`` (the MuJoCo
mini-kitchen), ``models`` (the base VLM, the mini-internet, MiniBench, pretraining), ``training``
(LoRA and full fine-tuning), ``policy`` (acting), ``evaluation`` (closed loop, VQA retention) and
``teaching`` (the notebooks' presets, figures, widgets and exercises). docs/architecture.md maps them.

The package's top level keeps the action and trajectory types. The flat modules of earlier versions
(``vlm2vla_lab.train``, ``vlm2vla_lab.evaluate``, ...) are gone as of 0.1.0; docs/history.md has the
table from each old module and name to its place now.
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
