"""The ``vlm2vla-lab`` command line; every subcommand calls a library function.

Errors: a bad argument or an input the library refuses (``errors.UserInputError``, a missing file
or model) is reported in one line, ``vlm2vla-lab <command>: error: <what is wrong and what is
allowed>``, with exit status 2, before any work is done where the arguments alone show it.
Anything else is a bug and keeps its traceback; ``--debug`` shows the traceback of every error.
A Ctrl-C exits with status 130; the long jobs resume when the same command is run again.
"""

from __future__ import annotations

import os
import sys
import traceback
from pathlib import Path
from typing import Optional

import typer

from .core.actions import REPRESENTATIONS
from .core.errors import UserInputError

app = typer.Typer(
    help="vlm2vla-lab: reproduce VLM2VLA (actions as language) on a laptop.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

PRESETS = ("quick", "teach", "paper")
TASK_CHOICES = (
    "training",
    "pick_up_carrot",
    "carrot_on_plate",
    "eggplant_in_pan_then_fish",
    "pick_up_carrot_multilingual",
    "item_above_picture",
)
#: the in-distribution evaluation tasks (sim.tasks.ID_TASKS; not imported here: it loads the simulator)
ID_TASKS = TASK_CHOICES[1:4]
#: Exceptions that mean the input, not the program, is wrong: one line, exit status 2.
USER_ERRORS = (UserInputError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)
# typer vendors its own click: its usage errors are found through a public exception's bases
_UsageError = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "UsageError")


def _choice(*choices: str):
    """A typer callback that accepts only ``choices`` (for one value or a list of them)."""

    def check(value):
        for v in value if isinstance(value, (list, tuple)) else [value]:
            if v is not None and v not in choices:
                raise typer.BadParameter(f"{v!r} is not one of {', '.join(choices)}")
        return value

    return check


def _positive(value):
    if value is not None and not value > 0:
        raise typer.BadParameter(f"{value!r} is not a positive number")
    return value


_preset = typer.Option("teach", help="quick | teach | paper", callback=_choice(*PRESETS))
_seed = typer.Option(0, min=0, help="random seed (an integer >= 0)")
PRETRAIN_PRESETS = ("quick", "teach", "paper", "localise", "stem", "pool", "grasp", "reach", "reach_long")
_pretrain_preset = typer.Option(
    "teach",
    help=" | ".join(PRETRAIN_PRESETS)
    + " (localise, stem, pool, grasp, reach, reach_long: candidate next bases, 4 px patches or a convolutional stem)",
    callback=_choice(*PRETRAIN_PRESETS),
)


def _version(value: bool):
    if value:
        from . import __version__

        typer.echo(f"vlm2vla-lab {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="show the full traceback of any error"),
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="print the version and exit"
    ),
):
    """vlm2vla-lab: reproduce VLM2VLA (actions as language) on a laptop."""


def _need(path: Path, what: str, kind: str = "any") -> Path:
    """``path`` (with ``~`` expanded) if it exists as ``kind`` ('file', 'dir' or 'any'), else a one-line error."""
    path = Path(path).expanduser()
    if not path.exists() or (kind == "dir" and not path.is_dir()) or (kind == "file" and not path.is_file()):
        raise UserInputError(
            f"{what} {path} does not exist"
            + ("" if kind == "any" else f" as a {'folder' if kind == 'dir' else 'file'}")
        )
    return path


def _writable(path: Path, folder: bool = False) -> Path:
    """``path`` once its folder (or, with ``folder``, itself) exists; a one-line error if it cannot be made."""
    path = Path(path).expanduser()
    try:
        (path if folder else path.parent).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserInputError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


def _need_dlan(path: Path) -> Path:
    path = _need(path, "the D_lan folder", "dir")
    if not any((path / "data").glob("shard-*.parquet")):
        raise UserInputError(
            f"{path} holds no D_lan shards (data/shard-*.parquet); write them with 'vlm2vla-lab relabel'"
        )
    return path


def _load_input(path: Path):
    from .data.trajectories import bridge_folders, load_trajectories

    path = _need(path, "the trajectory source")
    if path.is_dir() and any(path.rglob("policy_out.pkl")):
        return bridge_folders(path)  # read lazily: finished ones are skipped unread, broken ones recorded
    if path.is_dir() and not any(path.glob("*.parquet")):
        raise UserInputError(
            f"{path} holds neither trajectory parquet files nor Bridge V2 raw folders (policy_out.pkl)"
        )
    return load_trajectories(path)


@app.command()
def samples(
    out: Path = typer.Argument(..., help="parquet file to write"),
    n: int = typer.Option(8, min=1),
    seed: int = _seed,
    image_size: int = typer.Option(64, min=8, max=512),
):
    """Write N synthetic demonstrations (seeds SEED, SEED+1, ...) as a trajectory parquet file."""
    from .data.synthetic import SyntheticConfig, synthetic_trajectories
    from .data.trajectories import save_trajectories

    out = _writable(out)
    path = save_trajectories(synthetic_trajectories(n, seed, SyntheticConfig(image_size=image_size)), out)
    typer.echo(f"wrote {n} trajectories to {path}")


@app.command()
def demos(
    out_dir: Path = typer.Argument(..., help="folder for the parquet shards (resumes if it exists)"),
    task: list[str] = typer.Option(
        ["training"], help="task name(s): training, or one of the paper's five", callback=_choice(*TASK_CHOICES)
    ),
    n: int = typer.Option(100, min=1, help="episodes per task"),
    seed: int = _seed,
    image_size: int = typer.Option(64, min=8, max=512, help="camera resolution in pixels (the policies see 64)"),
    shard_size: int = typer.Option(100, min=1, help="episodes per parquet shard"),
):
    """Record scripted expert demonstrations in the MuJoCo mini-kitchen (episode i uses seed SEED+i)."""
    from .sim import generate_demonstrations

    paths = generate_demonstrations(
        task, n=n, seed=seed, out_dir=_writable(out_dir, folder=True), image_size=image_size, shard_size=shard_size
    )
    typer.echo(f"{len(paths)} shard(s) in {out_dir}")


@app.command()
def relabel(
    source: Path = typer.Argument(
        ..., help="a trajectory parquet file/folder, or a folder of Bridge V2 raw trajectories"
    ),
    out_dir: Path = typer.Argument(..., help="D_lan output folder (resumes if it exists)"),
    annotator: str = typer.Option("rule", help="'rule' (offline) or 'gemini' (needs google-genai and GEMINI_API_KEY)"),
    model: str = typer.Option("gemini-2.5-flash", help="Gemini model for --annotator gemini"),
    shard_size: int = typer.Option(64, min=1, help="annotated trajectories per parquet shard"),
    retry_failed: bool = False,
):
    """Annotate trajectories into D_lan (App. A.1), resumably."""
    from .data import annotators
    from .data import relabel as rl

    if annotator == "rule":
        ann = annotators.RuleAnnotator()
    elif annotator == "gemini":
        ann = annotators.LLMAnnotator(annotators.GoogleGenAIBackend(model=model), name=f"gemini:{model}")
    else:
        raise typer.BadParameter(f"unknown annotator {annotator!r}; use 'rule' or 'gemini'", param_hint="'--annotator'")
    trajs = _load_input(source)
    report = rl.relabel(
        trajs, ann, _writable(out_dir, folder=True), shard_size=shard_size, retry_failed=retry_failed, total=len(trajs)
    )
    typer.echo(str(report))
    for tid, reason in list(report.failures.items())[:10]:
        typer.echo(f"  failed {tid}: {reason}")


@app.command()
def sft(
    dlan_dir: Path = typer.Argument(..., help="D_lan folder written by 'relabel'"),
    out: Path = typer.Argument(..., help="parquet file for the SFT rows"),
    representation: str = typer.Option("language", help="'language' or 'tokens'", callback=_choice(*REPRESENTATIONS)),
    seed: int = _seed,
):
    """Build the SFT examples of Eq. (1) plus App. A.2's augmentations from D_lan."""
    from .core.storage import atomic_path
    from .data.relabel import load_dlan
    from .data.sft import build_examples, examples_to_dataset

    dlan_dir, out = _need_dlan(dlan_dir), _writable(out)
    rows = build_examples(load_dlan(dlan_dir), representation=representation, seed=seed)
    with atomic_path(out) as tmp:
        examples_to_dataset(rows).to_parquet(str(tmp))
    typer.echo(f"wrote {len(rows)} SFT rows to {out}")


@app.command("build-micro")
def build_micro(out_dir: Optional[Path] = typer.Argument(None, help="default: data_samples/micro"), seed: int = _seed):
    """Train the micro tokenizer and write a randomly initialised micro VLM checkpoint."""
    from .models.micro import build_micro_checkpoint

    typer.echo(f"wrote {build_micro_checkpoint(out_dir, seed=seed)}")


@app.command("pretrain")
def pretrain_cmd(
    preset: str = _pretrain_preset,
    seed: int = _seed,
    ship: Optional[Path] = typer.Option(None, help="copy the finished model here (e.g. data_samples/micro_base)"),
    stage1: Optional[Path] = typer.Option(
        None,
        help="start from this finished stage-1 run folder made with the same preset and seed "
        "(e.g. runs/stage1/micro_base_grasp_s0, from experiments/stage1_gate.py) instead of running stage 1",
    ),
):
    """Pretrain the micro VLM on the mini-internet (resumes an interrupted run)."""
    from .pretraining.pretrain import pretrain, ship_base

    run = pretrain(preset, seed=seed, stage1=_need(stage1, "the stage-1 run folder", "dir") if stage1 else None)
    if ship:
        typer.echo(f"shipped {ship_base(run, ship)}")


def _names(text: str, known: tuple, option: str) -> tuple:
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in names if x not in known]
    if bad or not names:
        raise typer.BadParameter(
            f"{', '.join(bad) or 'nothing'} given; use a comma-separated list of {', '.join(known)}",
            param_hint=f"'{option}'",
        )
    return names


@app.command("ladder")
def ladder_cmd(
    families: str = typer.Option("presence,left_of", help="comma-separated: presence, left_of"),
    rungs: str = typer.Option("text,oracle,tower,pixels", help="comma-separated rungs"),
    steps: int = typer.Option(600, min=1),
    eval_every: int = typer.Option(100, min=1),
    seed: int = _seed,
    threads: Optional[int] = typer.Option(None, min=1),
    tower: str = typer.Option(
        "micro", help="model (or a run's vision_stage.pt) whose vision tower the 'tower' rung uses"
    ),
    out: Path = typer.Option(
        Path("runs/ladder.csv"),
        help="CSV of the results (the shipped run, notebook 00's, is data_samples/ladder.csv: pass it to remake that)",
    ),
):
    """The diagnostic ladder: can a fresh language model bind question words to (text | oracle |
    tower | pixel) image tokens? Writes one row per rung, step and family."""
    from .core.storage import atomic_path
    from .models.loader import load, resolve
    from .pretraining.ladder import FAMILIES, RUNGS, diagnostic_ladder

    out = _writable(out)
    rung_list = _names(rungs, RUNGS, "--rungs")
    family_list = _names(families, FAMILIES, "--families")
    tower_model = None
    if "tower" in rung_list:
        if tower.endswith(".pt"):  # a pretraining run's stage-1 checkpoint (runs/pretrain/<run>/vision_stage.pt)
            import torch

            tower_model, _ = load("micro-untrained")
            tower_model.load_state_dict(
                torch.load(_need(Path(tower), "the vision-stage checkpoint", "file"), weights_only=False)["model"]
            )
        else:
            resolve(tower)
            tower_model = load(tower)[0]
    df = diagnostic_ladder(
        rung_list, family_list, steps=steps, eval_every=eval_every, seed=seed, tower=tower_model, threads=threads
    )
    with atomic_path(out) as tmp:
        df.to_csv(tmp, index=False)
    typer.echo(df.pivot_table(index=["rung", "step"], columns="family", values="accuracy").to_string())
    typer.echo(f"wrote {out}")


@app.command("eval-vqa")
def eval_vqa(
    model: str = typer.Argument("micro", help="micro, micro-untrained, smollm2-135m, a folder or a hub id"),
    limit: Optional[int] = typer.Option(None, min=1, help="evaluate this many items (spread over all categories)"),
    out: Optional[Path] = typer.Option(None, help="also write the table as CSV"),
):
    """MiniBench accuracy per category beside the majority, blank-image and untrained baselines."""
    from .models.loader import resolve
    from .pretraining.minibench import minibench_report

    resolve(model)  # an unknown name fails here, before any work
    out = _writable(out) if out else None
    table = minibench_report(model, limit=limit)
    formats = [".0f" if col == "n" else ".3f" for col in ["", *table.columns]]  # the index first; n is a count
    typer.echo(table.to_markdown(floatfmt=formats))
    if out:
        from .core.storage import atomic_path

        with atomic_path(out) as tmp:
            table.to_csv(tmp)


@app.command()
def retention(
    policy: list[str] = typer.Argument(
        ..., help="shipped policy names (data_samples/policies/) or fine-tuning run folders"
    ),
    base: str = typer.Option("micro", help="the base model the policies were fine-tuned from"),
    out: Optional[Path] = typer.Option(None, help="also write the scores (model, category, accuracy, n) as CSV"),
):
    """MiniBench accuracy per category of deployed policies beside their base, and the share of the
    base's score each keeps (Table 1's retention)."""
    from .evaluation.closed_loop import policy_run
    from .evaluation.vqa import policy_retention

    runs = {p: policy_run(p) for p in policy}
    out = _writable(out) if out else None
    table, long = policy_retention(runs, base=base, progress=True)
    typer.echo("MiniBench accuracy [%]:\n" + table.scores.round(1).to_markdown())
    typer.echo("\nretention (score / base score):\n" + table.retention.round(3).to_markdown())
    if out:
        from .core.storage import atomic_path

        with atomic_path(out) as tmp:
            long.to_csv(tmp, index=False)


@app.command()
def finetune(
    dlan_dir: Path = typer.Argument(..., help="D_lan folder written by 'relabel'"),
    base: str = typer.Option(
        "micro", help="micro, smollm2-135m, a Gemma-3 folder or hub id (local files only offline)"
    ),
    method: str = typer.Option("lora", help="'lora' or 'full'", callback=_choice("lora", "full")),
    representation: str = typer.Option("language", help="'language' or 'tokens'", callback=_choice(*REPRESENTATIONS)),
    preset: str = _preset,
    seed: int = _seed,
    lr: Optional[float] = typer.Option(
        None, callback=_positive, help="learning rate > 0 (default: the preset's for this method)"
    ),
    out_dir: Optional[Path] = typer.Option(
        None, help="run folder (default runs/finetune/<base>_<method>_<repr>_<preset>_s<seed>)"
    ),
):
    """Fine-tune a VLM into a VLA on D_lan (resumes an interrupted run); see also accelerate_zero2.yaml."""
    from .models.loader import resolve
    from .training.finetune import finetune as run

    dlan_dir = _need_dlan(dlan_dir)
    resolve(base)
    out_dir = _writable(out_dir, folder=True) if out_dir else None
    from .training.runs import main_process

    folder = run(base, str(dlan_dir), method, representation, preset, seed, out_dir=out_dir, lr=lr)
    if main_process():  # under accelerate launch every process runs this command; one reports
        typer.echo(f"run folder: {folder}")


@app.command()
def policies(
    name: list[str] = typer.Option(
        None, help="which shipped policies to train (default: all of training.recipes.POLICY_RECIPES)"
    ),
    root: Path = typer.Option(Path("runs/policies"), help="working folder: demonstrations and run folders (resumable)"),
    ship: Optional[Path] = typer.Option(
        None, help="where to copy the finished policies (make policies: data_samples/policies; default: nowhere)"
    ),
):
    """Train every policy notebook 05 evaluates from nothing (demonstrations, relabeling, fine-tuning;
    hours on a CPU, resumable); with --ship, copy each to SHIP/<name> (``make policies`` ships them to
    data_samples/policies, the folder notebook 05 reads)."""
    from .training.recipes import POLICY_RECIPES, ship_run, train_policy

    names = list(name or POLICY_RECIPES)
    for n in names:
        if n not in POLICY_RECIPES:
            raise UserInputError(f"unknown policy {n!r}; known: {', '.join(POLICY_RECIPES)}")
    root = _writable(root, folder=True)
    for n in names:
        typer.echo(f"== {n}: {POLICY_RECIPES[n]}")
        run = train_policy(n, root)
        if ship and str(ship):
            typer.echo(f"   shipped to {ship_run(run, _writable(Path(ship) / n))}")


@app.command()
def tradeoff(
    name: str = typer.Option(
        "vlm2vla", help="the policy recipe (training.recipes.POLICY_RECIPES) whose learning rate is varied"
    ),
    lr: list[float] = typer.Option([3e-3, 3e-4, 1e-4], help="learning rates, one trade-off point each"),
    root: Path = typer.Option(Path("runs/policies"), help="working folder: demonstrations and run folders (resumable)"),
    trials: int = typer.Option(30, min=1, help="closed-loop episodes per in-distribution task"),
    seed: int = typer.Option(1000, min=0, help="first episode seed (1000+: seen by no tuning)"),
    task: list[str] = typer.Option(
        list(ID_TASKS), help="the tasks whose success is pooled", callback=_choice(*TASK_CHOICES[1:])
    ),
    out: Path = typer.Option(
        Path("runs/tradeoff.csv"),
        help="the points (CSV): setting, retention, success, Wilson interval (notebook 04's are "
        "figures/data/04_tradeoff.csv: pass it to add to them)",
    ),
):
    """The retention-success trade-off of a policy recipe over learning rates: trains each setting
    (resumable), scores it on MiniBench and in closed loop, writes one row per setting and names
    the one the stated rule picks (evaluation.tradeoff.choose_setting). Rows already in OUT for other rates
    are kept, so `--lr R` adds one point without retraining the others."""
    import pandas as pd

    from .evaluation.tradeoff import RETENTION_BAR, choose_setting, tradeoff_point
    from .training.recipes import train_policy

    out = _writable(out)
    earlier = (
        pd.read_csv(out) if out.exists() else None
    )  # its points for other rates stay (the figure shows every setting tried)
    if earlier is not None and "lr" not in earlier.columns:  # said before hours of training, not after
        raise typer.BadParameter(
            f"{out} is not a trade-off table (no 'lr' column); pass another --out", param_hint="--out"
        )
    points = []
    for rate in lr:
        run = train_policy(name, _writable(root, folder=True), lr=rate)
        typer.echo(f"== {run.name}: scoring")
        points.append({"lr": rate, **tradeoff_point(run.name, run, task, trials, seed, out_dir=root / "tradeoff")})
    points = pd.DataFrame(points)
    if earlier is not None:
        from .evaluation.tradeoff import merge_points

        points = merge_points(earlier, points)
    from .core.storage import atomic_path

    with atomic_path(out) as tmp:
        points.to_csv(tmp, index=False)
    with pd.option_context("display.width", 160, "display.precision", 3):
        typer.echo(points.to_string(index=False))
    typer.echo(
        f"chosen (keeps >= {RETENTION_BAR['overall']:.0%} overall and >= {RETENTION_BAR['category']:.0%} per category, then most success; "
        f"else the most retention): {choose_setting(points)}"
    )


@app.command()
def evaluate(
    policy: str = typer.Argument(
        ..., help="expert, random, a shipped policy's name (data_samples/policies/) or a fine-tuning run folder"
    ),
    task: list[str] = typer.Option(list(ID_TASKS), help="evaluation task(s)", callback=_choice(*TASK_CHOICES[1:])),
    trials: int = typer.Option(30, min=1, help="episodes per task (x3 for the multilingual task)"),
    seed: int = typer.Option(
        1000, min=0, help="first episode seed (episode i is seeded SEED + i); 1000+ are seeds no tuning saw"
    ),
    out: Optional[Path] = typer.Option(
        None, help="episode rows, JSON lines (resumes; default runs/evaluate/<policy>_s<seed>.jsonl)"
    ),
    kind: Optional[str] = typer.Option(
        None,
        help="hierarchical | reactive (default: what the run was trained for)",
        callback=_choice("hierarchical", "reactive"),
    ),
    unconstrained: bool = typer.Option(
        False, help="decode freely (default: grammar-constrained chunks and subtask lists)"
    ),
    image_size: int = typer.Option(64, min=8, max=512, help="camera resolution the policy was trained at"),
    max_steps: Optional[int] = typer.Option(None, min=1, help="step budget per episode (default: each task's own)"),
    batch_size: int = typer.Option(
        16, min=1, help="episodes stepped in lockstep, their generations batched (1: one at a time)"
    ),
):
    """Closed-loop success of one policy: writes the episode rows and prints the success table (95%
    Wilson intervals) and its breakdown by start layout."""
    import pandas as pd

    from .evaluation.closed_loop import resolve_policy, run_suite
    from .evaluation.tables import layout_table, success_table

    name, factory = resolve_policy(policy, kind=kind, constrained=not unconstrained)
    out = _writable(out or Path("runs") / "evaluate" / f"{name}_s{seed}.jsonl")
    rows = run_suite(
        {name: factory},
        task,
        trials=trials,
        seed=seed,
        out=out,
        image_size=image_size,
        max_steps=max_steps,
        batch_size=batch_size,
    )
    with pd.option_context("display.width", 160, "display.precision", 2):
        typer.echo(success_table(rows).drop(columns=["policy"]).to_string(index=False))
        typer.echo("\nby start layout:")
        typer.echo(layout_table(rows).drop(columns=["policy", "ci_low", "ci_high"]).to_string(index=False))
    typer.echo(f"episode rows: {out}")


@app.command()
def transfer(
    policy: list[str] = typer.Argument(None, help="planning policies: shipped names or run folders (default: vlm2vla)"),
    task: list[str] = typer.Option(
        ["pick_up_carrot_multilingual", "item_above_picture"],
        help="out-of-distribution task(s)",
        callback=_choice("pick_up_carrot_multilingual", "item_above_picture"),
    ),
    trials: int = typer.Option(30, min=1, help="trials per task (x3 for the multilingual task)"),
    seed: int = typer.Option(
        0, min=0, help="first episode seed (episode i is seeded SEED + i, as notebook 05's suite)"
    ),
    out_dir: Path = typer.Option(
        Path("runs/transfer"), help="where the ladder and the decomposition sweep are written (CSV)"
    ),
    max_steps: Optional[int] = typer.Option(None, min=1, help="step budget per episode (default: each task's own)"),
    batch_size: int = typer.Option(16, min=1, help="episodes stepped in lockstep"),
):
    """The transfer ladder of the out-of-distribution tasks: does the base know what the task needs,
    does the policy keep it, does its subtask list name the right object (at T = 1.0, 0.5 and greedy),
    and does it act given a correct decomposition, and as deployed."""
    import pandas as pd

    from .evaluation.closed_loop import policy_run
    from .evaluation.transfer import decomposition_sweep, ladder_verdict, transfer_ladder

    names = list(policy or ["vlm2vla"])
    runs = {n: policy_run(n, extra=()) for n in names}
    out_dir = _writable(out_dir, folder=True)
    ladder = transfer_ladder(runs, task, trials=trials, seed=seed, max_steps=max_steps, batch_size=batch_size)
    sweep = pd.concat([decomposition_sweep(r, task, trials, seed, name=n) for n, r in runs.items()], ignore_index=True)
    ladder.to_csv(out_dir / "transfer_ladder.csv", index=False)
    sweep.to_csv(out_dir / "decomposition_sweep.csv", index=False)
    with pd.option_context("display.width", 200, "display.precision", 2):
        typer.echo(
            ladder.pivot_table(index=["task", "policy"], columns="stage", values="rate", sort=False)
            .reindex(columns=list(dict.fromkeys(ladder.stage)))
            .to_string()
        )
        typer.echo("\ndecomposition by subtask temperature:")
        typer.echo(
            sweep[["task", "policy", "setting", "n", "decomposed", "rate", "well_formed"]].to_string(index=False)
        )
    typer.echo(
        "chain breaks at: " + "; ".join(f"{t} / {p}: {s or 'holds'}" for (t, p), s in ladder_verdict(ladder).items())
    )
    typer.echo(f"written: {out_dir / 'transfer_ladder.csv'}, {out_dir / 'decomposition_sweep.csv'}")


@app.command()
def diagnose(
    run: Path = typer.Argument(
        ..., help="a fine-tuning run folder of a hierarchical policy (or a shipped policy's name)"
    ),
    task: list[str] = typer.Option(
        list(TASK_CHOICES[1:]), help="evaluation task(s)", callback=_choice(*TASK_CHOICES[1:])
    ),
    episodes: int = typer.Option(8, min=1, help="held-out episodes per task"),
    seed: Optional[int] = typer.Option(
        None, min=0, help="first episode seed (default 5000: seen by no training and no evaluation)"
    ),
    out_dir: Path = typer.Option(Path("runs/diagnose"), help="where the table, items and episodes are written (CSV)"),
    unconstrained: bool = typer.Option(
        False, help="decode freely (default: grammar-constrained, as notebook 05 deploys it)"
    ),
    image_size: int = typer.Option(64, min=8, max=512, help="camera resolution the policy was trained at"),
    max_steps: Optional[int] = typer.Option(None, min=1, help="step budget per episode (default: each task's own)"),
):
    """Which stage limits the policy: teacher-forced accuracy per stage on held-out expert states, and
    closed-loop success with oracle subtasks, oracle plans and oracle chunks swapped in."""
    import pandas as pd

    from .evaluation.diagnose import DIAGNOSTIC_SEED, policy_diagnostic
    from .training.recipes import shipped_policies

    shipped = shipped_policies()
    folder = shipped.get(str(run)) or _need(run, "the run folder", "dir")
    out_dir = _writable(out_dir, folder=True)
    result = policy_diagnostic(
        folder,
        task,
        episodes,
        DIAGNOSTIC_SEED if seed is None else seed,
        image_size,
        constrained=not unconstrained,
        max_steps=max_steps,
        work_dir=out_dir / "work",
    )
    paths = result.save(out_dir)
    with pd.option_context("display.width", 200, "display.precision", 2, "display.max_columns", 30):
        typer.echo(result.table.set_index("task").T.to_string())
    typer.echo("limiting stage: " + "; ".join(f"{t}: {s}" for t, s in result.verdict.items()))
    typer.echo(f"written: {', '.join(str(p) for p in paths)}")


@app.command("probe-vision")
def probe_vision(
    model: str = typer.Option("micro", help="a base VLM (name or folder) whose frozen image features are probed"),
    episodes: int = typer.Option(3000, min=2, help="probe scenes to try (those with a carrot are kept)"),
    seed: Optional[int] = typer.Option(
        None, min=0, help="first scene seed (default 7000: seen by no training and no evaluation)"
    ),
    reader_epochs: int = typer.Option(
        30, min=0, help="epochs of the transformer reader of the tokens (0: leave it out)"
    ),
    cnn_epochs: int = typer.Option(20, min=0, help="epochs of the pixel CNN reference (0: leave it out)"),
    tower_epochs: int = typer.Option(
        0, min=0, help="epochs of the base's vision tower trained end to end on the target (0: leave it out)"
    ),
    out: Path = typer.Option(Path("runs/vision_probe.csv"), help="the table (CSV)"),
):
    """Can the image tokens a policy reads locate the gripper and the carrot? Readers of the frozen
    tokens (linear, two transformer layers; optionally the tower trained end to end) against the mean
    and a small CNN on the same pixels (cm, held-out scenes)."""
    import pandas as pd

    from .core.storage import atomic_path
    from .pretraining.vision_probe import VISION_PROBE_SEED, probe_verdict, vision_probe

    out = _writable(out)
    table = vision_probe(
        model,
        episodes,
        VISION_PROBE_SEED if seed is None else seed,
        reader_epochs=reader_epochs,
        cnn_epochs=cnn_epochs,
        tower_epochs=tower_epochs,
    )
    with atomic_path(out) as tmp:
        table.to_csv(tmp, index=False)
    with pd.option_context("display.width", 160, "display.precision", 2):
        typer.echo(table.drop(columns=["ridge_alpha"]).to_string(index=False))
    typer.echo(probe_verdict(table))
    typer.echo(f"written: {out}")


@app.command()
def figures(
    preset: str = _preset,
    root: Path = typer.Option(Path("."), help="the project folder (it holds notebooks/)"),
    only: Optional[str] = typer.Option(None, help="run only the notebooks whose file name contains this"),
    out_dir: Path = typer.Option(Path("build/notebooks"), help="where the executed notebooks are written"),
    figures_dir: Optional[Path] = typer.Option(
        None, help="default: figures/ for teach, build/figures-<preset> otherwise"
    ),
    site_dir: Path = typer.Option(
        Path("build/site"), help="where the results page (index.html, the notebooks as HTML) is written"
    ),
):
    """Execute the numbered notebooks (what 'make figures' runs) with a progress bar, write the figures,
    and a results page: every executed notebook as HTML and an index of its figures and tables."""
    import time

    from .teaching.notebooks import (
        build_site,
        execute_notebook,
        figure_snapshot,
        figures_dir_for,
        notebook_paths,
        written_since,
    )

    root = _need(root, "the project folder", "dir")
    notebooks = [nb for nb in notebook_paths(root) if not only or only in nb.name]
    if not notebooks:
        where = f"whose name contains {only!r} " if only else ""
        raise UserInputError(f"no numbered notebook {where}under {root / 'notebooks'}; pass --root the project folder")
    figures_dir = (figures_dir or figures_dir_for(preset, root)).resolve()
    start, executed = time.time(), []
    for nb in notebooks:
        t = time.time()
        typer.echo(f"== {nb} (preset {preset})")
        before = figure_snapshot(figures_dir)
        execute_notebook(nb, preset, figures_dir=figures_dir, timeout=None, progress=True, out_dir=Path(root) / out_dir)
        executed.append((Path(root) / out_dir / nb.name, written_since(before, figures_dir)))
        typer.echo(f"   {nb.name}: {time.time() - t:.0f} s")
    index = build_site(executed, figures_dir, Path(root) / site_dir, preset)
    typer.echo(
        f"{len(notebooks)} notebook(s); figures written to {figures_dir} in {(time.time() - start) / 60:.1f} min; "
        f"the results page is {index}"
    )


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 2 a user error, 130 interrupted, 1 a bug)."""
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")  # datasets' internal bars; our own jobs show theirs
    if "datasets" in sys.modules:  # imported already (main called from Python): the variable is read at import
        sys.modules["datasets"].disable_progress_bars()
    args = sys.argv[1:] if argv is None else [str(a) for a in argv]
    debug = "--debug" in args
    command = typer.main.get_command(app)
    name = "vlm2vla-lab" + next((f" {a}" for a in args if a in getattr(command, "commands", {})), "")
    try:
        status = command.main(args=args, prog_name="vlm2vla-lab", standalone_mode=False)
    except _UsageError as exc:  # a bad option, argument or value: click names the parameter
        where = exc.ctx.command_path if exc.ctx is not None else name
        if type(exc).__name__ == "NoArgsIsHelpError":  # a bare command: its help is the answer
            typer.echo(exc.ctx.get_help())
            return 2
        typer.echo(f"{where}: error: {_one_line(exc.format_message())} (see {where} --help)", err=True)
        return 2
    except typer.Abort:
        typer.echo(f"{name}: aborted", err=True)
        return 130
    except USER_ERRORS as exc:
        if debug:
            traceback.print_exc()
        text = (
            f"{exc.strerror}: {exc.filename}"
            if isinstance(exc, OSError) and exc.filename and exc.strerror
            else str(exc)
        )
        typer.echo(f"{name}: error: {_one_line(text)}", err=True)
        return 2
    if status == 130:  # typer turns a Ctrl-C into this exit status
        typer.echo(f"{name}: interrupted; run the same command again to resume", err=True)
    return status if isinstance(status, int) else 0


def entry_point():  # the console script
    sys.exit(main())


if __name__ == "__main__":
    entry_point()
