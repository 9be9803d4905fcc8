"""The mini-kitchen: a MuJoCo tabletop with the paper's five tasks, their rubrics and an expert.

>>> from vlm2vla_lab.sim import make_env, TASKS, run_expert
>>> env = make_env("pick_up_carrot", seed=0)            # doctest: +SKIP
>>> traj = run_expert(env, seed=0)                       # doctest: +SKIP
>>> traj.metadata["success"], traj.metadata["segments"][0]   # doctest: +SKIP
(True, ['Move Above the Carrot', 0, 7])

Importing this package registers every task with gymnasium as ``vlm2vla_lab/<Task>-v0`` (the
task's name in CamelCase; ``Training-v0`` for the training family), so that

>>> import gymnasium as gym, vlm2vla_lab.sim               # doctest: +SKIP
>>> env = gym.make("vlm2vla_lab/PickUpCarrot-v0")        # doctest: +SKIP

builds the same env as ``make_env`` (not yet reset). ``ENV_IDS`` maps task names to the ids. Each
spec's ``max_episode_steps`` is the task's ``max_steps`` (the env truncates there too; a different
``max_steps=`` or ``max_episode_steps=`` to ``gym.make`` changes one of the two limits, and the
smaller one ends the episode), and ``info['success']`` is full task success, as gymnasium's
conventions have it. ``IMAGE_SIZE`` (64) is the camera's default resolution, the one the policies see.

Rendering uses MuJoCo's offscreen renderer; on a machine without a display set ``MUJOCO_GL=egl``
(done here on import when nothing else is set).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from .env import MAX_DELTA, KitchenEnv, make_env  # noqa: E402
from .expert import ScriptedExpert, generate_demonstrations, run_expert  # noqa: E402
from .scene import IMAGE_SIZE  # noqa: E402
from .tasks import TASKS, Episode, Task, TrainingTask, get_task, mentions  # noqa: E402


def _env_id(task: str) -> str:
    return "vlm2vla_lab/" + "".join(w.capitalize() for w in task.split("_")) + "-v0"


#: task name -> its gymnasium id (``gym.make(ENV_IDS['pick_up_carrot'])``)
ENV_IDS = {name: _env_id(name) for name in (*TASKS, "training")}


def _register() -> None:
    import gymnasium as gym

    for name, env_id in ENV_IDS.items():
        if env_id not in gym.registry:  # the spec's episode length is the task's own, as KitchenEnv's
            gym.register(
                env_id,
                entry_point="vlm2vla_lab.sim.env:KitchenEnv",
                kwargs={"task": name},
                max_episode_steps=get_task(name).max_steps,
                disable_env_checker=False,
            )


_register()

__all__ = [
    "ENV_IDS",
    "IMAGE_SIZE",
    "MAX_DELTA",
    "KitchenEnv",
    "make_env",
    "ScriptedExpert",
    "generate_demonstrations",
    "run_expert",
    "TASKS",
    "Episode",
    "Task",
    "TrainingTask",
    "get_task",
    "mentions",
]
