"""The base VLM: loading real and micro checkpoints, the mini-internet it learns from, pretraining
and the probes that read it.

``loader`` (load / generate / chat prompts for Gemma-3, SmolVLM and the micro model), ``micro``
(the micro Gemma-3 and its tokenizer), ``world`` (the mini-internet: pictures, questions, web text),
``pretrain`` (the base's curriculum), ``ladder`` (what each pretraining rung can learn),
``logprobs`` (Fig. 2's log-probabilities) and ``vision_probe`` (what the frozen image tokens hold).
Imports ``core``, ``data`` and ``sim``.
"""

from .loader import chat_prompt, encode, generate, is_multimodal, load, resolve, tokenizer_of
from .micro import REPO_ROOT

__all__ = ["REPO_ROOT", "chat_prompt", "encode", "generate", "is_multimodal", "load", "resolve", "tokenizer_of"]
