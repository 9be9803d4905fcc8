"""The base VLM: loading real and micro checkpoints, the mini-internet the micro model learns from,
and Fig. 2's log-probabilities of a base.

``loader`` (load / generate / chat prompts for Gemma-3, SmolVLM and the micro model), ``micro``
(the micro Gemma-3 and its tokenizer), ``conv_stem`` (the convolutional-stem vision tower),
``world`` (the mini-internet: pictures, questions, web text) and ``logprobs`` (Fig. 2's
log-probabilities). The micro base's pretraining and the probes that choose its design are the next
stage, ``pretraining``. Imports ``core``, ``data`` and ``sim``.
"""

from .loader import chat_prompt, encode, generate, is_multimodal, load, resolve, tokenizer_of
from .micro import REPO_ROOT

__all__ = ["REPO_ROOT", "chat_prompt", "encode", "generate", "is_multimodal", "load", "resolve", "tokenizer_of"]
