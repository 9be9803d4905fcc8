"""Fine-tuning (TRL + PEFT) on a tiny random Gemma-3 VLM: LoRA and full, language and tokens."""

import json
import shlex

import numpy as np
import pytest
import torch
import yaml
from tiny import TINY

from vlm2vla_lab.core.actions import TokenActionCodec
from vlm2vla_lab.core.storage import read_jsonl
from vlm2vla_lab.data.annotators import RuleAnnotator
from vlm2vla_lab.data.relabel import annotate_trajectory
from vlm2vla_lab.models.loader import load
from vlm2vla_lab.models.micro import build_micro, save_micro
from vlm2vla_lab.training.config import PRESETS
from vlm2vla_lab.training.finetune import (
    adapter_bytes,
    checkpoints,
    finetune,
    launch_command,
    load_checkpoint,
    load_run,
    lora_target_regex,
    merge_and_export,
    read_run_metrics,
    split_dlan,
    sweep_lr,
)
from vlm2vla_lab.training.recipes import compare_variants, ship_run
from vlm2vla_lab.training.validation import score_chunks


@pytest.fixture(scope="module")
def tiny_base(tmp_path_factory):
    _, processor = load("micro-untrained")
    model, processor = build_micro(processor.tokenizer, TINY, seed=0)
    return str(save_micro(model, processor, tmp_path_factory.mktemp("tiny_base"), TINY))


@pytest.fixture(scope="module")
def dlan(small_trajectories):
    return [annotate_trajectory(t, RuleAnnotator()) for t in small_trajectories[:6]]


def test_lora_targets_only_the_language_model(tiny_base):
    from peft import LoraConfig, get_peft_model

    model, _ = load(tiny_base)
    regex = lora_target_regex(model)
    peft = get_peft_model(model, LoraConfig(r=4, lora_alpha=8, target_modules=regex))
    wrapped = [n for n, m in peft.named_modules() if hasattr(m, "lora_A") and "lora_" not in n.split(".")[-1]]
    assert wrapped and not any("vision" in n for n in wrapped)
    kinds = {n.split(".")[-1] for n in wrapped}
    assert kinds == {"q_proj", "k_proj", "v_proj", "o_proj", "up_proj", "down_proj", "gate_proj"}
    assert all(".language_model." in n for n in wrapped)


def test_lora_targets_smolvlm_text_model_only(tiny_smolvlm_dir):
    from peft import LoraConfig, get_peft_model

    model, _ = load(str(tiny_smolvlm_dir))
    assert any("vision_model" in n and n.endswith("q_proj") for n, _ in model.named_modules())  # SigLIP has q/k/v too
    peft = get_peft_model(model, LoraConfig(r=4, lora_alpha=8, target_modules=lora_target_regex(model)))
    wrapped = [n for n, m in peft.named_modules() if hasattr(m, "lora_A") and "lora_" not in n.split(".")[-1]]
    assert {n.split(".")[-1] for n in wrapped} == {
        "q_proj",
        "k_proj",
        "v_proj",
        "o_proj",
        "up_proj",
        "down_proj",
        "gate_proj",
    }
    assert all(".text_model." in n and "vision" not in n for n in wrapped)


def test_split_keeps_whole_trajectories_apart(dlan):
    train, val = split_dlan(dlan, 0.34, seed=0)
    assert len(val) == 2 and len(train) == 4
    assert not {t.trajectory_id for t in train} & {t.trajectory_id for t in val}
    assert [t.trajectory_id for t in split_dlan(dlan, 0.34, seed=0)[1]] == [t.trajectory_id for t in val]
    with pytest.raises(TypeError, match="D_lan"):
        split_dlan([{"not": "a trajectory"}])


def test_score_chunks():
    target = "[[0.01, 0.0, -0.02, 1.0], [0.01, 0.0, 0.0, 0.0]]"  # total displacement (0.02, 0, -0.02), gripper 0
    got = score_chunks(["[[0.02, 0.0, -0.02, 0.0]]", "not an action", "[[0.02, 0.03, 0.01, 1.0]]"], [target] * 3)
    assert got["n"] == 3 and got["valid"] == pytest.approx(2 / 3)
    assert got["mae"] == pytest.approx(np.mean([0.0, np.mean([0.0, 0.03, 0.03])]))
    assert got["gripper"] == pytest.approx(0.5)
    codec = TokenActionCodec.gemma3()
    assert score_chunks([codec.encode(target)], [codec.encode(target)], codec)["mae"] == 0.0


def test_lora_language_run_is_a_standard_peft_adapter_and_resumes(tiny_base, dlan, tmp_path):
    cfg = PRESETS["quick"]
    whole = finetune(tiny_base, dlan, "lora", "language", cfg, seed=0, out_dir=tmp_path / "whole", progress=False)
    assert (whole / "DONE").exists() and (whole / "adapter" / "adapter_config.json").exists()
    logs, actions = read_run_metrics(whole)
    assert len(logs) == cfg.max_steps and np.isfinite(logs["loss"]).all()
    assert actions.iloc[-1]["n"] == cfg.eval_actions and 0 <= actions.iloc[-1]["valid"] <= 1
    config = json.loads((whole / "config.json").read_text())
    assert (
        config["method"] == "lora"
        and config["lr"] == cfg.default_lr["lora"]
        and not set(config["train_trajectories"]) & set(config["val_trajectories"])
    )
    assert 0 < adapter_bytes(whole) < 2e6

    from peft import PeftModel

    base, processor = load(tiny_base)
    peft = PeftModel.from_pretrained(base, str(whole / "adapter"))
    assert any("lora_A" in n for n, _ in peft.named_parameters())
    merged = merge_and_export(whole, tmp_path / "merged")
    m2, _ = load(str(merged))
    ids = processor.tokenizer("pick up the carrot", return_tensors="pt")["input_ids"]
    with torch.no_grad():
        assert torch.allclose(peft(input_ids=ids).logits, m2(input_ids=ids).logits, atol=1e-4)
        base0, _ = load(tiny_base)
        assert not torch.allclose(
            base0(input_ids=ids).logits, m2(input_ids=ids).logits, atol=1e-6
        )  # training changed it

    # shipped: the files a policy needs, the command that remakes it, no absolute path of this machine
    from vlm2vla_lab.evaluation.closed_loop import resolve_policy
    from vlm2vla_lab.policy.policies import HierarchicalPolicy
    from vlm2vla_lab.training.recipes import shipped_policies

    shipped = ship_run(whole, tmp_path / "policies" / "mine", command="make policies")
    assert sorted(p.name for p in shipped.iterdir()) == ["COMMAND", "DONE", "adapter", "config.json", "metrics.jsonl"]
    assert (
        json.loads((shipped / "adapter" / "adapter_config.json").read_text())["base_model_name_or_path"]
        == config["base"]
    )
    assert str(tmp_path / "whole") not in "".join(
        p.read_text(errors="ignore") for p in shipped.rglob("*") if p.is_file() and p.suffix != ".safetensors"
    )
    assert shipped_policies(tmp_path / "policies") == {"mine": shipped}
    name, factory = resolve_policy("mine", root=tmp_path / "policies")
    policy = factory()
    assert (
        name == "mine" and isinstance(policy, HierarchicalPolicy) and policy.constrained and policy.verifier is not None
    )
    with pytest.raises(ValueError, match="has not finished"):
        ship_run(tmp_path / "policies", tmp_path / "x")
    with pytest.raises(KeyError, match="neither a policy name"):
        resolve_policy("nothing-here", root=tmp_path / "policies")

    pieces = tmp_path / "pieces"
    finetune(tiny_base, dlan, "lora", "language", cfg, seed=0, out_dir=pieces, progress=False, stop_at=3)
    assert not (pieces / "DONE").exists() and any((pieces / "trainer").glob("checkpoint-3"))
    finetune(tiny_base, dlan, "lora", "language", cfg, seed=0, out_dir=pieces, progress=False)
    a, b = read_run_metrics(whole)[0], read_run_metrics(pieces)[0]
    assert list(b["step"]) == list(a["step"]) and np.allclose(a["loss"], b["loss"], rtol=1e-4)
    assert (
        finetune(tiny_base, dlan, "lora", "language", cfg, seed=0, out_dir=pieces, progress=False) == pieces
    )  # finished: returns at once
    # killed after its last checkpoint, before the adapter was saved: it is the checkpoint's, the same weights
    import shutil

    shutil.rmtree(pieces / "adapter")
    (pieces / "DONE").unlink()
    finetune(tiny_base, dlan, "lora", "language", cfg, seed=0, out_dir=pieces, progress=False)
    weights = "adapter/adapter_model.safetensors"
    assert (pieces / weights).read_bytes() == (whole / weights).read_bytes()
    assert [r["event"] for r in read_jsonl(pieces / "metrics.jsonl")].count("val") == 1
    with pytest.raises(ValueError, match="other settings"):
        finetune(tiny_base, dlan, "lora", "language", cfg, seed=0, out_dir=pieces, lr=0.5, progress=False)
    with pytest.raises(ValueError, match="other D_lan"):
        finetune(
            tiny_base,
            dlan[:5],
            "lora",
            "language",
            cfg,
            seed=0,
            out_dir=tmp_path / "partial",
            progress=False,
            stop_at=1,
        )
        finetune(tiny_base, dlan[1:], "lora", "language", cfg, seed=0, out_dir=tmp_path / "partial", progress=False)


def test_full_tokens_run_writes_its_codec_and_model(tiny_base, dlan, tmp_path):
    run = finetune(
        tiny_base, dlan, "full", "tokens", PRESETS["quick"], seed=1, out_dir=tmp_path / "full", progress=False
    )
    codec = TokenActionCodec.from_json((run / "codec.json").read_text())
    from vlm2vla_lab.models.logprobs import least_likely_tokens

    base, processor = load(tiny_base)
    assert codec == least_likely_tokens(base, processor.tokenizer)[1]  # the base model's own ten least likely tokens
    model, processor, codec2 = load_run(run)
    assert codec2 == codec and (run / "model" / "config.json").exists()
    steps = [step for step, _ in checkpoints(run)]
    assert steps == [3, 6]
    last, last_proc = load_checkpoint(run, checkpoints(run)[-1][1])
    ids = processor.tokenizer("pick up the carrot", return_tensors="pt")["input_ids"]
    with torch.no_grad():
        assert torch.allclose(
            last(input_ids=ids).logits, model(input_ids=ids).logits, atol=1e-6
        )  # step 6 is the final model
        first, _ = load_checkpoint(run, checkpoints(run)[0][1])
        assert not torch.allclose(first(input_ids=ids).logits, model(input_ids=ids).logits, atol=1e-6)
    assert last_proc.tokenizer("carrot")["input_ids"] == processor.tokenizer("carrot")["input_ids"]
    logs, _ = read_run_metrics(run)
    assert (
        json.loads((run / "config.json").read_text())["lr"] == PRESETS["quick"].default_lr["full"]
        and len(logs) == PRESETS["quick"].max_steps
    )


def test_sweep_picks_the_lowest_validation_loss(tiny_base, dlan, tmp_path):
    best, table = sweep_lr(tiny_base, dlan, "lora", "language", "quick", out_root=tmp_path)
    assert list(table.lr) == list(PRESETS["quick"].sweep_lrs["lora"]) and np.isfinite(table.val_loss).all()
    assert best == table.lr[table.val_loss.idxmin()]
    again, table2 = sweep_lr(
        tiny_base, dlan, "lora", "language", "quick", out_root=tmp_path
    )  # finished points are reused
    assert again == best and table2.equals(table)


def test_compare_variants_in_two_processes_matches_one_after_the_other(tiny_base, dlan, tmp_path):
    """workers=2 trains the variants in spawned processes: the same runs, rates and sweep table as
    in this process (up to the float rounding of another thread count), and a rerun reuses them."""
    variants = [("lora", "language"), ("full", "tokens")]
    runs1, best1, sweeps1 = compare_variants(
        tiny_base, dlan, "quick", 0, root=tmp_path / "one", variants=variants, progress=False
    )
    runs2, best2, sweeps2 = compare_variants(
        tiny_base, dlan, "quick", 0, root=tmp_path / "two", variants=variants, progress=False, workers=2
    )
    assert list(runs2) == variants and best1 == best2
    assert list(sweeps2.variant) == list(sweeps1.variant) and np.allclose(sweeps2.val_loss, sweeps1.val_loss, rtol=1e-3)
    for key in variants:
        d1, d2 = (json.loads((r[key] / "DONE").read_text()) for r in (runs1, runs2))
        assert d1["steps"] == d2["steps"] and abs(d1["val_loss"] - d2["val_loss"]) < 1e-3 * abs(d1["val_loss"])
    stamp = (runs2[variants[0]] / "DONE").stat().st_mtime_ns
    again, _, _ = compare_variants(
        tiny_base, dlan, "quick", 0, root=tmp_path / "two", variants=variants, progress=False, workers=2
    )
    assert again == runs2 and (again[variants[0]] / "DONE").stat().st_mtime_ns == stamp


def parts_trainer(base, dlan, cfg, out):
    """The trainer ``finetune`` builds, from its parts (``training.trainer``), not run."""
    from vlm2vla_lab.training.trainer import lora_config, run_schedule, sft_config, sft_rows, sft_trainer

    model, processor = load(base)
    train, val = split_dlan(dlan, cfg.val_fraction, seed=0)
    rows, _ = sft_rows(cfg, train, val, "language", None, seed=0)
    accum, total = run_schedule(cfg, len(rows))
    args = sft_config(cfg, out, cfg.default_lr["lora"], accum, total, seed=0, progress=False)
    return sft_trainer(cfg, model, processor, rows, args, lora_config(cfg, model), progress=False)


def test_length_grouped_batches_hold_every_row_once_with_less_padding(tiny_base, dlan, tmp_path):
    """TrainConfig.group_by_length: the same rows in one epoch, batched by length, so that far less
    of each batch is padding than with shuffled batches; the run trains and finishes as any other."""
    from dataclasses import replace

    stats = {}
    for grouped in (False, True):
        cfg = replace(PRESETS["quick"], max_steps=-1, epochs=1.0, batch_size=4, group_by_length=grouped, eval_actions=0)
        trainer = parts_trainer(tiny_base, dlan, cfg, tmp_path / str(grouped))
        real = padded = rows = 0
        for batch in trainer.get_train_dataloader():
            real, padded, rows = (
                real + int(batch["attention_mask"].sum()),
                padded + batch["input_ids"].numel(),
                rows + len(batch["input_ids"]),
            )
        stats[grouped] = (rows, real, 1 - real / padded)
    assert stats[True][:2] == stats[False][:2]  # the same rows and tokens
    assert stats[True][2] < 0.5 * stats[False][2], stats  # padding share at least halved
    cfg = replace(PRESETS["quick"], group_by_length=True)
    run = finetune(tiny_base, dlan, "lora", "language", cfg, out_dir=tmp_path / "run", progress=False)
    assert json.loads((run / "config.json").read_text())["group_by_length"] is True and (run / "DONE").exists()


def test_paper_preset_is_app_e_and_the_launch_command_is_well_formed():
    p = PRESETS["paper"]
    assert (p.lora_r, p.lora_alpha, p.default_lr["lora"], p.scheduler, p.epochs, p.effective_batch, p.max_length) == (
        16,
        32,
        5e-5,
        "linear",
        1.0,
        8,
        1024,
    )
    cmd = launch_command("runs/dlan_bridge", num_gpus=4)
    assert cmd[:2] == ["accelerate", "launch"] and cmd[cmd.index("--num_processes") + 1] == "4"
    cfg = yaml.safe_load(open(cmd[cmd.index("--config_file") + 1]))
    ds = json.load(open(cfg["deepspeed_config"]["deepspeed_config_file"]))
    assert cfg["distributed_type"] == "DEEPSPEED" and ds["zero_optimization"]["stage"] == 2
    from typer.testing import CliRunner

    from vlm2vla_lab.cli import app

    tail = cmd[cmd.index("finetune") :]
    help_text = CliRunner().invoke(app, ["finetune", "--help"]).output
    for flag in [t for t in tail if t.startswith("--")]:
        assert flag in help_text, flag
    assert shlex.join(cmd).count("gemma-3-12b-it") == 1
    with pytest.raises(ValueError):
        launch_command("x", method="qlora")


def test_new_token_ids_are_the_robot_tokens_the_mini_internet_never_shows(dlan):
    from vlm2vla_lab.data.sft import build_examples
    from vlm2vla_lab.pretraining.minibench import load_benchmark
    from vlm2vla_lab.training.trainer import new_token_ids

    _, processor = load("micro")
    tok = processor.tokenizer
    rows = build_examples(dlan[:3], pil=False)
    ids = new_token_ids(processor, rows, n_scenes=200)
    names = set(tok.convert_ids_to_tokens(ids))
    assert {"Grasp", "Ġ[", "ĠGripper"} <= names  # step names, list brackets, plan phrases
    bench = load_benchmark().select(range(300))
    in_bench = {
        i
        for q, a in zip(bench["question"], bench["answer"])
        for i in tok(f"{q} {a}", add_special_tokens=False)["input_ids"]
    }
    assert not in_bench & set(ids)  # every token MiniBench uses keeps the base's row
    assert not set(ids) & set(tok.all_special_ids)


def test_lora_with_new_token_rows_trains_those_rows_and_no_other(tiny_base, dlan, tmp_path):
    from dataclasses import replace

    from vlm2vla_lab.core.errors import UserInputError

    cfg = replace(PRESETS["quick"], new_token_rows=True)
    run = finetune(tiny_base, dlan, "lora", "language", cfg, seed=0, out_dir=tmp_path / "rows", progress=False)
    ids = json.loads((run / "config.json").read_text())["new_token_ids"]
    assert ids and json.loads((run / "adapter" / "adapter_config.json").read_text())["trainable_token_indices"]
    base, _ = load(tiny_base)
    tuned, _, _ = load_run(run, merge=True)
    before, after = base.get_input_embeddings().weight, tuned.get_input_embeddings().weight
    changed = (before - after).abs().sum(-1) > 0
    assert changed[ids].all() and changed.sum() == len(ids)
    assert torch.equal(tuned.get_output_embeddings().weight, after)  # still tied: the LM head moved with them
    with pytest.raises(UserInputError, match="applies to LoRA"):
        finetune(tiny_base, dlan, "full", "language", cfg, seed=0, out_dir=tmp_path / "full-rows", progress=False)


def test_kind_repeats_give_the_policy_stages_more_rows_and_are_part_of_the_run(tiny_base, dlan, tmp_path):
    from dataclasses import replace

    from vlm2vla_lab.core.errors import SettingsMismatch, UserInputError
    from vlm2vla_lab.data.sft import build_examples
    from vlm2vla_lab.training.recipes import POLICY_RECIPES
    from vlm2vla_lab.training.trainer import repeat_kinds

    rows = build_examples(dlan, pil=False)
    count = {k: sum(r["kind"] == k for r in rows) for k in ("subtask", "action", "direction")}
    got = repeat_kinds(rows, {"action": 3, "direction": 0})
    assert sum(r["kind"] == "action" for r in got) == 3 * count["action"]
    assert sum(r["kind"] == "subtask" for r in got) == count["subtask"] and not any(
        r["kind"] == "direction" for r in got
    )
    with pytest.raises(UserInputError, match="whole number"):
        repeat_kinds(rows, {"action": 1.5})
    # a recipe's stage_repeats reach its TrainConfig for its own stages only; 1 adds nothing
    assert POLICY_RECIPES["vlm2vla"].config().kind_repeats == {}
    assert replace(POLICY_RECIPES["vlm2vla"], stage_repeats=3).config().kind_repeats == {
        "subtask": 3,
        "motion": 3,
        "action": 3,
    }
    assert replace(POLICY_RECIPES["reactive"], stage_repeats=2).config().kind_repeats == {"reactive": 2}
    # the run records them, counts the repeated rows, and refuses to resume with others
    cfg = replace(PRESETS["quick"], kinds=("subtask", "action"), kind_repeats={"action": 2})
    run = finetune(tiny_base, dlan, "lora", "language", cfg, seed=0, out_dir=tmp_path / "rep", progress=False)
    config = json.loads((run / "config.json").read_text())
    once = build_examples(split_dlan(dlan, cfg.val_fraction, 0)[0], kinds=cfg.kinds, pil=False)
    assert config["kind_repeats"] == {"action": 2}
    assert config["n_train_rows"] == len(once) + sum(r["kind"] == "action" for r in once)
    with pytest.raises(SettingsMismatch, match="kind_repeats"):
        finetune(
            tiny_base,
            dlan,
            "lora",
            "language",
            replace(cfg, kind_repeats={"action": 3}),
            seed=0,
            out_dir=tmp_path / "rep",
            progress=False,
        )


def test_the_collator_puts_the_loss_on_the_completion_only(dlan):
    """finetune.sft_collator is TRL's vision collator as SFTTrainer builds it: every prompt token's
    label is -100, and the trained tokens are exactly the completion and the end of the turn."""
    from vlm2vla_lab.data.sft import build_examples, completion_text
    from vlm2vla_lab.models import load
    from vlm2vla_lab.training.trainer import label_mask_table, sft_collator, sft_dataset

    _, processor = load("micro-untrained")
    rows = build_examples(dlan[:1], kinds=("action", "subtask"))
    data = sft_dataset(rows, processor)
    batch = sft_collator(processor, "paper")([data[0], data[1]])  # max length 1024: nothing cut
    for r, row in enumerate(rows[:2]):
        table = label_mask_table(batch, processor.tokenizer, r)
        assert table.trained.any() and not table.trained.iloc[0]
        first = int(table.trained.values.argmax())
        assert table.trained.iloc[first:].all()  # one block at the end: the completion
        assert "".join(table.token[table.trained]) == completion_text(row) + "<end_of_turn>\n"
        assert (table.token == "<image_soft_token>").sum() > 0 and not table.trained[
            table.token == "<image_soft_token>"
        ].any()


def test_lora_config_is_app_e():
    from vlm2vla_lab.models import load
    from vlm2vla_lab.training.config import LORA_TARGETS, PRESETS
    from vlm2vla_lab.training.trainer import gradient_accumulation, lora_config, run_schedule

    model, _ = load("micro-untrained")
    lora = lora_config(PRESETS["paper"], model)
    assert (lora.r, lora.lora_alpha) == (16, 32)
    assert all(t in lora.target_modules for t in LORA_TARGETS) and "language_model" in lora.target_modules
    assert getattr(lora, "trainable_token_indices", None) is None
    assert lora_config(PRESETS["paper"], model, [5, 7]).trainable_token_indices == [5, 7]
    assert gradient_accumulation(PRESETS["paper"], world=4) * 4 * PRESETS["paper"].batch_size == 8
    accum, total = run_schedule(PRESETS["paper"], n_rows=80, world=1)
    assert accum == 8 and total == 10  # one epoch of effective batches of 8
