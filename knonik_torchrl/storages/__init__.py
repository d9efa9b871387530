"""TorchRL storages over Knonik datasets, decoded-episode caches and a DataLoader entry point."""

from __future__ import annotations

from knonik_torchrl.storages.cache import EpisodeCache, default_cache_dir
from knonik_torchrl.storages.dataloader import (
    KnonikDataset,
    WindowBatch,
    WindowBatchSampler,
    make_dataloader,
)
from knonik_torchrl.storages.episodes import episodes_where
from knonik_torchrl.storages.knonik_storage import KnonikStorage, KnonikStorageCheckpointer

__all__ = [
    "KnonikStorage",
    "KnonikStorageCheckpointer",
    "KnonikDataset",
    "make_dataloader",
    "WindowBatch",
    "WindowBatchSampler",
    "EpisodeCache",
    "default_cache_dir",
    "episodes_where",
]
