"""The sources the loaders read: LIBERO HDF5 files and Knonik dataset directories.

Torch-free: arrays come back as numpy, as stored.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.errors import EpisodeNotFoundError
from knonik_torchrl.loaders.keys import DEFAULT_OBS_KEYS, stored_keys

__all__ = ["check_demo_keys", "hdf5_files", "iter_source_episodes", "read_source_episodes"]

Source = str | os.PathLike[str] | Sequence[str | os.PathLike[str]]


def hdf5_files(source: Source) -> list[str]:
    """The HDF5 files of ``source``: a list of files, one file, or a folder's ``.hdf5``/``.h5``.

    Raises:
        EpisodeNotFoundError: ``source`` is a Knonik dataset, or a folder without HDF5
            files (a ``FileNotFoundError``).
    """
    from knonik_torchrl.format import is_dataset

    if isinstance(source, (list, tuple)):
        return [os.fspath(s) for s in source]
    path = Path(os.fspath(source))  # type: ignore[arg-type]
    if path.is_dir():
        if is_dataset(path):
            raise EpisodeNotFoundError(
                f"{path}: a Knonik dataset, not LIBERO HDF5 files; read it with the knonik "
                "(or memmap) loader, or export it first: knonik export-hdf5 DS DST."
            )
        files = sorted(str(p) for p in path.iterdir() if p.suffix in (".hdf5", ".h5"))
        if not files:
            raise EpisodeNotFoundError(
                f"{path}: no .hdf5 files here (LIBERO layout expected)."
            )
        return files
    return [str(path)]


def check_demo_keys(file: str, group: Any, keys: Sequence[str]) -> None:
    """Check that the HDF5 demo ``group`` of ``file`` holds every stored path of ``keys``.

    Raises:
        KeyError: a key is missing; the message names the file, demo, key and the keys
            the demo holds.
    """
    import h5py

    missing = [k for k in keys if k not in group]
    if missing:
        held: list[str] = []
        group.visititems(
            lambda name, obj: held.append(name) if isinstance(obj, h5py.Dataset) else None
        )
        raise KeyError(
            f"{file}: {group.name} has no key {missing[0]!r}; it holds {sorted(held)}; name "
            "the keys the policy reads (knonik train --image-keys/--proprio-keys)."
        )


def iter_source_episodes(
    source: Source, obs_keys: Sequence[str] = DEFAULT_OBS_KEYS
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """``(episode id, arrays)`` of HDF5 files or a Knonik dataset.

    A Knonik dataset's episodes come in index order, without its quarantined ones (as
    ``KnonikStorage`` samples it), each with its index in the dataset (so ids skip the
    quarantined ones, as ``KnonikStorage``'s ``"episode"`` does). HDF5 demos come in file
    order, then ``demo_<i>`` order (the order ``knonik convert`` writes them in),
    numbered from 0 across the files.

    Raises:
        KeyError: an HDF5 demo lacks a key (the message names the file and key).
    """
    from knonik_torchrl.format import Dataset, is_dataset

    keys = stored_keys(obs_keys)
    if isinstance(source, (str, os.PathLike)) and is_dataset(source):
        ds = Dataset(source)
        quarantined = ds.quarantined
        for i in range(len(ds)):
            if i not in quarantined:
                yield i, ds.read_episode(i, keys=keys)
        return
    import h5py

    count = 0
    for file in hdf5_files(source):
        with h5py.File(file, "r") as f:
            demos = sorted(f["data"].keys(), key=lambda d: int(d.split("_")[-1]))
            for demo in demos:
                check_demo_keys(file, f[f"data/{demo}"], keys)
                yield count, {k: f[f"data/{demo}/{k}"][()] for k in keys}
                count += 1


def read_source_episodes(
    source: Source, obs_keys: Sequence[str] = DEFAULT_OBS_KEYS
) -> Iterator[dict[str, np.ndarray]]:
    """The arrays (``{"obs/<k>": ..., "actions": ...}``) of :func:`iter_source_episodes`.

    Raises:
        KeyError: an HDF5 demo lacks a key (the message names the file and key).
    """
    for _, arrays in iter_source_episodes(source, obs_keys):
        yield arrays
