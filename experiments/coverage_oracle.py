"""Is the base's unfamiliarity with D_lan's language what keeps a low-rate LoRA from learning the chunks?

An oracle for one stage, the base: the shipped micro base is pretrained ``--steps`` more steps on its
own corpus, and, in the ``oracle`` arm, on 16,000 'Continue the text' items cut from D_lan's own
prompts and targets (subtask, motion and action rows of the shipped policies' 512 demonstrations;
``world.continuation_items``). That text may never be part of the mini-internet, so this base is a
diagnostic, never shipped. The ``control`` arm continues on the corpus alone. The ``web`` arm is the
shippable form of the lever: the corpus plus ``--items`` continuations of ``world.web_texts`` (general
prose in the prompts' words; ``PretrainConfig.web_items``), never D_lan's text. Each base is then
fine-tuned with the shipped VLM2VLA recipe (LoRA, language, lr 3e-4) and scored: MiniBench (kept,
against the continued base and against the shipped one), and the teacher-forced chunks by kind of
step against the blind baseline (``diagnose.chunk_breakdown``) on the diagnostic's 24 held-out
episodes. It prints both tables and writes them under ``--root/<arm>``.

Usage (about 80 minutes per arm here; resumable: run it again after an interruption):
  python experiments/coverage_oracle.py --arm oracle
  python experiments/coverage_oracle.py --arm control
  python experiments/coverage_oracle.py --arm web
  python experiments/coverage_oracle.py --arm web --stage-repeats 3   # the same base, the policy's rows 3 times
  python experiments/coverage_oracle.py --arm oracle --smoke   # a few steps of each stage (minutes)
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

IN_DISTRIBUTION = ("pick_up_carrot", "carrot_on_plate", "eggplant_in_pan_then_fish")


def oracle_texts(dlan) -> list[str]:
    """The distinct prompt and target texts of D_lan's subtask, motion and action rows (language)."""
    from vlm2vla_lab.data.sft import build_examples, completion_text, prompt_text

    rows = build_examples(dlan, pil=False, kinds=("subtask", "motion", "action"))
    return sorted({t for r in rows for t in (prompt_text(r), completion_text(r))})


def write_figure_tables(arm: str, chunks, long, data_dir: Path = Path("figures/data")):
    """The committed tables ``05_coverage_<arm>_chunks.csv`` and ``..._minibench.csv`` (``arm``: the
    output folder's name, e.g. ``oracle``, ``web``, ``web_stages3``): this arm's chunks by kind of step
    beside the shipped policy's (from its committed diagnostic items) and the blind baseline; MiniBench
    of the continued base and its policy beside the shipped base, with what the policy keeps of each."""
    import pandas as pd

    from vlm2vla_lab.evaluation.diagnose import chunk_breakdown

    shipped = chunk_breakdown(pd.read_csv(data_dir / "05_policy_diagnostic_items.csv"))
    table = (
        shipped[["step", "n", "expert_cm", "blind_error_cm", "error_cm", "cosine"]]
        .rename(columns={"error_cm": "shipped_error_cm", "cosine": "shipped_cosine"})
        .merge(
            chunks[["step", "error_cm", "cosine"]].rename(
                columns={"error_cm": f"{arm}_base_error_cm", "cosine": f"{arm}_base_cosine"}
            ),
            on="step",
        )
    )
    table.to_csv(data_dir / f"05_coverage_{arm}_chunks.csv", index=False)
    scores = long.pivot_table(index="model", columns="category", values="accuracy", sort=False) * 100
    scores = scores.rename(index={"continued base": f"continued ({arm}) base", arm: f"{arm}-base policy (LoRA 3e-4)"})
    policy, base = scores.loc[f"{arm}-base policy (LoRA 3e-4)"], scores.loc[f"continued ({arm}) base"]
    scores.loc["policy kept (% of shipped base)"] = 100 * policy / scores.loc["shipped base"]
    scores.loc["policy kept (% of continued base)"] = 100 * policy / base
    scores.round(2).to_csv(data_dir / f"05_coverage_{arm}_minibench.csv")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arm", choices=("oracle", "control", "web"), required=True)
    ap.add_argument("--steps", type=int, default=1500, help="further pretraining steps of the shipped base")
    ap.add_argument(
        "--items",
        type=int,
        default=16000,
        help="continuation items of the oracle arm (D_lan text) or of the web arm (web texts)",
    )
    ap.add_argument(
        "--stage-repeats",
        type=int,
        default=1,
        help="the policy's own rows (subtask, motion, action) this many times per epoch (PolicyRecipe.stage_repeats)",
    )
    ap.add_argument("--root", default="runs/cov")
    ap.add_argument("--smoke", action="store_true", help="a few steps of each stage, one episode per task")
    ap.add_argument(
        "--figures", action="store_true", help="also write figures/data/05_coverage_<arm>_*.csv (the committed tables)"
    )
    args = ap.parse_args()

    import pandas as pd

    from vlm2vla_lab.evaluation.diagnose import policy_diagnostic
    from vlm2vla_lab.evaluation.vqa import policy_retention
    from vlm2vla_lab.models.loader import load
    from vlm2vla_lab.models.world import continuation_items, render_scenes
    from vlm2vla_lab.pretraining import pretrain as P
    from vlm2vla_lab.training.finetune import finetune
    from vlm2vla_lab.training.recipes import POLICY_RECIPES, simulated_dlan

    root = Path(args.root + ("_smoke" if args.smoke else ""))
    cfg = replace(
        P.PRESETS["paper"],
        name=f"cont_{args.arm}",
        steps=args.steps,
        warmup_steps=100,
        vision_steps=0,
        freeze_vision_steps=10**9,
        phases=(),
        eval_every=args.steps,
        checkpoint_every=250,
        out_root=str(root),
        web_items=args.items if args.arm == "web" else 0,
    )
    if args.smoke:
        cfg = replace(cfg, steps=4, eval_every=4, checkpoint_every=2, log_every=2, eval_items=20)
    rec = replace(POLICY_RECIPES["vlm2vla"], stage_repeats=args.stage_repeats)
    dlan = simulated_dlan(
        rec.n_demos, rec.seed, out_dir=f"runs/policies/demos_n{rec.n_demos}_s{rec.seed}", image_size=rec.image_size
    )
    extra = []
    if args.arm == "oracle":
        scenes = render_scenes(range(cfg.n_scenes), 64)
        extra = continuation_items(oracle_texts(dlan), 200 if args.smoke else args.items, scenes, seed=7)
    if args.arm == "web" and args.smoke:
        cfg = replace(cfg, web_items=200)
    shipped_base = load("micro")
    run = P.pretrain(cfg, seed=0, model=shipped_base[0], processor=shipped_base[1], extra_items=extra)
    shipped_dir = os.environ.get("VLM2VLA_MICRO")
    os.environ["VLM2VLA_MICRO"] = str(run / "final")  # 'micro' is now the continued base
    train_cfg = replace(rec.config(), max_steps=3) if args.smoke else rec.config()
    out = root / (args.arm + (f"_stages{args.stage_repeats}" if args.stage_repeats != 1 else ""))
    policy = finetune(
        "micro", dlan, rec.method, rec.representation, train_cfg, rec.seed, out_dir=out / "policy", lr=rec.lr
    )
    _, long = policy_retention({out.name: str(policy)}, merge=True)
    # the run records its base as 'micro': the diagnostic must load it while 'micro' is the continued base
    diag = policy_diagnostic(
        policy, tasks=IN_DISTRIBUTION, episodes=1 if args.smoke else 8, rungs=(), work_dir=out / "teacher_forced"
    )
    if shipped_dir is None:
        os.environ.pop("VLM2VLA_MICRO")
    else:
        os.environ["VLM2VLA_MICRO"] = shipped_dir
    from vlm2vla_lab.evaluation.vqa import minibench_scores

    shipped = minibench_scores({"shipped base": lambda: load("micro")}, progress=False)
    long = pd.concat([long.replace({"model": {"base": "continued base"}}), shipped], ignore_index=True)
    long.to_csv(out / "minibench.csv", index=False)
    diag.items.to_csv(out / "teacher_forced_items.csv", index=False)
    chunks = diag.chunks_by_step()
    chunks.to_csv(out / "chunks_by_step.csv", index=False)
    scores = long.pivot_table(index="model", columns="category", values="accuracy", sort=False) * 100
    print(scores.round(1).to_string())
    print(chunks.round(2).to_string(index=False))
    print(diag.table.round(2).to_string(index=False))
    if args.figures:
        write_figure_tables(out.name, chunks, long)
    (out / "summary.json").write_text(
        json.dumps(
            {
                "arm": args.arm,
                "pretrain_run": str(run),
                "policy": str(policy),
                "minibench_overall": scores["overall"].round(2).to_dict(),
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
