"""The ``vlm2vla-lab`` command line; every subcommand calls a library function."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(help="vlm2vla-lab: reproduce VLM2VLA (actions as language) on a laptop.", no_args_is_help=True, add_completion=False)


def _load_input(path: Path):
    from .data import bridge_folders, load_trajectories

    if path.is_dir() and any(path.rglob("policy_out.pkl")):
        return bridge_folders(path)  # read lazily: finished ones are skipped unread, broken ones recorded
    return load_trajectories(path)


@app.command()
def samples(out: Path = typer.Argument(..., help="parquet file to write"), n: int = 8, seed: int = 0, image_size: int = 64):
    """Write N synthetic demonstrations (seeds SEED, SEED+1, ...) as a trajectory parquet file."""
    from .data import save_trajectories
    from .synthetic import SyntheticConfig, synthetic_trajectories

    path = save_trajectories(synthetic_trajectories(n, seed, SyntheticConfig(image_size=image_size)), out)
    typer.echo(f"wrote {n} trajectories to {path}")


@app.command()
def demos(
    out_dir: Path = typer.Argument(..., help="folder for the parquet shards (resumes if it exists)"),
    task: list[str] = typer.Option(["training"], help="task name(s): training, or one of the paper's five"),
    n: int = typer.Option(100, help="episodes per task"),
    seed: int = 0,
    image_size: int = 128,
):
    """Record scripted expert demonstrations in the MuJoCo mini-kitchen (episode i uses seed SEED+i)."""
    from .sim import generate_demonstrations

    paths = generate_demonstrations(task, n=n, seed=seed, out_dir=out_dir, image_size=image_size)
    typer.echo(f"{len(paths)} shard(s) in {out_dir}")


@app.command()
def relabel(
    source: Path = typer.Argument(..., help="a trajectory parquet file/folder, or a folder of Bridge V2 raw trajectories"),
    out_dir: Path = typer.Argument(..., help="D_lan output folder (resumes if it exists)"),
    annotator: str = typer.Option("rule", help="'rule' (offline) or 'gemini' (needs google-genai and GEMINI_API_KEY)"),
    model: str = typer.Option("gemini-2.5-flash", help="Gemini model for --annotator gemini"),
    shard_size: int = 64,
    retry_failed: bool = False,
):
    """Annotate trajectories into D_lan (App. A.1), resumably."""
    from . import relabel as rl

    if annotator == "rule":
        ann = rl.RuleAnnotator()
    elif annotator == "gemini":
        ann = rl.LLMAnnotator(rl.GoogleGenAIBackend(model=model), name=f"gemini:{model}")
    else:
        raise typer.BadParameter(f"unknown annotator {annotator!r}; use 'rule' or 'gemini'")
    trajs = _load_input(source)
    report = rl.relabel(trajs, ann, out_dir, shard_size=shard_size, retry_failed=retry_failed, total=len(trajs))
    typer.echo(str(report))
    for tid, reason in list(report.failures.items())[:10]:
        typer.echo(f"  failed {tid}: {reason}")


@app.command()
def sft(
    dlan_dir: Path = typer.Argument(..., help="D_lan folder written by 'relabel'"),
    out: Path = typer.Argument(..., help="parquet file for the SFT rows"),
    representation: str = typer.Option("language", help="'language' or 'tokens'"),
    seed: int = 0,
):
    """Build the SFT examples of Eq. (1) plus App. A.2's augmentations from D_lan."""
    from .relabel import load_dlan
    from .sft import build_examples, examples_to_dataset

    rows = build_examples(load_dlan(dlan_dir), representation=representation, seed=seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    examples_to_dataset(rows).to_parquet(str(out))
    typer.echo(f"wrote {len(rows)} SFT rows to {out}")


@app.command("build-micro")
def build_micro(out_dir: Optional[Path] = typer.Argument(None, help="default: data_samples/micro"), seed: int = 0):
    """Train the micro tokenizer and write a randomly initialised micro VLM checkpoint."""
    from .models import build_micro_checkpoint

    typer.echo(f"wrote {build_micro_checkpoint(out_dir, seed=seed)}")


@app.command("pretrain")
def pretrain_cmd(preset: str = typer.Option("teach", help="quick | teach | paper"), seed: int = 0,
                 ship: Optional[Path] = typer.Option(None, help="copy the finished model here (e.g. data_samples/micro_base)")):
    """Pretrain the micro VLM on the mini-internet (resumes an interrupted run)."""
    from .pretrain import pretrain, ship_base

    run = pretrain(preset, seed=seed)
    if ship:
        typer.echo(f"shipped {ship_base(run, ship)}")


@app.command("ladder")
def ladder_cmd(families: str = typer.Option("presence,left_of", help="comma-separated: presence, left_of"),
               rungs: str = typer.Option("text,oracle,tower,pixels", help="comma-separated rungs"),
               steps: int = 600, eval_every: int = 100, seed: int = 0, threads: Optional[int] = None,
               tower: str = typer.Option("micro", help="model (or a run's vision_stage.pt) whose vision tower the 'tower' rung uses"),
               out: Path = typer.Option(Path("data_samples/ladder.csv"), help="CSV of the results")):
    """The diagnostic ladder: can a fresh language model bind question words to (text | oracle |
    tower | pixel) image tokens? Writes one row per rung, step and family."""
    from .ladder import diagnostic_ladder
    from .models import load

    rung_list = tuple(r for r in rungs.split(",") if r)
    tower_model = None
    if "tower" in rung_list:
        if tower.endswith(".pt"):  # a pretraining run's stage-1 checkpoint (runs/pretrain/<run>/vision_stage.pt)
            import torch

            tower_model, _ = load("micro-untrained")
            tower_model.load_state_dict(torch.load(tower, weights_only=False)["model"])
        else:
            tower_model = load(tower)[0]
    df = diagnostic_ladder(rung_list, tuple(families.split(",")), steps=steps, eval_every=eval_every, seed=seed, tower=tower_model,
                           threads=threads)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    df.to_csv(tmp, index=False)
    tmp.replace(out)
    typer.echo(df.pivot_table(index=["rung", "step"], columns="family", values="accuracy").to_string())
    typer.echo(f"wrote {out}")


@app.command("eval-vqa")
def eval_vqa(model: str = typer.Argument("micro", help="micro, micro-untrained, smollm2-135m, a folder or a hub id"),
             limit: Optional[int] = typer.Option(None, help="evaluate this many items (spread over all categories)"),
             out: Optional[Path] = typer.Option(None, help="also write the table as CSV")):
    """MiniBench accuracy per category beside the majority, blind (blank image) and untrained baselines."""
    from .vqa import minibench_report

    table = minibench_report(model, limit=limit)
    formats = [".0f" if col == "n" else ".3f" for col in ["", *table.columns]]  # the index first; n is a count
    typer.echo(table.to_markdown(floatfmt=formats))
    if out:
        table.to_csv(out)


@app.command()
def finetune(
    dlan_dir: Path = typer.Argument(..., help="D_lan folder written by 'relabel'"),
    base: str = typer.Option("micro", help="micro, smollm2-135m, a Gemma-3 folder or hub id (local files only offline)"),
    method: str = typer.Option("lora", help="'lora' or 'full'"),
    representation: str = typer.Option("language", help="'language' or 'tokens'"),
    preset: str = typer.Option("teach", help="quick | teach | paper"),
    seed: int = 0,
    lr: Optional[float] = typer.Option(None, help="learning rate (default: the preset's for this method)"),
    out_dir: Optional[Path] = typer.Option(None, help="run folder (default runs/finetune/<base>_<method>_<repr>_<preset>_s<seed>)"),
):
    """Fine-tune a VLM into a VLA on D_lan (resumes an interrupted run); see also accelerate_zero2.yaml."""
    from .train import finetune as run

    typer.echo(f"run folder: {run(base, str(dlan_dir), method, representation, preset, seed, out_dir=out_dir, lr=lr)}")


@app.command()
def figures(preset: str = typer.Option("teach", help="quick | teach | paper"), root: Path = Path("."), only: Optional[str] = None,
            out_dir: Path = typer.Option(Path("build/notebooks"), help="where the executed notebooks are written"),
            figures_dir: Optional[Path] = typer.Option(None, help="default: figures/ for teach, build/figures-<preset> otherwise")):
    """Execute the numbered notebooks (what 'make figures' runs) with a progress bar, and write the figures."""
    import time

    from .notebooks import execute_notebook, figures_dir_for, notebook_paths

    figures_dir = (figures_dir or figures_dir_for(preset, root)).resolve()
    start = time.time()
    for nb in notebook_paths(root):
        if only and only not in nb.name:
            continue
        t = time.time()
        typer.echo(f"== {nb} (preset {preset})")
        execute_notebook(nb, preset, figures_dir=figures_dir, timeout=None, progress=True, out_dir=Path(root) / out_dir)
        typer.echo(f"   {nb.name}: {time.time() - t:.0f} s")
    typer.echo(f"figures written to {figures_dir} in {(time.time() - start) / 60:.1f} min")


if __name__ == "__main__":
    app()
