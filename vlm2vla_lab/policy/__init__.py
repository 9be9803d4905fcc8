"""Acting with a fine-tuned VLM (Sec. 3.3, App. C.4): batched generation, grammars that keep its
output well formed, verifiers, and the hierarchical, reactive, expert and random policies.
Imports ``core`` through ``training``.
"""

from .generation import GREEDY, PAPER_SAMPLING, GenRequest, PolicyOutputError, Sampling
from .policies import ExpertPolicy, HierarchicalPolicy, Policy, RandomPolicy, ReactivePolicy
from .verifiers import ModelVerifier, OracleVerifier

__all__ = [
    "GREEDY",
    "PAPER_SAMPLING",
    "ExpertPolicy",
    "GenRequest",
    "HierarchicalPolicy",
    "ModelVerifier",
    "OracleVerifier",
    "Policy",
    "PolicyOutputError",
    "RandomPolicy",
    "ReactivePolicy",
    "Sampling",
]
