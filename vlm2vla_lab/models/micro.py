"""The micro model: a tiny Gemma-3 VLM (SigLIP tower, Gemma-3 text model) and its byte-level BPE
tokenizer, sized so that pretraining and fine-tuning run on a CPU in minutes.

``build_micro_checkpoint`` writes the randomly initialised starting point (``micro-untrained``);
``pretrain.pretrain`` turns it into the base (``micro``) that ``loader.load`` finds.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


# --- the micro tokenizer ------------------------------------------------------------------------

SPECIAL_TOKENS = [
    "<pad>",
    "<eos>",
    "<bos>",
    "<unk>",
    "<start_of_turn>",
    "<end_of_turn>",
    "<start_of_image>",
    "<end_of_image>",
    "<image_soft_token>",
]
N_UNUSED = 128  # the paper's 'least likely tokens' live here: never seen in pretraining

CHAT_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}"
    "{% set role = 'model' if message['role'] == 'assistant' else message['role'] %}"
    "<start_of_turn>{{ role }}\n"
    "{% if message['content'] is string %}{{ message['content'] | trim }}"
    "{% else %}{% for item in message['content'] %}"
    "{% if item['type'] == 'image' %}<start_of_image>{% elif item['type'] == 'text' %}{{ item['text'] | trim }}{% endif %}"
    "{% endfor %}{% endif %}<end_of_turn>\n{% endfor %}"
    "{% if add_generation_prompt %}<start_of_turn>model\n{% endif %}"
)


def train_tokenizer(texts, vocab_size: int = 4096):
    """A byte-level BPE tokenizer (``tokenizers``) with digits split one by one, Gemma-style special
    tokens and ``N_UNUSED`` ``<unusedN>`` tokens; wrapped as a ``PreTrainedTokenizerFast``."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    specials = SPECIAL_TOKENS + [f"<unused{i}>" for i in range(N_UNUSED)]
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Digits(individual_digits=True), pre_tokenizers.ByteLevel(add_prefix_space=False)]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(texts, trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<bos>",
        eos_token="<eos>",
        pad_token="<pad>",
        unk_token="<unk>",
        padding_side="left",
        extra_special_tokens={
            "boi_token": "<start_of_image>",
            "eoi_token": "<end_of_image>",
            "image_token": "<image_soft_token>",
        },
        chat_template=CHAT_TEMPLATE,
    )


def tokenizer_corpus(n_scenes: int = 1500, seed: int = 0) -> list[str]:
    """Text the micro tokenizer is trained on: mini-internet questions and answers (layouts only, no
    rendering), its plain-text facts, and robot text (the paper's prompts, subtask names, action
    chunks) so that later fine-tuning text tokenizes sensibly. The ``<unusedN>`` tokens never occur."""
    import numpy as np

    from ..core import prompts
    from ..core.actions import format_actions, merge_chunk
    from ..data.annotators import RuleAnnotator
    from ..data.synthetic import SyntheticConfig, synthetic_trajectories
    from ..sim.tasks import MULTILINGUAL_INSTRUCTIONS
    from .world import RandomScene, Scene, scene_questions, text_corpus, text_questions

    rng = np.random.default_rng(seed)
    task = RandomScene()
    texts = list(text_corpus())
    for s in range(seed, seed + n_scenes):
        scene = Scene(s, None, task.sample(np.random.default_rng(s)).layout)
        texts += [f"{q['question']} {q['answer']}" for q in scene_questions(scene, rng)]
    texts += [f"{q['question']} {q['answer']}" for q in text_questions(rng, 2000)]
    texts += [v for k, v in vars(prompts).items() if k.isupper() and isinstance(v, str)]
    texts += list(MULTILINGUAL_INSTRUCTIONS.values())
    ann = RuleAnnotator()
    for t in synthetic_trajectories(200, seed=seed, cfg=SyntheticConfig(image_size=8)):
        for st in ann.annotate(t):
            texts += [st.step_description, st.reasoning, st.main_movements, format_actions(merge_chunk(st.actions))]
    return texts


def pretraining_token_ids(processor, n_scenes: int = 2000) -> set[int]:
    """The token ids the micro base's pretraining shows it as inputs: those of the mini-internet's
    text (``world.mini_internet_text``). Fine-tuning trains the embedding rows of the others its rows
    use (``trainer.new_token_ids``)."""
    from .loader import tokenizer_of
    from .world import mini_internet_text

    tok = tokenizer_of(processor)
    return {i for text in mini_internet_text(n_scenes) for i in tok(text, add_special_tokens=False)["input_ids"]}


# --- the micro model ------------------------------------------------------------------------------


#: A projector's initial spread for a tower trained from scratch (``MicroConfig.projector_init_std``):
#: 1 / sqrt(the micro tower's width, 128).
PROJECTOR_INIT_STD = 128**-0.5


@dataclass
class MicroConfig:
    """The micro VLM: a tiny Gemma-3 language model with a tiny SigLIP vision tower.

    64 px images in 8 px patches give 8 x 8 patches, average-pooled to 4 x 4 = 16 image tokens
    (``mm_tokens_per_image`` must be a perfect square). ``stem_channels`` (empty: SigLIP's patchify
    layer) replaces the patch embedding with a convolutional stem of that many stride-2 3 x 3
    convolutions (``conv_stem``; then ``patch_size`` must be 2 ** len(stem_channels)), or with
    ``stem_downsample="maxpool"`` of stride-1 convolutions each followed by 2 x 2 max-pooling;
    ``stem_init`` is how those convolutions start ("lecun", SigLIP's, or "pytorch", nn.Conv2d's).
    ``projector_init_std`` > 0 draws the projector's weight from a normal of that spread;
    0 keeps transformers' Gemma-3 initialisation, which sets it to zero (right for loading a
    checkpoint, but then nothing below the projector gets a gradient at the first step of training
    from scratch).
    """

    hidden_size: int = 192
    num_hidden_layers: int = 4
    num_attention_heads: int = 4
    num_key_value_heads: int = 1
    head_dim: int = 48
    intermediate_size: int = 768
    max_position_embeddings: int = 1024
    sliding_window: int = 512
    vision_hidden_size: int = 128
    vision_layers: int = 3
    vision_heads: int = 4
    vision_intermediate_size: int = 256
    image_size: int = 64
    patch_size: int = 8
    mm_tokens_per_image: int = 16
    stem_channels: tuple = ()
    stem_downsample: str = "stride"
    stem_init: str = "lecun"
    projector_init_std: float = 0.0

    def __post_init__(self):
        self.stem_channels = tuple(int(c) for c in self.stem_channels)
        if self.stem_channels and self.patch_size != 2 ** len(self.stem_channels):
            raise ValueError(
                f"a stem of {len(self.stem_channels)} stride-2 convolutions gives {2 ** len(self.stem_channels)} px cells; "
                f"set patch_size={2 ** len(self.stem_channels)} (got {self.patch_size})"
            )
        side = int(round(self.mm_tokens_per_image**0.5))
        if side * side != self.mm_tokens_per_image:
            raise ValueError(f"mm_tokens_per_image must be a perfect square, got {self.mm_tokens_per_image}")
        if (self.image_size // self.patch_size) % side:
            raise ValueError(f"{self.image_size // self.patch_size} patches per side do not pool evenly to {side}")


PRESETS = {"micro": MicroConfig()}


def gemma3_config(cfg: MicroConfig, tokenizer):
    """A ``Gemma3Config`` for ``cfg`` whose special-token ids come from ``tokenizer``."""
    from transformers import Gemma3Config, Gemma3TextConfig, SiglipVisionConfig

    text = Gemma3TextConfig(
        vocab_size=len(tokenizer),
        hidden_size=cfg.hidden_size,
        intermediate_size=cfg.intermediate_size,
        num_hidden_layers=cfg.num_hidden_layers,
        num_attention_heads=cfg.num_attention_heads,
        num_key_value_heads=cfg.num_key_value_heads,
        head_dim=cfg.head_dim,
        max_position_embeddings=cfg.max_position_embeddings,
        sliding_window=cfg.sliding_window,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        query_pre_attn_scalar=cfg.head_dim,
    )
    vision_kwargs = dict(
        hidden_size=cfg.vision_hidden_size,
        intermediate_size=cfg.vision_intermediate_size,
        num_hidden_layers=cfg.vision_layers,
        num_attention_heads=cfg.vision_heads,
        image_size=cfg.image_size,
        patch_size=cfg.patch_size,
        vision_use_head=False,
    )
    if cfg.stem_channels:
        from .conv_stem import ConvStemSiglipVisionConfig

        vision = ConvStemSiglipVisionConfig(
            stem_channels=list(cfg.stem_channels),
            stem_downsample=cfg.stem_downsample,
            stem_init=cfg.stem_init,
            **vision_kwargs,
        )
    else:
        vision = SiglipVisionConfig(**vision_kwargs)
    return Gemma3Config(
        text_config=text,
        vision_config=vision,
        mm_tokens_per_image=cfg.mm_tokens_per_image,
        boi_token_index=tokenizer.convert_tokens_to_ids("<start_of_image>"),
        eoi_token_index=tokenizer.convert_tokens_to_ids("<end_of_image>"),
        image_token_index=tokenizer.convert_tokens_to_ids("<image_soft_token>"),
    )


def gemma3_processor(tokenizer, cfg: MicroConfig):
    """``Gemma3Processor`` with the PIL image processor (no torchvision) at ``cfg.image_size``."""
    from transformers import Gemma3ImageProcessorPil, Gemma3Processor

    image_processor = Gemma3ImageProcessorPil(
        size={"height": cfg.image_size, "width": cfg.image_size},
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        do_pan_and_scan=False,
    )
    return Gemma3Processor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        chat_template=CHAT_TEMPLATE,
        image_seq_length=cfg.mm_tokens_per_image,
    )


def build_micro(tokenizer, cfg: MicroConfig | None = None, seed: int = 0):
    """A randomly initialised micro VLM and its processor (reproducible from ``seed``)."""
    import torch
    from transformers import Gemma3ForConditionalGeneration

    cfg = cfg or MicroConfig()
    torch.manual_seed(seed)
    model = Gemma3ForConditionalGeneration(gemma3_config(cfg, tokenizer))
    if cfg.projector_init_std:
        with torch.no_grad():
            model.model.multi_modal_projector.mm_input_projection_weight.normal_(0.0, cfg.projector_init_std)
    model.eval()
    return model, gemma3_processor(tokenizer, cfg)


def build_micro_checkpoint(
    out_dir: str | os.PathLike | None = None, cfg: MicroConfig | None = None, seed: int = 0, vocab_size: int = 4096
) -> Path:
    """Train the micro tokenizer and write a randomly initialised micro checkpoint (pretraining
    replaces its weights). Deterministic in ``seed``."""
    tokenizer = train_tokenizer(tokenizer_corpus(seed=seed), vocab_size)
    cfg = cfg or MicroConfig()
    model, processor = build_micro(tokenizer, cfg, seed)
    return save_micro(model, processor, out_dir or micro_dir(pretrained=False), cfg)


def micro_dir(pretrained: bool = False) -> Path:
    """Where the micro checkpoints live: the pretrained base (``micro``) in ``data_samples/micro_base``
    (or ``$VLM2VLA_MICRO``), falling back to the untrained one when no base is shipped; the randomly
    initialised starting point (``micro-untrained``) in ``data_samples/micro``."""
    untrained = REPO_ROOT / "data_samples" / "micro"
    if not pretrained:
        return untrained
    base = Path(os.environ.get("VLM2VLA_MICRO", REPO_ROOT / "data_samples" / "micro_base"))
    return base if (base / "config.json").exists() else untrained


def save_micro(model, processor, out_dir: str | os.PathLike, cfg: MicroConfig | None = None) -> Path:
    """Write a micro checkpoint (weights, config, processor, tokenizer, the MicroConfig) to ``out_dir``."""
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out)
    processor.save_pretrained(out)
    (out / "micro_config.json").write_text(json.dumps(asdict(cfg or MicroConfig()), indent=1))
    return out
