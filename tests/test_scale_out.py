"""The scale-out path exercised, not only documented: ``accelerate launch`` with two processes on this
CPU, and the ZeRO-2 config read by accelerate's own loader."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]
BIN = Path(sys.executable).parent


def test_accelerate_launch_two_processes_trains_one_run_and_one_process_reports(tmp_path):
    """As the README's line, on CPU: two processes train (gloo), one writes the run and reports it.
    (``--cpu`` starts a single process; ``--multi_gpu`` on a machine without GPUs starts N CPU ones.)"""
    env = dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL="egl")
    subprocess.run(
        [
            str(BIN / "vlm2vla-lab"),
            "relabel",
            str(ROOT / "data_samples" / "trajectories.parquet"),
            str(tmp_path / "dlan"),
        ],
        check=True,
        capture_output=True,
        env=env,
    )
    cmd = [
        str(BIN / "accelerate"),
        "launch",
        "--multi_gpu",
        "--num_processes",
        "2",
        "--num_machines",
        "1",
        "--mixed_precision",
        "no",
        "--dynamo_backend",
        "no",
        "-m",
        "vlm2vla_lab.cli",
        "finetune",
        str(tmp_path / "dlan"),
        "--preset",
        "quick",
        "--out-dir",
        str(tmp_path / "run"),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    log = done.stdout + done.stderr
    assert log.count("run folder:") == 1  # one process reports
    run = tmp_path / "run"
    assert json.loads((run / "config.json").read_text())["processes"] == 2
    assert (run / "DONE").exists() and (run / "adapter" / "adapter_model.safetensors").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dlan", "run"]  # one run folder
    events = [json.loads(line)["event"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert (
        events.count("train_output") == events.count("val") == events.count("adapter") == 1
    )  # recorded once, not per process
    steps = [
        json.loads(line)["step"]
        for line in (run / "metrics.jsonl").read_text().splitlines()
        if '"loss"' in line and '"event": "log"' in line
    ]
    assert steps == sorted(set(steps)) and len(steps) == 6  # the quick preset's 6 steps, logged once each


def test_the_zero2_config_is_valid_for_accelerates_own_loader():
    from accelerate.commands.config.config_args import load_config_from_file
    from accelerate.utils import DistributedType

    cfg = load_config_from_file(str(ROOT / "configs" / "accelerate_zero2.yaml"))
    assert cfg.distributed_type == DistributedType.DEEPSPEED and cfg.num_machines == 1 and not cfg.use_cpu
    ds_file = ROOT / cfg.deepspeed_config["deepspeed_config_file"]
    ds = json.loads(ds_file.read_text())
    assert ds["zero_optimization"]["stage"] == 2
    guide = (ROOT / "docs" / "real_models.md").read_text()
    assert "accelerate launch --config_file configs/accelerate_zero2.yaml" in guide
