"""LIBERO in the real simulator: TorchRL env, scripted collector, HDF5 layout I/O.

Heavy imports (torch, robosuite, LIBERO) happen only when an env is built.
"""

from __future__ import annotations

from knonik_torchrl.envs.collect import CollectReport, collect_libero
from knonik_torchrl.envs.libero import (
    IMAGE_CONVENTION,
    OBS_KEYS,
    make_libero_env,
    observation_from_raw,
    task_info,
)
from knonik_torchrl.envs.scripted import PHASE_NAMES, PickPlacePolicy

__all__ = [
    "IMAGE_CONVENTION",
    "OBS_KEYS",
    "PHASE_NAMES",
    "CollectReport",
    "PickPlacePolicy",
    "collect_libero",
    "make_libero_env",
    "observation_from_raw",
    "task_info",
]
