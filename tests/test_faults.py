"""Every long job killed with SIGKILL at several points (inside shard and checkpoint writes among
them), then resumed with the same call: the result equals an uninterrupted run, with no duplicate
and no manual step. See ``faults.py`` for how a kill is placed and ``fault_jobs.py`` for the jobs."""

import json

import numpy as np
import pytest
from faults import Kill, run_job, run_killed_chain


def _files(folder):
    """relative path -> bytes of every file under ``folder``."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """Uninterrupted reference runs, one folder per job (made on first use)."""
    root, made = tmp_path_factory.mktemp("clean"), {}

    def get(job, **kw):
        if job not in made:
            r = run_job(job, root / job, **kw)
            assert r.returncode == 0, r.stderr[-3000:]
            made[job] = root / job
        return made[job]

    return get


def test_demos_killed_anywhere_resume_to_the_same_shards(tmp_path, clean):
    kills = [
        Kill("vlm2vla_lab.sim.expert:run_expert", nth=2),  # while simulating episode 1 (episode 0 is staged)
        Kill("datasets:Dataset.to_parquet", "000000-000001", when="during"),  # a shard half written
        Kill("os:replace", "ep-000003", when="before"),  # an episode written, not yet renamed
        Kill(
            "os:replace", "000002-000003.parquet", when="after"
        ),  # a shard in place, its staged episodes not yet removed
        Kill(
            "datasets:Dataset.to_parquet", "000004-000004", when="during", signal="SIGINT"
        ),  # Ctrl-C in the last shard's write
    ]
    run_killed_chain("demos", tmp_path, kills)
    got, want = _files(tmp_path / "demos"), _files(clean("demos") / "demos")
    assert got == want  # byte for byte: shards, demos.json, and nothing staged or temporary left
    assert sorted(got) == [
        "demos.json",
        "pick_up_carrot-000000-000001.parquet",
        "pick_up_carrot-000002-000003.parquet",
        "pick_up_carrot-000004-000004.parquet",
    ]


def test_relabel_killed_anywhere_resumes_to_the_same_d_lan(tmp_path, clean):
    kills = [
        Kill("vlm2vla_lab.data.annotators:RuleAnnotator.annotate", nth=3),  # mid-annotation
        Kill("datasets:Dataset.to_parquet", "shard-00000", when="during"),  # the first shard half written
        Kill(
            "vlm2vla_lab.data.relabel:append_jsonl", "synthetic_000107", when="during"
        ),  # a failure record cut in half
        Kill("os:replace", "shard-00001.parquet", when="after"),  # a shard in place, its staged rows still there
        Kill("os:replace", "staging", nth=2, when="before"),  # an annotation written, not yet renamed
        Kill("datasets:Dataset.to_parquet", "shard-00002", when="during", signal="SIGINT"),  # Ctrl-C in the final write
    ]
    run_killed_chain("relabel", tmp_path, kills)
    got, want = _files(tmp_path / "dlan"), _files(clean("relabel") / "dlan")
    assert (
        sorted(got)
        == sorted(want)
        == [
            "data/shard-00000.parquet",
            "data/shard-00001.parquet",
            "data/shard-00002.parquet",
            "failures.jsonl",
            "relabel.json",
        ]
    )
    assert got == want
    failures = [json.loads(line)["trajectory_id"] for line in got["failures.jsonl"].decode().splitlines()]
    assert failures == ["synthetic_000102", "synthetic_000107"]


def _metrics(run):
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    timing = ("runtime", "per_second", "tokens_per_s", "total_flos", "_time")
    return [{k: v for k, v in r.items() if not any(t in k for t in timing)} for r in rows]


def _close(a, b):
    assert [(r["event"], r.get("step")) for r in a] == [(r["event"], r.get("step")) for r in b]
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], float):
                assert np.isclose(x[k], y[k], rtol=1e-4, atol=1e-6, equal_nan=True), (x, y, k)
            else:
                assert x[k] == y[k], (x, y, k)


def _weights(path):
    from safetensors.numpy import load_file

    return load_file(str(path))


def test_finetune_killed_in_checkpoint_writes_resumes_to_the_same_run(tmp_path, clean):
    base_dir = clean("finetune")  # the tiny base model the reference run built (tiny_base/) is shared
    kills = [
        Kill("torch:save", "checkpoint-3/optimizer.pt", when="during"),  # adapter written, optimizer half written
        Kill("transformers.trainer_callback:TrainerState.save_to_json", "checkpoint-3"),  # all but trainer_state.json
        Kill(
            "vlm2vla_lab.training.runs:append_jsonl", '"step": 5'
        ),  # resumed from checkpoint-3, steps 4-5 logged once already
        Kill("os:makedirs", "checkpoint-6", when="after"),  # killed as checkpoint-6/ appears
        Kill("os:replace", "adapter.tmp"),  # the final adapter written, not yet moved into place
    ]
    run_killed_chain("finetune", tmp_path, kills, base_dir=str(base_dir))
    got, want = tmp_path / "run", clean("finetune") / "run"
    a, b = _metrics(got), _metrics(want)
    assert [r["step"] for r in a if r["event"] == "log" and "loss" in r] == [1, 2, 3, 4, 5, 6]  # no row twice
    _close(a, b)
    wa, wb = (
        _weights(got / "adapter" / "adapter_model.safetensors"),
        _weights(want / "adapter" / "adapter_model.safetensors"),
    )
    assert wa.keys() == wb.keys() and all(np.allclose(wa[k], wb[k], rtol=1e-4, atol=1e-6) for k in wa)
    assert sorted(p.name for p in (got / "trainer").glob("checkpoint-*")) == ["checkpoint-3", "checkpoint-6"]
    assert not list(got.glob("*.tmp")) and not list(got.glob("*.old"))


def test_pretrain_killed_in_checkpoint_writes_resumes_to_the_same_model(tmp_path, clean):
    kills = [
        Kill("torch:save", "checkpoint.pt.tmp", when="during"),  # the first checkpoint half written
        Kill(
            "vlm2vla_lab.pretraining.pretrain:append_jsonl", '"event": "train", "step": 5'
        ),  # past checkpoint 3, steps 4-5 logged
        Kill("torch:save", "checkpoint.pt.tmp", nth=1, when="after"),  # checkpoint 6 written, not yet renamed
        Kill("os:replace", "final.tmp"),  # the final model written, not yet moved into place
    ]
    run_killed_chain("pretrain", tmp_path, kills)
    got, want = tmp_path / "run", clean("pretrain") / "run"
    a, b = _metrics(got), _metrics(want)
    assert [r["step"] for r in a if r["event"] == "train"] == list(range(1, 9))
    _close(a, b)
    wa, wb = _weights(got / "final" / "model.safetensors"), _weights(want / "final" / "model.safetensors")
    assert all(np.allclose(wa[k], wb[k], rtol=1e-4, atol=1e-6) for k in wb)


def test_run_suite_killed_mid_row_resumes_to_the_same_rows(tmp_path, clean):
    kills = [
        Kill("vlm2vla_lab.evaluation.closed_loop:append_jsonl", nth=2, when="during"),  # the second row cut in half
        Kill("vlm2vla_lab.evaluation.closed_loop:run_episode", nth=2),  # mid-episode
        Kill("os:replace", "rows.jsonl"),  # the resume's own rewrite of the file, not yet in place
    ]
    run_killed_chain("suite", tmp_path, kills)
    keys = (
        "policy",
        "task",
        "seed",
        "trial",
        "score",
        "success",
        "steps",
        "subtasks",
        "cycles",
        "image_size",
        "max_steps",
    )
    rows = lambda f: sorted(
        tuple(json.dumps(r[k]) for k in keys) for r in map(json.loads, (f / "rows.jsonl").read_text().splitlines())
    )
    got, want = rows(tmp_path), rows(clean("suite"))
    assert got == want and len(got) == len(set(got)) == 6
