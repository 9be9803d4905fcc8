"""Every notebook's settings, one frozen dataclass per notebook and one instance per preset.

A notebook's CONFIG cell names the preset (``quick``, ``teach`` or ``paper``); its next cell reads
its sizes from here, so that they are in one place, are documented, and are the same wherever two
notebooks share them (notebooks 03 and 04 train and score the same runs):

>>> from vlm2vla_lab.teaching.presets import notebook_settings
>>> notebook_settings("04", "teach").n_demos == notebook_settings("03", "teach").n_demos
True
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..core.errors import lookup
from .notebooks import PRESETS


@dataclass(frozen=True)
class MiniWorldSettings:
    """Notebook 00: the mini-internet and MiniBench."""

    n_train_scenes: int  #: pretraining scenes behind the statistics and the baselines
    eval_limit: int | None  #: MiniBench items the base answers (None: all 1,423)


@dataclass(frozen=True)
class ActionsAsLanguageSettings:
    """Notebook 01: Fig. 3's log-probabilities."""

    n_examples: int  #: action chunks scored
    n_demos: int  #: expert demonstrations relabeled for them
    n_boot: int  #: bootstrap resamples of the gap


@dataclass(frozen=True)
class RelabelingSettings:
    """Notebook 02: relabeling one trajectory, and the rule annotator scored."""

    n_scored: int  #: trajectories the annotator's segmentation is scored on


@dataclass(frozen=True)
class FinetuneSettings:
    """Notebooks 03 and 04: the four variants of one D_lan, and what each forgot."""

    n_demos: int  #: demonstrations relabeled into D_lan (the same runs in both notebooks)
    eval_items: int | None  #: MiniBench items of notebook 04's table (None: all 1,423)
    curve_items: int  #: MiniBench items per checkpoint of the forgetting curve
    by_hand_steps: int  #: notebook 03's training loop written out, and TRL's trainer beside it: optimiser steps


@dataclass(frozen=True)
class ClosedLoopSettings:
    """Notebook 05: the policies in the mini-kitchen."""

    n_demos: int  #: quick only: demonstrations for a few optimiser steps of each recipe (the others use the shipped policies)
    trials: int  #: trials per task (three times as many for the multilingual task)
    unconstrained_trials: int  #: VLM2VLA decoded freely (latency, retries)
    latency_trials: int  #: the constrained policies one episode at a time (App. C.6's latency)
    max_steps: int | None  #: step budget of an episode (None: each task's own, App. C.1)
    diagnostic_episodes: int  #: held-out episodes per task for the policy diagnostic
    ladder_trials: int  #: closed-loop trials per task with the oracle's subtasks (the transfer ladder's link 4)
    batch: int  #: episodes of one policy stepped in lockstep, their generations batched
    workers: int = 1  #: processes for the suites that are not run in lockstep


@dataclass(frozen=True)
class KitchenTourSettings:
    """Notebook 05a: the mini-kitchen and its expert."""

    n_seeds: int  #: expert episodes per task
    n_demos: int  #: training demonstrations recorded
    image_size: int = 128  #: camera pixels (square)


_FINETUNE = {
    "quick": FinetuneSettings(n_demos=4, eval_items=28, curve_items=14, by_hand_steps=2),
    "teach": FinetuneSettings(n_demos=32, eval_items=None, curve_items=280, by_hand_steps=10),
    "paper": FinetuneSettings(n_demos=400, eval_items=None, curve_items=1423, by_hand_steps=10),
}

#: notebook number -> preset -> its settings.
NOTEBOOK_SETTINGS = {
    "00": {
        "quick": MiniWorldSettings(n_train_scenes=200, eval_limit=28),
        "teach": MiniWorldSettings(n_train_scenes=2000, eval_limit=300),
        "paper": MiniWorldSettings(n_train_scenes=5000, eval_limit=None),
    },
    "01": {
        "quick": ActionsAsLanguageSettings(n_examples=12, n_demos=3, n_boot=200),
        "teach": ActionsAsLanguageSettings(n_examples=200, n_demos=60, n_boot=2000),
        "paper": ActionsAsLanguageSettings(n_examples=1000, n_demos=200, n_boot=5000),
    },
    "02": {
        "quick": RelabelingSettings(n_scored=20),
        "teach": RelabelingSettings(n_scored=300),
        "paper": RelabelingSettings(n_scored=1000),
    },
    "03": _FINETUNE,
    "04": _FINETUNE,
    "05": {
        "quick": ClosedLoopSettings(
            n_demos=4,
            trials=1,
            unconstrained_trials=1,
            latency_trials=1,
            max_steps=6,
            diagnostic_episodes=1,
            ladder_trials=1,
            batch=4,
        ),
        "teach": ClosedLoopSettings(
            n_demos=4,
            trials=30,
            unconstrained_trials=10,
            latency_trials=4,
            max_steps=None,
            diagnostic_episodes=8,
            ladder_trials=10,
            batch=16,
        ),
        "paper": ClosedLoopSettings(
            n_demos=4,
            trials=30,
            unconstrained_trials=30,
            latency_trials=10,
            max_steps=None,
            diagnostic_episodes=8,
            ladder_trials=30,
            batch=16,
        ),
    },
    "05a": {
        "quick": KitchenTourSettings(n_seeds=3, n_demos=4),
        "teach": KitchenTourSettings(n_seeds=30, n_demos=40),
        "paper": KitchenTourSettings(n_seeds=50, n_demos=2000),
    },
}


def notebook_settings(notebook: str, preset: str):
    """The settings of notebook ``notebook`` ('00', '05a', ...) under ``preset``.

    Raises:
        UnknownName: an unknown notebook or preset (the message lists the known ones).
    """
    by_preset = lookup(NOTEBOOK_SETTINGS, notebook, "notebook")
    return lookup(by_preset, preset, "preset")


def settings_table(notebook: str):
    """One row per setting and one column per preset: what the presets change, at a glance."""
    import pandas as pd

    by_preset = lookup(NOTEBOOK_SETTINGS, notebook, "notebook")
    return pd.DataFrame({p: pd.Series(dataclasses.asdict(by_preset[p]), dtype=object) for p in PRESETS})
