"""A SigLIP vision tower with a convolutional stem: the micro base's tower with a locality prior.

A plain ViT embeds each ``patch_size`` x ``patch_size`` patch with one linear map (a strided
convolution) and must learn from data where things are inside and across patches; at the micro
base's budget (thousands of 64 px scenes) it learns positions slowly. "Early Convolutions Help
Transformers See Better" (Xiao et al., 2021) replaces that patchify layer with a few stride-2 3 x 3
convolutions and a 1 x 1 projection, then the same transformer. Here:

    pixels (B, 3, H, W)
      -> [3 x 3 conv, stride 2, GroupNorm, GELU] x len(stem_channels)   # (B, C_k, H / 2^k, W / 2^k)
      -> 1 x 1 conv to hidden_size                                      # (B, D, H / P, W / P), P = patch_size
      -> flatten, + learned positions, SigLIP encoder layers            # (B, (H / P)^2, D)

or, with ``stem_downsample="maxpool"``, each stage is a stride-1 3 x 3 convolution, ReLU and 2 x 2
max-pooling (the project's pixel CNN's layers): the same grid, with the pooling's tolerance to small
shifts. So ``patch_size`` must be ``2 ** len(stem_channels)``: the stem's output grid is exactly the grid the
patchify layer would give, and Gemma-3's projector pools it to ``mm_tokens_per_image`` tokens as
before. Everything after the stem (positions, encoder, post-layernorm) is SigLIP's own code.

The tower is a transformers model: ``ConvStemSiglipVisionConfig`` (``model_type``
``convstem_siglip_vision_model``) and ``ConvStemSiglipVisionModel`` are registered with ``AutoConfig``
and ``AutoModel`` when this module is imported, so a Gemma-3 config whose ``vision_config`` names
it builds and loads with ``from_pretrained`` in one call (``loader.load`` imports it first).
"""

from __future__ import annotations

import torch
from huggingface_hub.dataclasses import strict
from torch import nn
from transformers import AutoConfig, AutoModel, SiglipVisionConfig, SiglipVisionModel
from transformers.models.siglip.modeling_siglip import SiglipVisionEmbeddings

from ..core.errors import UnknownName

MODEL_TYPE = "convstem_siglip_vision_model"
#: How each stem stage halves the grid: "stride" (a stride-2 3 x 3 convolution, GroupNorm, GELU: Xiao et
#: al.) or "maxpool" (a stride-1 3 x 3 convolution, ReLU, 2 x 2 max-pooling: the pixel CNN's layers).
STEM_DOWNSAMPLING = ("stride", "maxpool")
#: How the stem's convolutions start: "lecun" (SigLIP's LeCun normal, zero bias: what ``post_init`` gives
#: every convolution of the tower) or "pytorch" (``nn.Conv2d``'s own default, Kaiming uniform with
#: a = sqrt(5) and a uniform bias: the pixel CNN's start).
STEM_INITS = ("lecun", "pytorch")


@strict
class ConvStemSiglipVisionConfig(SiglipVisionConfig):
    """``SiglipVisionConfig`` plus the stem: ``stem_channels`` are the output channels of its stride-2
    3 x 3 convolutions, in order (their number fixes ``patch_size`` = 2 ** len(stem_channels))."""

    model_type = MODEL_TYPE
    base_config_key = "vision_config"
    stem_channels: list[int] | tuple[int, ...] = (32, 64, 128)
    stem_downsample: str = "stride"  # or "maxpool" (see STEM_DOWNSAMPLING)
    stem_init: str = "lecun"  # or "pytorch" (see STEM_INITS)
    patch_size: int | list[int] | tuple[int, int] = 8  # = 2 ** len(stem_channels)

    def __post_init__(self, **kwargs):
        super().__post_init__(**kwargs)
        self.stem_channels = [int(c) for c in self.stem_channels]
        if not self.stem_channels or any(c < 1 for c in self.stem_channels):
            raise ValueError(f"stem_channels must be a non-empty list of positive ints, got {self.stem_channels!r}")
        if self.stem_downsample not in STEM_DOWNSAMPLING:
            raise UnknownName(f"stem_downsample must be one of {STEM_DOWNSAMPLING}, got {self.stem_downsample!r}")
        if self.stem_init not in STEM_INITS:
            raise UnknownName(f"stem_init must be one of {STEM_INITS}, got {self.stem_init!r}")
        if self.patch_size != 2 ** len(self.stem_channels):
            raise ValueError(
                f"a stem of {len(self.stem_channels)} stride-2 convolutions gives {2 ** len(self.stem_channels)} px "
                f"cells; set patch_size={2 ** len(self.stem_channels)} (got {self.patch_size})"
            )


class ConvStem(nn.Module):
    """The stem: (B, 3, H, W) -> (B, hidden, H / patch, W / patch). ``weight`` is the final 1 x 1
    projection's, which SigLIP's embedding reads for the input dtype."""

    def __init__(self, config: ConvStemSiglipVisionConfig):
        super().__init__()
        layers, c_in = [], config.num_channels
        for c in config.stem_channels:
            if config.stem_downsample == "maxpool":
                layers += [nn.Conv2d(c_in, c, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2)]
            else:
                # GroupNorm (not BatchNorm): batch-size independent, the same in training and inference
                groups = next(g for g in (8, 4, 2, 1) if c % g == 0)
                layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(groups, c), nn.GELU()]
            c_in = c
        self.convs = nn.Sequential(*layers)
        if config.stem_init == "pytorch":
            for layer in self.convs:
                if isinstance(layer, nn.Conv2d):
                    layer._keep_default_init = True  # read by ConvStemSiglipVisionModel._init_weights
        self.proj = nn.Conv2d(c_in, config.hidden_size, 1)

    @property
    def weight(self) -> torch.Tensor:
        return self.proj.weight

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.proj(self.convs(pixel_values))


class ConvStemSiglipVisionModel(SiglipVisionModel):
    """``SiglipVisionModel`` whose patch embedding is a ``ConvStem``; the same outputs and API."""

    config: ConvStemSiglipVisionConfig
    config_class = ConvStemSiglipVisionConfig

    def __init__(self, config: ConvStemSiglipVisionConfig):
        super().__init__(config)
        embeddings: SiglipVisionEmbeddings = self.embeddings
        embeddings.patch_embedding = ConvStem(config)
        self.post_init()

    def _init_weights(self, module: nn.Module) -> None:
        # stem_init="pytorch": the stem's 3 x 3 convolutions keep the initialisation nn.Conv2d drew
        if getattr(module, "_keep_default_init", False):
            return
        super()._init_weights(module)


def register() -> None:
    """Register the tower with ``AutoConfig`` and ``AutoModel`` (idempotent; done at import)."""
    from transformers.models.auto.configuration_auto import CONFIG_MAPPING

    if MODEL_TYPE not in CONFIG_MAPPING:
        AutoConfig.register(MODEL_TYPE, ConvStemSiglipVisionConfig)
        AutoModel.register(ConvStemSiglipVisionConfig, ConvStemSiglipVisionModel)


register()
