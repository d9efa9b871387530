"""The one registry of loader kinds, and ``make_loader``.

Examples:
    >>> from knonik_torchrl.loaders import LOADER_KINDS, TRAINING_LOADER_KINDS
    >>> LOADER_KINDS
    ('knonik', 'robomimic-hdf5', 'memmap', 'compressed')
    >>> TRAINING_LOADER_KINDS
    ('knonik', 'robomimic-hdf5', 'memmap')
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

from tensordict import TensorDict

from knonik_torchrl.loaders.base import LoaderBase, LoaderOptions
from knonik_torchrl.loaders.keys import DEFAULT_OBS_KEYS
from knonik_torchrl.loaders.knonik import KnonikLoader
from knonik_torchrl.loaders.robomimic import RobomimicLoader
from knonik_torchrl.loaders.slices import CompressedLoader, MemmapLoader
from knonik_torchrl.loaders.sources import Source

__all__ = [
    "LOADERS",
    "LOADER_KINDS",
    "TRAINING_LOADER_KINDS",
    "loader_class",
    "make_loader",
    "to_common",
]

#: kind -> loader class, in the order benchmarks and tables list them.
LOADERS: dict[str, type[LoaderBase]] = {
    cls.kind: cls for cls in (KnonikLoader, RobomimicLoader, MemmapLoader, CompressedLoader)
}
#: Every registered kind.
LOADER_KINDS: tuple[str, ...] = tuple(LOADERS)
#: The kinds a training run takes (``for_training``; ``compressed`` is a benchmark baseline).
TRAINING_LOADER_KINDS: tuple[str, ...] = tuple(k for k, c in LOADERS.items() if c.for_training)


def loader_class(kind: str, *, caller: str = "loader_class") -> type[LoaderBase]:
    """The class registered for ``kind``.

    Raises:
        ValueError: ``kind`` is not registered (the message starts with ``caller``).
    """
    try:
        return LOADERS[kind]
    except KeyError:
        raise ValueError(
            f"{caller}: unknown kind {kind!r}; use one of {LOADER_KINDS}."
        ) from None


def make_loader(
    kind: str,
    source: Source,
    *,
    batch_size: int = 32,
    seq_len: int = 10,
    obs_keys: Sequence[str] = DEFAULT_OBS_KEYS,
    seed: int = 0,
    num_workers: int | None = None,
    cache: str = "mmap",
    max_active_episodes: int | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    episodes: Sequence[int] | None = None,
    scratch_dir: str | os.PathLike[str] | None = None,
    prefetch: int | None = None,
    storage_options: Mapping[str, Any] | None = None,
    cache_limit: int | str | None = None,
    tier_limit: int | str | None = None,
    without_replacement: bool = False,
) -> LoaderBase:
    """One of :data:`LOADER_KINDS` as an endless iterable of common-format batches.

    Each kind reads the options that apply to it and ignores the others.

    Args:
        kind: ``"knonik"``, ``"robomimic-hdf5"``, ``"memmap"`` or ``"compressed"``.
        source: a Knonik dataset directory (``knonik``; ``memmap``/``compressed`` too),
            or LIBERO HDF5 file(s) / a directory of them (``robomimic-hdf5``,
            ``memmap``, ``compressed``).

    Keyword Args:
        batch_size, seq_len: windows per batch and steps per window.
        obs_keys: observation keys under ``obs/`` (default: both cameras + proprio).
        seed: sampling seed.
        num_workers: ``knonik``: decode threads; ``robomimic-hdf5``: DataLoader workers
            (default 2, LIBERO uses 4 on bigger machines).
        cache, max_active_episodes, cache_dir, episodes: ``knonik`` storage options.
        scratch_dir: where ``memmap`` writes its files (default: a temporary directory).
        prefetch: ``knonik``/``memmap``/``compressed``: replay-buffer prefetch depth.
        storage_options: ``knonik``: options of a dataset URL's filesystem (``s3://``...).
        cache_limit, tier_limit: ``knonik``: the mmap cache's disk budget and the ram
            cache's compressed tier (bytes or ``"20GB"``; see :class:`KnonikStorage`).
        without_replacement: ``knonik``: draw each window once per pass over the
            dataset in a seeded order, as ``robomimic-hdf5``'s ``RandomSampler`` does
            (default: uniformly with replacement, each window equally likely per draw).

    Returns:
        A :class:`~knonik_torchrl.loaders.Loader` (``close()``, ``state_dict()``,
        ``load_state_dict()``); ``loader.info`` holds ``storage``/``buffer`` or
        ``dataset``/``loader`` objects for inspection.

    Raises:
        ValueError: unknown ``kind``.
    """
    cls = loader_class(kind, caller="make_loader")
    options = LoaderOptions(
        batch_size=batch_size,
        seq_len=seq_len,
        obs_keys=obs_keys,
        seed=seed,
        num_workers=num_workers,
        cache=cache,
        max_active_episodes=max_active_episodes,
        cache_dir=cache_dir,
        episodes=episodes,
        scratch_dir=scratch_dir,
        prefetch=prefetch,
        storage_options=storage_options,
        cache_limit=cache_limit,
        tier_limit=tier_limit,
        without_replacement=without_replacement,
    )
    return cls.open(source, options)


def to_common(
    batch: Any,
    kind: str,
    *,
    batch_size: int,
    seq_len: int,
    obs_keys: Sequence[str] = DEFAULT_OBS_KEYS,
) -> TensorDict:
    """Convert one raw batch of loader ``kind`` to the common ``[B, T]`` TensorDict.

    Raises:
        ValueError: unknown ``kind``.
        TypeError: a batch of the wrong type for ``kind``.
    """
    cls = loader_class(kind, caller="to_common")
    return cls.to_common(batch, batch_size=batch_size, seq_len=seq_len, obs_keys=obs_keys)
