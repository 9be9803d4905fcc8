"""The helpers every long job writes through (``vlm2vla_lab.core.storage``)."""

import json

import pytest

from vlm2vla_lab.core.errors import SettingsMismatch, UserInputError
from vlm2vla_lab.core.storage import (
    append_jsonl,
    atomic_dir,
    atomic_path,
    atomic_write_json,
    check_settings,
    read_jsonl,
    read_pickle,
    rewrite_jsonl,
    write_pickle,
)


def test_atomic_path_leaves_the_old_file_when_the_write_fails(tmp_path):
    target = atomic_write_json(tmp_path / "a.json", {"v": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert json.loads(target.read_text()) == {"v": 1} and not list(tmp_path.glob("*.tmp"))


def test_atomic_dir_replaces_a_folder_whole(tmp_path):
    with atomic_dir(tmp_path / "m") as d:
        (d / "w").write_text("1")
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(tmp_path / "m") as d:
            (d / "w").write_text("2")
            raise KeyboardInterrupt
    assert (tmp_path / "m" / "w").read_text() == "1"
    with atomic_dir(tmp_path / "m") as d:
        (d / "x").write_text("3")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"] and [p.name for p in (tmp_path / "m").iterdir()] == ["x"]


def test_jsonl_drops_only_a_last_line_cut_short(tmp_path):
    path = tmp_path / "log.jsonl"
    for i in range(3):
        append_jsonl(path, {"step": i})
    with open(path, "a") as fh:
        fh.write('{"step": 3, "lo')
    assert read_jsonl(path) == [{"step": 0}, {"step": 1}, {"step": 2}]
    rewrite_jsonl(path, read_jsonl(path))
    append_jsonl(path, {"step": 3})
    assert [r["step"] for r in read_jsonl(path)] == [0, 1, 2, 3]
    path.write_text('{"step": 0}\nnot json\n{"step": 2}\n')
    with pytest.raises(UserInputError, match="line 2 is not JSON"):
        read_jsonl(path)
    assert read_jsonl(tmp_path / "missing.jsonl") == []


def test_check_settings_records_compares_and_lets_extendable_keys_grow(tmp_path):
    assert check_settings(tmp_path, {"lr": 0.1, "steps": 5}) == {"lr": 0.1, "steps": 5}
    check_settings(tmp_path, {"lr": 0.1, "steps": 5})
    with pytest.raises(SettingsMismatch, match=r"lr: 0.1 there, 0.2 now"):
        check_settings(tmp_path, {"lr": 0.2, "steps": 5})
    with pytest.raises(SettingsMismatch, match=r"extra: '<missing>' there"):
        check_settings(tmp_path, {"lr": 0.1, "steps": 5, "extra": 1})
    with pytest.raises(SettingsMismatch, match="steps"):
        check_settings(tmp_path, {"lr": 0.1, "steps": 9})
    assert check_settings(tmp_path, {"lr": 0.1, "steps": 9}, extendable=("steps",))["steps"] == 9
    with pytest.raises(SettingsMismatch, match="steps: 9 there, 4 now"):  # it may grow, never shrink
        check_settings(tmp_path, {"lr": 0.1, "steps": 4}, extendable=("steps",))


def test_pickles_round_trip(tmp_path):
    import numpy as np

    value = {"a": np.arange(5), "b": None}
    back = read_pickle(write_pickle(tmp_path / "x.pkl", value))
    assert back["b"] is None and back["a"].tolist() == [0, 1, 2, 3, 4]


def test_pretraining_into_a_folder_made_with_other_settings_is_refused(tmp_path):
    import dataclasses

    from vlm2vla_lab.pretraining.pretrain import PRESETS, pretrain

    check_settings(
        tmp_path / "run", {**dataclasses.asdict(PRESETS["quick"]), "seed": 0, "lr": 123.0}, name="config.json"
    )
    with pytest.raises(SettingsMismatch, match="lr: 123.0 there"):
        pretrain("quick", seed=0, out_dir=tmp_path / "run", progress=False)
