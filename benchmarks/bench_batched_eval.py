"""Closed-loop evaluation one episode at a time against episodes stepped in lockstep.

    python benchmarks/bench_batched_eval.py [--policy vlm2vla] [--episodes 18] [--batch-sizes 1 6 18] [--data]

The same policy, tasks and per-episode seeds at every batch size (``closed_loop.lockstep_speed``, which
runs ``closed_loop.run_suite(batch_size=...)``): prints episodes per second and the speed-up over one
at a time, and checks that the results agree: under greedy decoding the episode rows must be
identical (checked on six shorter episodes); under the paper's sampling the success and partial-credit rates must agree within
sampling noise (the batches draw from other random streams). Run it on an otherwise idle machine.
``--data`` writes the table to ``figures/data/05_batched_eval.csv``, which notebook 05 plots.
"""

from __future__ import annotations

import argparse
import functools
import resource
from pathlib import Path

import pandas as pd

from vlm2vla_lab.evaluation import closed_loop
from vlm2vla_lab.policy.generation import GREEDY
from vlm2vla_lab.policy.verifiers import OracleVerifier

ROOT = Path(__file__).resolve().parent.parent
TASKS = ("pick_up_carrot", "carrot_on_plate", "pick_up_carrot_multilingual", "item_above_picture")


def rows_key(df):
    cols = ["task", "seed", "success", "score", "steps", "cycles", "retries", "subtask_retries"]
    out = df[cols].to_dict("records")
    for r, plan, log in zip(out, df["plan_text"], df["cycle_log"]):
        r.update(plan=plan, plans=[c["plan"] for c in log])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="vlm2vla", help="a shipped planning policy or a run folder")
    ap.add_argument("--episodes", type=int, default=18, help="episodes per batch size (spread over the tasks)")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 6, 18])
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument(
        "--greedy-steps", type=int, default=40, help="step budget of the greedy agreement check (6 episodes)"
    )
    ap.add_argument("--data", action="store_true", help="write figures/data/05_batched_eval.csv")
    args = ap.parse_args(argv)

    run = closed_loop.policy_run(args.policy)
    make = functools.partial(
        closed_loop.make_policy, "hierarchical", run=str(run), constrained=True, verifier=OracleVerifier()
    )
    weight = sum(closed_loop.trials_for(t, 1) for t in TASKS)  # the multilingual task counts three times
    trials = max(1, args.episodes // weight)
    print(
        f"policy {run.name}: {trials * weight} episodes per setting ({trials} trial(s) per task, x3 multilingual) on {', '.join(TASKS)}",
        flush=True,
    )

    sampled, suites = closed_loop.lockstep_speed(
        make(), TASKS, trials, args.seed, args.batch_sizes, name="VLM2VLA (paper sampling)"
    )
    big = max(args.batch_sizes)
    # greedy: the rows must be identical; checked on shorter episodes (the first --greedy-steps steps)
    greedy, gsuites = closed_loop.lockstep_speed(
        make(sampling=GREEDY), TASKS, 1, args.seed, [1, big], name="VLM2VLA (greedy)", max_steps=args.greedy_steps
    )
    same = rows_key(gsuites[1]) == rows_key(gsuites[big])
    table = pd.concat([sampled, greedy], ignore_index=True)
    table["greedy_rows_identical"] = same
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    best = sampled.sort_values("speedup").iloc[-1]
    print(
        f"\nspeed-up, paper sampling: {best.speedup:.2f}x at batch {int(best.batch_size)} "
        f"({best.episodes_per_s:.2f} vs {sampled.episodes_per_s.iloc[0]:.2f} episodes/s)"
    )
    print(
        f"greedy ({len(gsuites[1])} episodes of {args.greedy_steps} steps): {greedy.speedup.iloc[-1]:.2f}x at batch {big}; "
        f"rows identical to one at a time: {same}"
    )
    a, b = suites[args.batch_sizes[0]], suites[big]
    print(
        f"paper sampling: success {int(a.success.sum())}/{len(a)} one at a time, {int(b.success.sum())}/{len(b)} in lockstep; "
        f"partial credit {a.score.mean():.3f} vs {b.score.mean():.3f}"
    )
    print(f"peak resident memory of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    if args.data:
        out = ROOT / "figures" / "data" / "05_batched_eval.csv"
        table.to_csv(out, index=False)
        print(f"written: {out}")


if __name__ == "__main__":
    main()
