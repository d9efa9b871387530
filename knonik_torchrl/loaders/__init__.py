"""Loaders: endless iterables of common-format ``[B, T]`` batches, above storages and samplers.

``make_loader(kind, source, ...)`` builds one of :data:`LOADER_KINDS`, each a class that
owns its conversion to the common batch and its sampling position:

* ``"knonik"`` (:class:`KnonikLoader`): ``TensorDictReplayBuffer(KnonikStorage,
  KnonikWindowSampler)`` over a Knonik dataset directory;
* ``"robomimic-hdf5"`` (:class:`RobomimicLoader`): robomimic's ``SequenceDataset`` on
  LIBERO HDF5 files as LIBERO configures it, through a ``DataLoader``;
* ``"memmap"`` (:class:`MemmapLoader`): TorchRL ``LazyMemmapStorage`` + ``SliceSampler``;
* ``"compressed"`` (:class:`CompressedLoader`): TorchRL ``CompressedListStorage`` (zstd
  per step) + ``SliceSampler``; a benchmark baseline, not offered for training.

``make_dataloader`` is the Knonik window sampler behind a ``torch.utils.data.DataLoader``
(whole batches made in the workers), for loops without TorchRL.

Importing this package imports neither torchrl nor ``storages``/``samplers``; a loader
imports them when it is built.
"""

from __future__ import annotations

from knonik_torchrl.loaders.base import Loader, LoaderBase, LoaderOptions
from knonik_torchrl.loaders.dataloader import (
    KnonikDataset,
    WindowBatch,
    WindowBatchSampler,
    WindowDataLoader,
    make_dataloader,
)
from knonik_torchrl.loaders.keys import DEFAULT_OBS_KEYS, IMAGE_KEYS, stored_keys
from knonik_torchrl.loaders.knonik import KnonikLoader
from knonik_torchrl.loaders.registry import (
    LOADER_KINDS,
    LOADERS,
    TRAINING_LOADER_KINDS,
    loader_class,
    make_loader,
    to_common,
)
from knonik_torchrl.loaders.robomimic import RobomimicLoader, robomimic_dataset
from knonik_torchrl.loaders.slices import CompressedLoader, MemmapLoader, SliceLoader
from knonik_torchrl.loaders.sources import hdf5_files, read_source_episodes

__all__ = [
    "DEFAULT_OBS_KEYS",
    "IMAGE_KEYS",
    "LOADERS",
    "LOADER_KINDS",
    "TRAINING_LOADER_KINDS",
    "CompressedLoader",
    "KnonikDataset",
    "KnonikLoader",
    "Loader",
    "LoaderBase",
    "LoaderOptions",
    "MemmapLoader",
    "RobomimicLoader",
    "SliceLoader",
    "WindowBatch",
    "WindowBatchSampler",
    "WindowDataLoader",
    "hdf5_files",
    "loader_class",
    "make_dataloader",
    "make_loader",
    "read_source_episodes",
    "robomimic_dataset",
    "stored_keys",
    "to_common",
]
