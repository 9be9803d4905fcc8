import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from vlm2vla_lab.data.synthetic import SyntheticConfig, synthetic_trajectories


@pytest.fixture(scope="session")
def small_trajectories():
    """Twelve scripted demonstrations at 32 px (seeds 100..111)."""
    return synthetic_trajectories(12, seed=100, cfg=SyntheticConfig(image_size=32))


@pytest.fixture(scope="session")
def tiny_smolvlm_dir(tmp_path_factory):
    """A tiny randomly initialised SmolVLM (Idefics3 with a Llama text model) saved with its processor."""
    import torch
    from transformers import (
        Idefics3Config,
        Idefics3ForConditionalGeneration,
        Idefics3ImageProcessorPil,
        Idefics3Processor,
        LlamaConfig,
    )

    from vlm2vla_lab.models.micro import train_tokenizer

    tmp_path = tmp_path_factory.mktemp("tiny_smolvlm")
    tok = train_tokenizer(["hello world what colour is the carrot"] * 20, 400)
    tok.add_special_tokens(
        {"additional_special_tokens": ["<image>", "<fake_token_around_image>", "<global-img>", "<end_of_utterance>"]}
    )
    text = LlamaConfig(
        vocab_size=len(tok),
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        pad_token_id=tok.pad_token_id,
    )
    vision = dict(
        hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4, image_size=32, patch_size=8
    )
    cfg = Idefics3Config(
        text_config=text.to_dict(),
        vision_config=vision,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        scale_factor=2,
    )
    torch.manual_seed(0)
    template = (
        "{{ bos_token }}{% for m in messages %}{{ m['role'] | capitalize }}:{% for c in m['content'] %}{% if c['type'] == 'image' %}<image>"
        "{% else %}{{ c['text'] }}{% endif %}{% endfor %}<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}Assistant:{% endif %}"
    )
    proc = Idefics3Processor(
        image_processor=Idefics3ImageProcessorPil(
            size={"longest_edge": 32}, max_image_size={"longest_edge": 32}, do_image_splitting=False
        ),
        tokenizer=tok,
        chat_template=template,
        image_seq_len=4,
    )
    Idefics3ForConditionalGeneration(cfg).save_pretrained(tmp_path)
    proc.save_pretrained(tmp_path)
    return tmp_path


#: The tiers by file: every test of these files carries the marker (and the slow one).
FILE_TIERS = {"test_browser.py": "browser", "test_faults.py": "faults", "test_notebooks.py": "notebook"}
#: Tests over about 10 s here (``make test``'s ``--durations``), by node name without parameters.
SLOW: set[str] = set()


def pytest_collection_modifyitems(config, items):
    """Mark the tiers: ``browser``, ``faults`` and ``notebook`` by file (and by the notebook marker a
    test carries), and ``slow`` for those and for the tests in ``SLOW``; ``make test-fast`` runs
    ``-m "not slow"``."""
    for item in items:
        tier = FILE_TIERS.get(item.path.name)
        if tier:
            item.add_marker(getattr(pytest.mark, tier))
        name = f"{item.path.name}::{item.originalname}"
        if tier or item.get_closest_marker("notebook") or name in SLOW:
            item.add_marker(pytest.mark.slow)
