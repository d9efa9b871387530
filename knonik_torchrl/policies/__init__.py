"""Policies: LIBERO's BC-Transformer and its parts."""

from __future__ import annotations

from knonik_torchrl.policies.augment import color_jitter, random_translate
from knonik_torchrl.policies.bc_transformer import BCTransformerPolicy, preprocess_images
from knonik_torchrl.policies.config import POLICY_CONFIGS, PolicyConfig, get_policy_config
from knonik_torchrl.policies.gmm import GMMHead
from knonik_torchrl.policies.language import TaskEmbedding, embed_instructions_minilm

__all__ = [
    "BCTransformerPolicy",
    "GMMHead",
    "POLICY_CONFIGS",
    "PolicyConfig",
    "TaskEmbedding",
    "color_jitter",
    "embed_instructions_minilm",
    "get_policy_config",
    "preprocess_images",
    "random_translate",
]
