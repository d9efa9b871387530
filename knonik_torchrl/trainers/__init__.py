"""Offline BC training with data-starvation instrumentation, and rollout evaluation."""

from __future__ import annotations

from knonik_torchrl.trainers.checkpoint import load_checkpoint, load_policy, save_checkpoint
from knonik_torchrl.trainers.data import (
    LOADER_KINDS,
    InstructionWarning,
    TrainData,
    open_training_data,
    policy_keys,
)
from knonik_torchrl.trainers.evaluate import EvalResult, RolloutResult, evaluate
from knonik_torchrl.trainers.offline import TrainConfig, Trainer, train
from knonik_torchrl.trainers.report import METRIC_FIELDS, build_metrics
from knonik_torchrl.trainers.schema import fit_policy_config, source_schema
from knonik_torchrl.trainers.state import TrainState

__all__ = [
    "EvalResult",
    "InstructionWarning",
    "LOADER_KINDS",
    "METRIC_FIELDS",
    "RolloutResult",
    "TrainConfig",
    "TrainData",
    "TrainState",
    "Trainer",
    "build_metrics",
    "evaluate",
    "fit_policy_config",
    "load_checkpoint",
    "load_policy",
    "open_training_data",
    "policy_keys",
    "save_checkpoint",
    "source_schema",
    "train",
]
