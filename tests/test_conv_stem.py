"""The micro's convolutional-stem tower: a transformers model that builds, saves, loads in one call,
takes LoRA on the language model only and answers through both VQA engines; and the tower search."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from tiny import TINY

from vlm2vla_lab.models.conv_stem import ConvStem, ConvStemSiglipVisionConfig, ConvStemSiglipVisionModel
from vlm2vla_lab.models.loader import load
from vlm2vla_lab.models.micro import MicroConfig, build_micro, save_micro

TINY_STEM = dataclasses.replace(TINY, stem_channels=(8, 16, 32))


@pytest.fixture(scope="module")
def stem_dir(tmp_path_factory):
    _, proc = load("micro-untrained")
    model, processor = build_micro(proc.tokenizer, TINY_STEM, seed=0)
    return save_micro(model, processor, tmp_path_factory.mktemp("stem"), TINY_STEM)


def features(model, pixels):
    f = model.get_image_features(pixel_values=pixels)
    return f if torch.is_tensor(f) else f.pooler_output


def test_the_stem_replaces_the_patchify_layer_and_keeps_the_token_grid():
    _, proc = load("micro-untrained")
    model, _ = build_micro(proc.tokenizer, TINY_STEM, seed=0)
    tower = model.model.vision_tower
    assert isinstance(tower, ConvStemSiglipVisionModel)
    stem = tower.embeddings.patch_embedding
    assert isinstance(stem, ConvStem)
    # three stride-2 3x3 convolutions (with GroupNorm and GELU), then a 1x1 projection to the width
    convs = [m for m in stem.convs if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (8, (3, 3), (2, 2)),
        (16, (3, 3), (2, 2)),
        (32, (3, 3), (2, 2)),
    ]
    assert stem.proj.out_channels == 32 and stem.proj.kernel_size == (1, 1)
    pixels = torch.randn(3, 3, 64, 64)
    # the stem's grid is the 8 x 8 the 8 px patchify layer gives, so the projector pools it to 16 tokens
    assert stem(pixels).shape == (3, 32, 8, 8)
    assert tower(pixel_values=pixels).last_hidden_state.shape == (3, 64, 32)
    assert features(model, pixels).shape == (3, 16, 64)
    # and the image really moves the tower's tokens (a stem that ignored its input would give equal rows;
    # the projector of a fresh Gemma-3 starts at zero, so its tokens cannot show it)
    h = tower(pixel_values=pixels).last_hidden_state
    assert not torch.allclose(h[0], h[1])


def test_a_stem_folder_loads_in_one_call_with_the_same_outputs(stem_dir):
    config = json.loads((stem_dir / "config.json").read_text())
    assert config["vision_config"]["model_type"] == "convstem_siglip_vision_model"
    assert config["vision_config"]["stem_channels"] == [8, 16, 32]
    _, proc = load("micro-untrained")
    built, _ = build_micro(proc.tokenizer, TINY_STEM, seed=0)
    loaded, processor = load(str(stem_dir))
    assert isinstance(loaded.model.vision_tower, ConvStemSiglipVisionModel)
    pixels = torch.randn(2, 3, 64, 64)
    assert torch.allclose(features(built, pixels), features(loaded, pixels), atol=1e-6)
    # transformers' own loader, once the tower is registered (importing the module registers it)
    from transformers import AutoModelForImageTextToText

    again = AutoModelForImageTextToText.from_pretrained(stem_dir, local_files_only=True)
    assert torch.allclose(features(again, pixels), features(loaded, pixels), atol=1e-6)


def test_lora_targets_the_language_model_only_with_a_stem_tower(stem_dir):
    from peft import get_peft_model

    from vlm2vla_lab.training.config import TrainConfig
    from vlm2vla_lab.training.trainer import lora_config

    model, _ = load(str(stem_dir))
    peft = get_peft_model(model, lora_config(TrainConfig(), model))
    adapted = [n for n, m in peft.named_modules() if hasattr(m, "lora_A")]
    assert adapted and all("language_model" in n for n in adapted)
    assert not any("vision_tower" in n for n, p in peft.named_parameters() if p.requires_grad)


def test_both_vqa_engines_answer_alike_with_a_stem_tower(stem_dir):
    from vlm2vla_lab.evaluation import vqa

    model, processor = load(str(stem_dir))
    items = vqa.load_benchmark().select(range(0, 60, 10))
    a = vqa.evaluate_vqa(model, processor, items, engine="builtin", progress=False)
    b = vqa.evaluate_vqa(model, processor, items, engine="lmms-eval")
    assert a["overall"]["n"] == b["overall"]["n"] == 6
    assert [p["prediction"] for p in a["predictions"]] == [p["prediction"] for p in b["predictions"]]


def test_the_max_pool_stem_keeps_the_grid_and_saves_its_kind(tmp_path):
    from dataclasses import replace

    cfg = replace(TINY_STEM, stem_downsample="maxpool")
    _, proc = load("micro-untrained")
    model, processor = build_micro(proc.tokenizer, cfg, seed=0)
    stem = model.model.vision_tower.embeddings.patch_embedding
    # stride-1 3x3 convolutions, each followed by ReLU and 2 x 2 max-pooling: the pixel CNN's layers
    convs = [m for m in stem.convs if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.stride) for c in convs] == [(8, (1, 1)), (16, (1, 1)), (32, (1, 1))]
    assert sum(isinstance(m, torch.nn.MaxPool2d) for m in stem.convs) == 3
    assert not any(isinstance(m, torch.nn.GroupNorm) for m in stem.convs)
    pixels = torch.randn(2, 3, 64, 64)
    assert stem(pixels).shape == (2, 32, 8, 8)
    folder = save_micro(model, processor, tmp_path / "maxpool", cfg)
    assert json.loads((folder / "config.json").read_text())["vision_config"]["stem_downsample"] == "maxpool"
    loaded, _ = load(str(folder))
    with torch.no_grad():
        assert torch.allclose(features(loaded, pixels), features(model.eval(), pixels), atol=1e-6)
    with pytest.raises(ValueError, match="stem_downsample"):
        ConvStemSiglipVisionConfig(stem_channels=[16, 32], patch_size=4, stem_downsample="avgpool")


def test_the_stem_starts_from_lecun_or_from_pytorchs_conv_default_and_loads_as_saved(tmp_path):
    from dataclasses import replace

    _, proc = load("micro-untrained")
    spreads, biases = {}, {}
    for init in ("lecun", "pytorch"):
        cfg = replace(TINY_STEM, stem_downsample="maxpool", stem_init=init)
        model, processor = build_micro(proc.tokenizer, cfg, seed=0)
        conv = model.model.vision_tower.embeddings.patch_embedding.convs[3]  # the second 3 x 3: 8 -> 16
        fan_in = 8 * 3 * 3
        spreads[init] = float(conv.weight.std()) * fan_in**0.5
        biases[init] = float(conv.bias.abs().max())
        if init == "pytorch":
            folder = save_micro(model, processor, tmp_path / init, cfg)
            assert json.loads((folder / "config.json").read_text())["vision_config"]["stem_init"] == "pytorch"
            loaded, _ = load(str(folder))
            got = loaded.model.vision_tower.embeddings.patch_embedding.convs[3]
            assert torch.equal(got.weight, conv.weight) and torch.equal(got.bias, conv.bias)
    # SigLIP's LeCun normal: spread about 1 / sqrt(fan_in) (transformers scales it by 1 / 0.88 for a
    # truncation at 2 sd), zero bias; nn.Conv2d: uniform, spread 1 / sqrt(3 fan_in), a uniform bias
    assert 0.9 < spreads["lecun"] < 1.3
    assert abs(spreads["pytorch"] - 3**-0.5) < 0.1
    assert biases["lecun"] == 0.0 and biases["pytorch"] > 0.0
    with pytest.raises(ValueError, match="stem_init"):
        ConvStemSiglipVisionConfig(stem_channels=[16, 32], patch_size=4, stem_init="xavier")


def test_gemma3s_zero_projector_starves_the_tower_and_projector_init_fixes_it():
    """Training from scratch: with transformers' zero-initialised projector the first step's loss gives
    the tower no gradient at all; with ``projector_init_std`` it does (the tower search's finding)."""
    from dataclasses import replace

    _, proc = load("micro-untrained")
    pixels = torch.randn(4, 3, 64, 64)
    target = torch.randn(4, 16, 64)  # a loss whose gradient at the tokens is not zero
    grads = {}
    for std in (0.0, 32**-0.5):
        model, _ = build_micro(proc.tokenizer, replace(TINY_STEM, projector_init_std=std), seed=0)
        w = model.model.multi_modal_projector.mm_input_projection_weight
        if std:
            assert abs(float(w.std()) - std) < 0.2 * std
        else:
            assert float(w.abs().max()) == 0.0
        (features(model.train(), pixels) * target).sum().backward()
        assert float(w.grad.abs().sum()) > 0.0  # the projector itself always learns
        tower = model.model.vision_tower.embeddings.patch_embedding
        grads[std] = sum(float(p.grad.abs().sum()) for p in tower.parameters() if p.grad is not None)
    assert grads[0.0] == 0.0
    assert grads[32**-0.5] > 0.0


def test_a_stem_needs_the_patch_size_it_gives():
    with pytest.raises(ValueError, match="patch_size=8"):
        MicroConfig(stem_channels=(16, 32, 64), patch_size=4)
    with pytest.raises(ValueError, match="patch_size=4"):
        ConvStemSiglipVisionConfig(stem_channels=[16, 32], patch_size=8)
    with pytest.raises(ValueError, match="positive"):
        ConvStemSiglipVisionConfig(stem_channels=[16, 0, 32])


def test_tower_search_rows_and_summary(tmp_path):
    from vlm2vla_lab.pretraining.tower_search import TowerCandidate, search_summary, tower_search

    tiny = TowerCandidate(
        "tiny stem",
        {"stem_channels": (8, 16, 32), "vision_hidden_size": 32, "vision_intermediate_size": 64, "vision_layers": 1},
        epochs=1,
    )
    out = tmp_path / "search.csv"
    table = tower_search(
        [tiny], probe_seeds=(7000, 200_000), model_seeds=(0, 1), n_episodes=30, cnn_epochs=1, out=out, progress=False
    )
    assert len(table) == 2 * 2 * 2  # (CNN, tower) x probe sets x model seeds
    assert set(table["tower"]) == {"pixel CNN", "tiny stem"}
    assert (table["error_cm"] > 0).all()
    # the rows are scored on the approach states they name (half the episodes end near the carrot)
    from vlm2vla_lab.pretraining.vision_probe import NEAR_GOAL_CM, QUANTITIES, held_out_split, random_walk_states

    for probe_seed in (7000, 200_000):
        states = random_walk_states(30, probe_seed, approach=0.5)
        test = held_out_split(states.episode)
        near = int((np.linalg.norm(states.quantity(QUANTITIES[0])[test], axis=1) < NEAR_GOAL_CM).sum())
        rows = table[table["probe_seed"] == probe_seed]
        assert (rows["test_states"] == test.sum()).all() and (rows["near_states"] == near).all() and near > 0
    # the two model seeds of one tower differ (the seed reaches the initialisation and the order)
    runs = table[(table["tower"] == "tiny stem") & (table["probe_seed"] == 7000)]["error_cm"].to_numpy()
    assert runs[0] != runs[1]
    # resumable: a second call measures nothing new and returns the same rows
    again = tower_search(
        [tiny], probe_seeds=(7000, 200_000), model_seeds=(0, 1), n_episodes=30, cnn_epochs=1, out=out, progress=False
    )
    assert again["error_cm"].tolist() == table["error_cm"].tolist()
    summary = search_summary(table).set_index("tower")
    assert summary.loc["tiny stem", "runs"] == 4
    mean = table[table["tower"] == "tiny stem"]["near_error_cm"].mean()
    assert np.isclose(summary.loc["tiny stem", "near_error_cm"], mean, equal_nan=True)
    ratio = summary.loc["tiny stem", "near_error_cm"] / summary.loc["pixel CNN", "near_error_cm"]
    assert np.isclose(summary.loc["tiny stem", "ratio_to_cnn"], ratio, equal_nan=True)


def test_stage1_gate_runs_stage_one_once_and_reads_its_frozen_tokens(tmp_path):
    from dataclasses import replace

    from vlm2vla_lab.core.errors import SettingsMismatch
    from vlm2vla_lab.pretraining.pretrain import PRESETS
    from vlm2vla_lab.pretraining.tower_search import stage1_gate, stage1_head_reader, stage1_heads, stage1_model

    cfg = replace(
        PRESETS["stem"],
        name="tiny_stem",
        micro={**dict(TINY_STEM.__dict__), "stem_channels": (8, 16, 32)},
        vision_steps=2,
        vision_scenes=6,
        vision_batch_size=4,
    )
    out = tmp_path / "gate.csv"
    table = stage1_gate(
        [cfg], seeds=(0,), n_episodes=24, reader_epochs=1, include_shipped=False, root=tmp_path, out=out, progress=False
    )
    assert len(table) == 1 and table.loc[0, "tower"] == "tiny_stem" and table.loc[0, "error_cm"] > 0
    row = table.loc[0]
    assert bool(row["passes"]) == bool(row["near_error_cm"] <= 2.0 and row["near_within_capture"] >= 0.8)
    state = torch.load(tmp_path / "tiny_stem_s0" / "vision_stage.pt", weights_only=False)
    assert "position_head" in state  # stage 1 regressed the positions
    # the diagnostic reader: stage 1's own position head on the probe's held-out states, nothing fitted
    read = stage1_head_reader([cfg], seeds=(0,), n_episodes=24, root=tmp_path, out=tmp_path / "h.csv", progress=False)
    assert len(read) == 1 and read.loc[0, "reader"] == "stage 1's position head"
    assert read.loc[0, "test_states"] == row["test_states"] and read.loc[0, "error_cm"] > 0
    again = stage1_head_reader([cfg], seeds=(0,), n_episodes=24, root=tmp_path, out=tmp_path / "h.csv", progress=False)
    assert again["error_cm"].tolist() == read["error_cm"].tolist()  # reused from the CSV
    heads = stage1_heads(tmp_path)  # its held-out evaluations, one row per run and step
    assert set(heads["run"]) == {"tiny_stem_s0"} and heads["step"].tolist() == [1, 2]
    assert (heads[["carrot_cm", "gripper_cm"]] > 0).all().all()
    # reused, not run again; another config under the same name is refused
    again = stage1_gate(
        [cfg], seeds=(0,), n_episodes=24, reader_epochs=1, include_shipped=False, root=tmp_path, out=out, progress=False
    )
    assert again["error_cm"].tolist() == table["error_cm"].tolist()
    # the reader fitted on more episodes: a row of its own, more rows fitted, the same held-out states
    more = stage1_gate(
        [cfg],
        seeds=(0,),
        n_episodes=24,
        reader_epochs=1,
        include_shipped=False,
        root=tmp_path,
        out=out,
        progress=False,
        fit_episodes=24,
    )
    assert more["fit_episodes"].fillna(0).tolist() == [0, 24]
    assert more.loc[1, "n_fit"] > more.loc[0, "n_fit"] and more.loc[1, "test_states"] == more.loc[0, "test_states"]
    with pytest.raises(SettingsMismatch):
        stage1_model(replace(cfg, rendering="shadows"), 0, root=tmp_path, progress=False)


def test_a_stage_one_without_position_targets_has_no_head_to_read_with(tmp_path):
    from vlm2vla_lab.pretraining.tower_search import stage1_position_head

    torch.save({"model": {}}, tmp_path / "vision_stage.pt")
    with pytest.raises(ValueError, match="no position targets"):
        stage1_position_head(tmp_path, model=None)
