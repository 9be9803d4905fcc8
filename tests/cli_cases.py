"""Bad command lines and what each must say (used by ``test_cli_errors.py`` and
``experiments/probe_bad_input.py``). ``{d}`` is a folder that ``make_fixtures`` fills."""

from __future__ import annotations

import json
from pathlib import Path

#: (area, arguments, a phrase the one-line error must contain)
CASES = [
    ("samples", "samples {d}/s2.parquet --n 0", "'--n'"),
    ("samples", "samples {d}/s2.parquet --image-size 4", "'--image-size'"),
    ("samples", "samples {d}/s2.parquet --seed -1", "'--seed'"),
    ("demos", "demos {d}/new --n -5", "'--n'"),
    ("demos", "demos {d}/new --n 0", "'--n'"),
    ("demos", "demos {d}/new --image-size 0", "'--image-size'"),
    ("demos", "demos {d}/new --image-size 4096", "'--image-size'"),
    ("demos", "demos {d}/new --task bogus", "'bogus' is not one of training"),
    ("demos", "demos {d}/new --shard-size 0", "'--shard-size'"),
    ("demos", "demos {d}/demos --task pick_up_carrot --n 2 --image-size 32", "image_size: 16 there, 32 now"),
    ("demos", "demos {d}/demos --task pick_up_carrot --n 1 --image-size 16", "more than n=1"),
    (
        "demos",
        "demos {d}/demos --task pick_up_carrot --n 2 --image-size 16 --shard-size 7",
        "shard_size: 100 there, 7 now",
    ),
    ("demos", "demos {d}/junk --n 2 --image-size 16", "which these settings would not write"),
    (
        "demos",
        "demos {d}/old16 --task pick_up_carrot --n 2 --image-size 32",
        "holds demonstrations at 16 px (no demos.json), not 32",
    ),
    ("relabel", "relabel {d}/missing {d}/o", "does not exist"),
    ("relabel", "relabel {d}/s.parquet {d}/o --shard-size 0", "'--shard-size'"),
    ("relabel", "relabel {d}/s.parquet {d}/o --shard-size -1", "'--shard-size'"),
    ("relabel", "relabel {d}/s.parquet {d}/o --annotator bard", "unknown annotator 'bard'"),
    ("relabel", "relabel {d}/s.parquet {d}/o --annotator gemini", "needs an API key"),
    ("relabel", "relabel {d}/empty {d}/o", "holds neither trajectory parquet files nor Bridge V2"),
    ("relabel", "relabel {d}/dlan/data/shard-00000.parquet {d}/o", "is not a trajectory table"),
    ("relabel", "relabel {d}/notparquet.parquet {d}/o", "is not a readable parquet file"),
    ("relabel", "relabel {d}/s.parquet {d}/other_dlan", "holds D_lan made with other settings"),
    ("relabel", "relabel {d}/s16.parquet {d}/dlan", "annotated from another trajectory of that id"),
    ("sft", "sft {d}/missing {d}/x.parquet", "does not exist"),
    ("sft", "sft {d}/empty {d}/x.parquet", "holds no D_lan shards"),
    ("finetune", "finetune {d}/empty", "holds no D_lan shards"),
    ("samples", "samples /proc/no/s.parquet", "cannot write /proc/no/s.parquet"),
    ("eval-vqa", "eval-vqa micro --limit 1 --out /proc/no/r.csv", "cannot write /proc/no/r.csv"),
    ("demos", "demos /proc/no/demos --n 1", "cannot write /proc/no/demos"),
    ("sft", "sft {d}/dlan {d}/x.parquet --representation bogus", "'bogus' is not one of language, tokens"),
    ("pretrain", "pretrain --preset bogus", "'bogus' is not one of quick, teach, paper"),
    ("pretrain", "pretrain --seed -3", "'--seed'"),
    ("eval-vqa", "eval-vqa --limit -1", "'--limit'"),
    ("eval-vqa", "eval-vqa --limit 0", "'--limit'"),
    ("eval-vqa", "eval-vqa no_such_model", "unknown model 'no_such_model'"),
    ("finetune", "finetune {d}/missing", "does not exist"),
    ("finetune", "finetune", "Missing argument"),
    ("finetune", "finetune {d}/dlan --method bogus", "'bogus' is not one of lora, full"),
    ("finetune", "finetune {d}/dlan --representation bogus", "'bogus' is not one of language, tokens"),
    ("finetune", "finetune {d}/dlan --preset bogus", "'bogus' is not one of quick, teach, paper"),
    ("finetune", "finetune {d}/dlan --lr -1", "not a positive number"),
    ("finetune", "finetune {d}/dlan --base nosuch", "unknown model 'nosuch'"),
    ("finetune", "finetune {d}/dlan --preset quick --out-dir {d}/run", "holds a run with other settings"),
    ("figures", "figures --root {d}/missing", "does not exist"),
    ("figures", "figures --root {d}", "no numbered notebook under"),
    ("figures", "figures --preset bogus", "'bogus' is not one of quick, teach, paper"),
    ("figures", "figures --only zzz_no_such", "no numbered notebook whose name contains 'zzz_no_such'"),
    ("ladder", "ladder --rungs foo", "foo given; use a comma-separated list of text, oracle, tower, pixels"),
    ("ladder", "ladder --families bar", "bar given"),
    ("ladder", "ladder --steps 0", "'--steps'"),
    ("build-micro", "build-micro {d}/m --seed -1", "'--seed'"),
    ("evaluate", "evaluate {d}/nobase --task pick_up_carrot --trials 1", "names no base model ('base')"),
    ("retention", "retention {d}/nobase", "names no base model ('base')"),
    ("evaluate", "evaluate {d}/badjson --task pick_up_carrot --trials 1", "config.json is not valid JSON"),
    ("any", "bogus-command", "No such command 'bogus-command'"),
    ("any", "demos {d}/new --nn 3", "No such option: --nn"),
]


def make_fixtures(d: Path) -> None:
    """The files the cases need: a trajectory table, a D_lan folder, a demos folder, a run, junk."""
    import numpy as np

    from vlm2vla_lab.data.annotators import RuleAnnotator
    from vlm2vla_lab.data.relabel import relabel
    from vlm2vla_lab.data.synthetic import SyntheticConfig, synthetic_trajectories
    from vlm2vla_lab.data.trajectories import save_trajectories
    from vlm2vla_lab.sim import generate_demonstrations

    d.mkdir(parents=True, exist_ok=True)
    trajs = synthetic_trajectories(3, seed=7, cfg=SyntheticConfig(image_size=16))
    save_trajectories(trajs, d / "s.parquet")
    save_trajectories(
        synthetic_trajectories(3, seed=7, cfg=SyntheticConfig(image_size=24)), d / "s16.parquet"
    )  # same ids, other frames
    relabel(trajs, RuleAnnotator(), d / "dlan", progress=False)
    (d / "other_dlan").mkdir()
    (d / "other_dlan" / "relabel.json").write_text(
        json.dumps({"format": 2, "annotator": {"name": "gemini:gemini-2.5-pro"}})
    )
    generate_demonstrations(["pick_up_carrot"], n=2, seed=0, out_dir=d / "demos", image_size=16, progress=False)
    generate_demonstrations(["pick_up_carrot"], n=2, seed=0, out_dir=d / "old16", image_size=16, progress=False)
    (d / "old16" / "demos.json").unlink()  # as a folder written before demos.json existed
    (d / "junk").mkdir()
    (d / "junk" / "old.parquet").write_bytes(b"PAR1")
    (d / "empty").mkdir()
    (d / "notparquet.parquet").write_text("hello")
    (d / "run").mkdir()
    (d / "run" / "config.json").write_text(json.dumps({"lr": float(np.float64(0.5)), "method": "lora"}))
    for name, config in (("nobase", json.dumps({"method": "lora", "kinds": ["hierarchical"]})), ("badjson", "{")):
        (d / name / "adapter").mkdir(parents=True)  # a run folder as a LoRA run leaves it, its config faulty
        (d / name / "config.json").write_text(config)
