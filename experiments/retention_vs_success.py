"""Every shipped policy in closed loop on a few trials per task, and its MiniBench retention beside it:
a quick look at notebook 05's section 8 without its 30-trial suite.

    python experiments/retention_vs_success.py [--trials 3] [--batch-size 16] [--figure]

Runs the shipped learned policies as notebook 05 deploys them (constrained; the baselines greedy) on
the paper's five tasks, episode i seeded i (the notebook's seeds), ``--trials`` per task (x3
multilingual), in lockstep; the rows are cached in ``runs/retention_vs_success/episodes.jsonl``
(resumable). The retention comes from notebook 04's ``figures/data/04_deployed_retention.csv``.
Prints the success table and, with ``--figure``, writes ``runs/retention_vs_success/05_retention_vs_success.png``
and its data. The committed ``figures/05_retention_vs_success.png`` is notebook 05's, from its own suite.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import pandas as pd

from vlm2vla_lab.evaluation import closed_loop, tables, tradeoff
from vlm2vla_lab.policy.generation import GREEDY
from vlm2vla_lab.policy.verifiers import OracleVerifier
from vlm2vla_lab.teaching import plotting
from vlm2vla_lab.training import recipes

ROOT = Path(__file__).resolve().parent.parent
#: shipped name -> notebook 05's table name, and how the notebook deploys it
DEPLOYED = {
    "vlm2vla": ("VLM2VLA (constrained)", "hierarchical", {}),
    "vlm2vla-at": ("VLM2VLA-AT (constrained)", "hierarchical", {}),
    "openvla-style": ("OpenVLA-style", "reactive", {"sampling": GREEDY}),
    "ecot-style": ("ECoT-style", "hierarchical", {"sampling": GREEDY}),
    "reactive": ("reactive (full FT, constrained)", "reactive", {}),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument(
        "--figure", action="store_true", help="write the figure and its data under runs/retention_vs_success/"
    )
    args = ap.parse_args(argv)
    shipped = recipes.shipped_policies()
    policies = {}
    for key, (name, kind, extra) in DEPLOYED.items():
        verifier = {"verifier": OracleVerifier()} if kind == "hierarchical" else {}
        policies[name] = functools.partial(
            closed_loop.make_policy, kind, run=str(shipped[key]), constrained=True, **verifier, **extra
        )
    out = ROOT / "runs" / "retention_vs_success" / "episodes.jsonl"
    episodes = closed_loop.run_suite(
        policies, closed_loop.TASK_NAMES, trials=args.trials, seed=0, out=out, batch_size=args.batch_size
    )
    table = tables.success_table(episodes)
    with pd.option_context("display.width", 200, "display.precision", 2):
        print(table.pivot_table(index="policy", columns="task", values="successes", sort=False).to_string())
        print(
            tables.decomposition_table(episodes)
            .pivot_table(index="policy", columns="task", values="decomposed", sort=False)
            .to_string()
        )
    retention = pd.read_csv(ROOT / "figures" / "data" / "04_deployed_retention.csv")
    points = tradeoff.retention_success_points(retention, episodes, {k: v[0] for k, v in DEPLOYED.items()})
    print(points.to_string(index=False))
    if args.figure:
        plotting.save_figure(plotting.plot_retention_success(points), "05_retention_vs_success", points, out.parent)
        print(f"written: {out.parent / '05_retention_vs_success.png'} and its data")


if __name__ == "__main__":
    main()
