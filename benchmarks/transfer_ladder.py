"""The transfer ladder and the decomposition sweep of notebook 05 (section 7), with teach's sizes.

    python benchmarks/transfer_ladder.py [--trials 30] [--closed-loop-trials 2] [--figures]

The same call as the notebook's (``transfer.transfer_ladder`` for the shipped VLM2VLA, VLM2VLA-AT and
ECoT-style, then ``transfer.decomposition_sweep`` for the first two); prints the tables and, with
``--figures``, writes ``figures/data/05_transfer_ladder.csv``, ``05_decomposition_temperature.csv``
and the figure, which the notebook then reads instead of recomputing (about 10 minutes here).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from vlm2vla_lab import evaluate, plotting, transfer
from vlm2vla_lab.policy import GREEDY

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=30, help="trials per task for links 1-3 (x3 multilingual)")
    ap.add_argument("--closed-loop-trials", type=int, default=2, help="trials per task for the closed-loop links")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--figures", action="store_true")
    args = ap.parse_args(argv)
    shipped = evaluate.shipped_policies()
    policies = {"VLM2VLA (constrained)": shipped["vlm2vla"], "VLM2VLA-AT (constrained)": shipped["vlm2vla-at"], "ECoT-style": shipped["ecot-style"]}
    ladder = transfer.transfer_ladder(policies, trials=args.trials, seed=args.seed, closed_loop_trials=args.closed_loop_trials,
                                      batch_size=args.batch_size, samplings={"ECoT-style": GREEDY})
    sweep = pd.concat([transfer.decomposition_sweep(run, trials=args.trials, seed=args.seed, name=name) for name, run in list(policies.items())[:2]],
                      ignore_index=True)
    runs_out = ROOT / "runs" / "transfer"
    runs_out.mkdir(parents=True, exist_ok=True)
    ladder.to_csv(runs_out / "transfer_ladder.csv", index=False)  # kept before any figure is drawn
    sweep.to_csv(runs_out / "decomposition_sweep.csv", index=False)
    with pd.option_context("display.width", 200, "display.precision", 3):
        print(ladder.pivot_table(index=["task", "policy"], columns="stage", values="rate", sort=False).to_string())
        print(ladder[["task", "policy", "stage", "n", "successes", "rate", "well_formed"]].to_string(index=False))
        print(sweep[["task", "policy", "setting", "n", "decomposed", "rate", "well_formed"]].to_string(index=False))
    for (task, pol), stage in transfer.ladder_verdict(ladder).items():
        print(f"{task} / {pol}: breaks at {stage}")
    if args.figures:
        out = ROOT / "figures"
        plotting.save_data(sweep, "05_decomposition_temperature", out)
        plotting.save_figure(plotting.plot_transfer_ladder(ladder), "05_transfer_ladder", ladder, out)
        print(f"written: {out / '05_transfer_ladder.png'} and its data")


if __name__ == "__main__":
    main()
