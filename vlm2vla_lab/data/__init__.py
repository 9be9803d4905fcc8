"""Robot data and what the relabeling makes of it (Sec. 3.1, App. A.1).

``trajectories`` (the ``Trajectory`` type and its Bridge / parquet I/O), ``synthetic`` (scripted
demonstrations without a simulator), ``annotation`` (the annotator's JSON and its checks),
``relabel`` (annotators, the resumable relabeling job and D_lan I/O) and ``sft`` (D_lan rows to SFT
prompt/completion pairs, Eq. 1). Imports only ``core``.
"""

from .trajectories import (
    Trajectory,
    TrajectoryError,
    bridge_folders,
    load_trajectories,
    read_bridge_trajectory,
    save_trajectories,
    write_bridge_trajectory,
)

__all__ = [
    "Trajectory",
    "TrajectoryError",
    "bridge_folders",
    "load_trajectories",
    "read_bridge_trajectory",
    "save_trajectories",
    "write_bridge_trajectory",
]
