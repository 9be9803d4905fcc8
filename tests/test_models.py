"""The loader, the micro tokenizer and model, and two other architectures on tiny random configs."""

import json

import numpy as np
import pytest
import torch

from vlm2vla_lab.models.loader import ModelNotFound, chat_prompt, encode, generate, load
from vlm2vla_lab.models.micro import MicroConfig, build_micro, micro_dir, train_tokenizer


@pytest.fixture(scope="module")
def micro():
    return load("micro")


def test_micro_is_a_tiny_gemma3_vlm(micro):
    model, processor = micro
    assert type(model).__name__ == "Gemma3ForConditionalGeneration"
    n = sum(p.numel() for p in model.parameters())
    assert 2e6 <= n <= 10e6, n
    cfg = model.config
    assert cfg.mm_tokens_per_image == 16 and cfg.vision_config.image_size == 64
    assert type(processor.image_processor).__name__ == "Gemma3ImageProcessorPil"
    saved = json.loads((micro_dir() / "micro_config.json").read_text())
    assert saved["mm_tokens_per_image"] == 16


def test_micro_generates_from_an_image_and_text(micro):
    model, processor = micro
    image = np.zeros((96, 96, 3), np.uint8)
    out = generate(
        model,
        processor,
        ["What colour is the carrot?", "How many objects are on the counter?"],
        [[image], [image]],
        max_new_tokens=5,
    )
    assert len(out) == 2 and all(isinstance(o, str) for o in out)
    again = generate(model, processor, ["What colour is the carrot?"], [[image]], max_new_tokens=5)
    assert again[0] == out[0]  # greedy decoding is deterministic and batching does not change it
    prompt = chat_prompt(processor, "hi", n_images=1)
    assert prompt == "<bos><start_of_turn>user\n<start_of_image>hi<end_of_turn>\n<start_of_turn>model\n"
    enc = encode(processor, [prompt], [[image]])
    ids = enc["input_ids"][0].tolist()
    assert ids.count(processor.tokenizer.convert_tokens_to_ids("<image_soft_token>")) == 16
    assert enc["token_type_ids"][0].sum() == 16  # Gemma-3 needs token_type_ids for its image tokens


def test_micro_tokenizer(micro):
    tok = micro[1].tokenizer
    for text in [
        "pick up the carrot",
        "recoger la zanahoria",
        "拿起胡萝卜",
        "गाजर उठाओ",
        "[[-0.002, -0.004, -0.023, 1.0]]",
    ]:
        ids = tok(text, add_special_tokens=False)["input_ids"]
        assert tok.unk_token_id not in ids and tok.decode(ids) == text
    digits = tok.convert_ids_to_tokens(tok("0.045", add_special_tokens=False)["input_ids"])
    assert digits == ["0", ".", "0", "4", "5"]  # digits split one by one
    unused = [t for t in tok.get_vocab() if t.startswith("<unused")]
    assert len(unused) >= 100
    for t in (
        "<bos>",
        "<eos>",
        "<pad>",
        "<start_of_turn>",
        "<end_of_turn>",
        "<start_of_image>",
        "<end_of_image>",
        "<image_soft_token>",
    ):
        assert t in tok.get_vocab()


def test_unused_tokens_never_occur_in_the_tokenizer_corpus():
    from vlm2vla_lab.models.micro import tokenizer_corpus

    texts = tokenizer_corpus(n_scenes=50)
    assert texts and not any("<unused" in t for t in texts)
    assert any("zanahoria" in t for t in texts) and any(t.startswith("[[") for t in texts)


def test_micro_config_checks_the_image_token_grid():
    with pytest.raises(ValueError, match="perfect square"):
        MicroConfig(mm_tokens_per_image=12)
    with pytest.raises(ValueError, match="pool evenly"):
        MicroConfig(image_size=64, patch_size=16, mm_tokens_per_image=9)


def test_build_micro_is_deterministic():
    tok = train_tokenizer(["what colour is the carrot", "拿起胡萝卜"] * 30, 400)
    cfg = MicroConfig(
        hidden_size=32,
        intermediate_size=64,
        head_dim=16,
        num_hidden_layers=1,
        vision_hidden_size=32,
        vision_layers=1,
        vision_intermediate_size=64,
    )
    a, _ = build_micro(tok, cfg, seed=3)
    b, _ = build_micro(tok, cfg, seed=3)
    c, _ = build_micro(tok, cfg, seed=4)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    key = next(k for k in sa if "q_proj" in k)
    assert torch.equal(sa[key], sb[key]) and not torch.equal(sa[key], sc[key])


# --- errors -------------------------------------------------------------------------------------


def test_unknown_name_lists_the_choices():
    with pytest.raises(ModelNotFound, match="micro, micro-untrained, smollm2-135m"):
        load("mega")


def test_folder_without_files(tmp_path):
    with pytest.raises(ModelNotFound, match="no config.json"):
        load(tmp_path)
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(ModelNotFound, match="no weights"):
        load(tmp_path)


def test_offline_hub_id_says_it_would_need_a_download(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(ModelNotFound, match="HF_HUB_OFFLINE=1"):
        load("google/gemma-3-4b-it-does-not-exist-here")


def test_adapter_folder_is_checked(tmp_path):
    with pytest.raises(ModelNotFound, match="adapter_config.json"):
        load("micro", adapter=tmp_path)


# --- other architectures on tiny random configs --------------------------------------------------


def test_tiny_random_gemma3_folder_with_a_lora_adapter_round_trip(tmp_path):
    from peft import LoraConfig, get_peft_model

    tok = train_tokenizer(["what colour is the carrot", "how many objects"] * 30, 400)
    cfg = MicroConfig(
        hidden_size=32,
        intermediate_size=64,
        head_dim=16,
        num_hidden_layers=2,
        vision_hidden_size=32,
        vision_layers=1,
        vision_intermediate_size=64,
        image_size=32,
        patch_size=8,
        mm_tokens_per_image=4,
    )
    model, processor = build_micro(tok, cfg, seed=0)
    model.save_pretrained(tmp_path / "base")
    processor.save_pretrained(tmp_path / "base")
    base, proc = load(tmp_path / "base")
    image = np.full((32, 32, 3), 128, np.uint8)
    assert isinstance(generate(base, proc, "What colour?", [image], max_new_tokens=3), str)
    # the paper's LoRA targets (App. E): attention and MLP projections of the language model only
    lcfg = LoraConfig(
        r=4,
        lora_alpha=8,
        target_modules=r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|up_proj|down_proj|gate_proj)",
    )
    peft_model = get_peft_model(base, lcfg)
    names = [n for n, _ in peft_model.named_parameters() if "lora_" in n]
    assert names and all("language_model" in n for n in names) and not any("vision" in n for n in names)
    torch.manual_seed(1)
    for n, p in peft_model.named_parameters():
        if "lora_B" in n:
            p.data.normal_(0, 0.5)  # make the adapter matter
    enc = encode(proc, [chat_prompt(proc, "What colour?", 1)], [[image]])
    with torch.no_grad():
        want = peft_model(**enc).logits
    peft_model.save_pretrained(tmp_path / "lora")
    reloaded, proc2 = load(tmp_path / "base", adapter=tmp_path / "lora")
    with torch.no_grad():
        got = reloaded(**encode(proc2, [chat_prompt(proc2, "What colour?", 1)], [[image]])).logits
        plain = load(tmp_path / "base")[0](**enc).logits
    assert torch.allclose(got, want, atol=1e-5)
    assert not torch.allclose(plain, want, atol=1e-3)  # the adapter changed the model


def test_tiny_random_idefics3_smolvlm_architecture(tiny_smolvlm_dir):
    model, processor = load(tiny_smolvlm_dir)
    assert type(model).__name__ == "Idefics3ForConditionalGeneration"
    a = generate(model, processor, "What colour?", [np.zeros((32, 32, 3), np.uint8)], max_new_tokens=4)
    b = generate(model, processor, "What colour?", [np.full((32, 32, 3), 255, np.uint8)], max_new_tokens=4)
    assert isinstance(a, str) and isinstance(b, str)
    assert chat_prompt(processor, "hi", 1).endswith("User:<image>hi<end_of_utterance>\nAssistant:")


def test_smollm2_loads_from_the_packaged_gguf():
    model, tok = load("smollm2-135m")
    assert type(model).__name__ == "LlamaForCausalLM"
    assert 130e6 < sum(p.numel() for p in model.parameters()) < 140e6
    answer = generate(model, tok, "Complete: one, two, three, four,", max_new_tokens=4)
    assert isinstance(answer, str) and answer  # a real pretrained model answers with text


def test_loading_a_small_checkpoint_shows_no_progress_bar_and_leaves_the_setting_as_it_was(capsys):
    """A bar that is gone a moment later leaves a dead widget in a notebook; big checkpoints keep theirs."""
    from transformers.utils import logging as hf_logging

    from vlm2vla_lab.models.loader import load

    assert hf_logging.is_progress_bar_enabled()
    load("micro")
    assert "Loading weights" not in capsys.readouterr().err
    assert hf_logging.is_progress_bar_enabled()
