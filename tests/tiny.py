"""The tiny randomly initialised micro VLM the tests train and load: one config for every test file
and fault job (a 2-layer, 64-wide language model on a 1-layer, 32-wide SigLIP tower)."""

from vlm2vla_lab.models.micro import MicroConfig

#: the settings that differ from ``MicroConfig``'s defaults, as a pretraining config holds them
#: (``PretrainConfig.micro``)
TINY_SETTINGS = dict(
    hidden_size=64,
    intermediate_size=128,
    head_dim=16,
    num_hidden_layers=2,
    vision_hidden_size=32,
    vision_layers=1,
    vision_intermediate_size=64,
)

TINY = MicroConfig(**TINY_SETTINGS)
