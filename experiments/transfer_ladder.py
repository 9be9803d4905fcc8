"""The transfer ladder and the decomposition sweep of notebook 05 (section 7), with teach's sizes.

    python experiments/transfer_ladder.py [--trials 30] [--closed-loop-trials 10] [--figures]

The same calls as the notebook's (``transfer.transfer_ladder`` for the shipped VLM2VLA, VLM2VLA-AT and
ECoT-style, then ``transfer.decomposition_sweep`` and ``transfer.own_answer_decompositions`` for the
first two). The deployed link ('acts') is read from the suite's rows in
``figures/data/05_episodes.jsonl`` when they hold these policies on both tasks, else run here. Prints
the tables and, with ``--figures``, writes ``figures/data/05_transfer_ladder.csv``,
``05_decomposition_temperature.csv`` and the figure (the ladder's table holds the own-answer rows), which the
notebook then reads instead of recomputing (about 15 minutes here).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from vlm2vla_lab.evaluation import closed_loop, transfer
from vlm2vla_lab.policy.generation import GREEDY
from vlm2vla_lab.teaching import plotting
from vlm2vla_lab.training import recipes

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=30, help="trials per task for links 1-3 (x3 multilingual)")
    ap.add_argument(
        "--closed-loop-trials", type=int, default=10, help="trials per task with the oracle's subtasks (link 4)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--figures", action="store_true")
    args = ap.parse_args(argv)
    shipped = recipes.shipped_policies()
    policies = {
        "VLM2VLA (constrained)": shipped["vlm2vla"],
        "VLM2VLA-AT (constrained)": shipped["vlm2vla-at"],
        "ECoT-style": shipped["ecot-style"],
    }
    cache = ROOT / "figures" / "data" / "05_episodes.jsonl"
    episodes = None
    if (
        cache.exists()
    ):  # the suite's rows (notebook 05, section 4), when they are of these policies with these trials and seed
        rows = pd.read_json(cache, lines=True)
        rows = rows[
            rows.policy.isin(list(policies))
            & rows.task.isin(transfer.OOD_TASKS)
            & (rows.seed - rows.trial == args.seed)
        ]
        rows = rows[rows.trial < rows.task.map(lambda t: closed_loop.trials_for(t, args.trials))]
        if len(rows) == len(policies) * sum(closed_loop.trials_for(t, args.trials) for t in transfer.OOD_TASKS):
            episodes = rows
    print("deployed link:", f"the suite's {len(episodes)} rows in {cache.name}" if episodes is not None else "run here")
    ladder = transfer.transfer_ladder(
        policies,
        trials=args.trials,
        seed=args.seed,
        closed_loop_trials=args.closed_loop_trials,
        batch_size=args.batch_size,
        samplings={"ECoT-style": GREEDY},
        episodes=episodes,
    )
    sweep = pd.concat(
        [
            transfer.decomposition_sweep(run, trials=args.trials, seed=args.seed, name=name)
            for name, run in list(policies.items())[:2]
        ],
        ignore_index=True,
    )
    own = pd.concat(
        [
            transfer.own_answer_decompositions(run, trials=args.trials, seed=args.seed, name=name)
            for name, run in list(policies.items())[:2]
        ],
        ignore_index=True,
    )
    ladder = pd.concat([ladder, own], ignore_index=True)  # the figure draws the diagnostic as hatched outlines
    runs_out = ROOT / "runs" / "transfer"
    runs_out.mkdir(parents=True, exist_ok=True)
    ladder.to_csv(runs_out / "transfer_ladder.csv", index=False)  # kept before any figure is drawn
    sweep.to_csv(runs_out / "decomposition_sweep.csv", index=False)
    with pd.option_context("display.width", 200, "display.precision", 3):
        print(
            ladder.pivot_table(index=["task", "policy"], columns="stage", values="rate", sort=False)[
                list(transfer.STAGES) + [transfer.OWN_ANSWER]
            ].to_string()
        )
        print(ladder[["task", "policy", "stage", "n", "successes", "rate", "well_formed"]].to_string(index=False))
        print(sweep[["task", "policy", "setting", "n", "decomposed", "rate", "well_formed"]].to_string(index=False))
        print(own[["task", "policy", "stage", "n", "successes", "rate", "kept"]].to_string(index=False))
    for (task, pol), stage in transfer.ladder_verdict(ladder).items():
        print(f"{task} / {pol}: breaks at {stage}")
    if args.figures:
        out = ROOT / "figures"
        plotting.save_data(sweep, "05_decomposition_temperature", out)
        plotting.save_figure(plotting.plot_transfer_ladder(ladder), "05_transfer_ladder", ladder, out)
        print(f"written: {out / '05_transfer_ladder.png'} and its data")


if __name__ == "__main__":
    main()
