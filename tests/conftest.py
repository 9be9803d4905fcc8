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
#: Tests over 3 s here outside those files (``make test --durations=60`` on an idle machine, 2026-12-25),
#: by node name without parameters; ``make test-fast`` leaves them out.
SLOW: set[str] = {
    "test_conv_stem.py::test_both_vqa_engines_answer_alike_with_a_stem_tower",
    "test_conv_stem.py::test_stage1_gate_runs_stage_one_once_and_reads_its_frozen_tokens",
    "test_conv_stem.py::test_tower_search_rows_and_summary",
    "test_diagnose.py::test_policy_diagnostic_end_to_end_on_the_micro_base",
    "test_evaluate.py::test_suite_resumes_after_an_interruption",
    "test_evaluate.py::test_tradeoff_point_measures_retention_and_success_of_one_run",
    "test_evaluate.py::test_two_workers_give_the_same_rows",
    "test_ladder.py::test_every_rung_runs_and_scores_both_families",
    "test_policy.py::test_constrained_decoding_never_fails_to_parse",
    "test_policy.py::test_lockstep_episodes_under_greedy_decoding_are_the_one_at_a_time_episodes",
    "test_policy.py::test_lockstep_sampled_episodes_are_complete_and_seeded",
    "test_pretrain.py::test_a_run_cut_off_in_stage_one_resumes_it_and_logs_each_step_once",
    "test_pretrain.py::test_a_run_started_from_a_finished_stage_one_goes_on_as_if_it_had_run_it",
    "test_pretrain.py::test_a_tiny_pretraining_learns",
    "test_pretrain.py::test_interrupted_pretraining_resumes_exactly",
    "test_pretrain.py::test_stage_one_with_position_targets_learns_where_things_are",
    "test_pretrain.py::test_staged_pretraining_logs_stage_one_and_resumes_exactly",
    "test_pretrain.py::test_tune_steps_extend_a_finished_run_with_the_tower_training",
    "test_project.py::test_cli_writes_samples_relabels_and_builds_sft",
    "test_project.py::test_papermill_from_the_repository_root_writes_the_presets_figures_beside_the_gallery",
    "test_project.py::test_papermill_sets_a_notebooks_preset_and_seed",
    "test_scale_out.py::test_accelerate_launch_two_processes_trains_one_run_and_one_process_reports",
    "test_train.py::test_compare_variants_in_two_processes_matches_one_after_the_other",
    "test_train.py::test_length_grouped_batches_hold_every_row_once_with_less_padding",
    "test_train.py::test_lora_language_run_is_a_standard_peft_adapter_and_resumes",
    "test_train.py::test_lora_with_new_token_rows_trains_those_rows_and_no_other",
    "test_train.py::test_sweep_picks_the_lowest_validation_loss",
    "test_transfer.py::test_the_ladder_of_the_shipped_policy_measures_every_link",
    "test_vision_probe.py::test_the_rendering_sweep_scores_each_option_on_the_same_states_and_resumes",
    "test_vqa.py::test_both_engines_give_the_same_answers_with_micro",
    "test_vqa.py::test_both_engines_score_alike_when_half_the_answers_are_right",
    "test_vqa.py::test_lmms_eval_finds_the_plugin_through_its_entry_point",
    "test_vqa.py::test_minibench_report_and_the_eval_vqa_command",
    "test_vqa.py::test_pretraining_takes_extra_items_into_its_corpus",
    "test_vqa.py::test_the_minibench_group_runs_in_lmms_eval",
}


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
