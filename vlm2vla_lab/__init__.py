"""vlm2vla_lab: reproduce 'Actions as Language' (VLM2VLA) end to end on a CPU.

Modules follow the paper: ``actions`` (actions as language / tokens, App. A.2-A.3), ``data``
(trajectories), ``annotation`` and ``relabel`` (App. A.1), ``sft`` (Eq. 1), ``prompts`` (every
prompt, verbatim), ``synthetic`` (scripted demonstrations), ``plotting`` and ``widgets``.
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
