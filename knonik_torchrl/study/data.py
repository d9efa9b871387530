"""The study's data paths: one loader per mode, and the format-vs-loader control arm.

:class:`HDF5FrameStorage` is a :class:`~knonik_torchrl.storages.KnonikStorage` whose
episodes come straight from LIBERO HDF5 files (h5py reads, no codec) instead of a
Knonik dataset. Everything else, the decoded-episode cache, the background prefetch,
:class:`~knonik_torchrl.samplers.KnonikWindowSampler` and the batch gather, is the
Knonik loader's own code, so comparing it with a Knonik lossless dataset varies only
the format, and comparing it with robomimic's loader on the same files varies only
the loader.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from knonik_torchrl.format.spec import ArraySpec
from knonik_torchrl.loaders import DEFAULT_OBS_KEYS, KnonikLoader, make_loader, stored_keys
from knonik_torchrl.storages.knonik_storage import KnonikStorage

__all__ = [
    "HDF5FrameStorage",
    "WindowLoader",
    "knonik_hdf5_loader",
    "make_mode_loader",
    "open_mode_data",
    "task_episode_ids",
]


@dataclass(frozen=True)
class _Episode:
    checksum: str
    length: int
    metadata: dict[str, Any] = field(default_factory=dict)


class _HDF5Episodes:
    """The read side of :class:`~knonik_torchrl.format.Dataset`, over LIBERO HDF5 demos."""

    def __init__(self, files: Sequence[str]) -> None:
        import h5py

        self.files = [os.fspath(f) for f in files]
        self._items: list[tuple[str, str]] = []
        self._episodes: list[_Episode] = []
        schema: dict[str, ArraySpec] = {}
        for file in self.files:
            st = os.stat(file)
            with h5py.File(file, "r") as f:
                data = f["data"]
                task_id = data.attrs.get("task_id")
                demos = sorted((d for d in data if d.startswith("demo_")),
                               key=lambda d: int(d.split("_")[1]))
                for demo in demos:
                    grp = data[demo]
                    if not schema:
                        def visit(name: str, obj: Any) -> None:
                            if isinstance(obj, h5py.Dataset) and obj.ndim >= 1:
                                schema[name] = ArraySpec(obj.dtype.name,
                                                         tuple(int(s) for s in obj.shape[1:]))
                        grp.visititems(visit)
                    ident = f"{os.path.abspath(file)}:{demo}:{st.st_size}:{st.st_mtime_ns}"
                    token = "hdf5-" + hashlib.sha1(ident.encode()).hexdigest()[:24]
                    meta = {"demo_id": int(demo.split("_")[1]), "source_file": Path(file).name}
                    if task_id is not None:
                        meta["task_id"] = int(task_id)
                    self._items.append((file, demo))
                    self._episodes.append(_Episode(token, int(grp["actions"].shape[0]), meta))
        self._schema = schema
        self.quarantined: frozenset[int] = frozenset()

    def __len__(self) -> int:
        return len(self._items)

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.asarray([e.length for e in self._episodes], dtype=np.int64)

    @property
    def schema(self) -> dict[str, ArraySpec]:
        return dict(self._schema)

    def episode(self, i: int) -> _Episode:
        return self._episodes[int(i)]

    def cache_token(self, i: int) -> str:
        return self._episodes[int(i)].checksum

    def read_episode(self, i: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        import h5py

        file, demo = self._items[int(i)]
        with h5py.File(file, "r") as f:
            grp = f["data"][demo]
            return {k: grp[k][()] for k in (keys if keys is not None else self._schema)}


class HDF5FrameStorage(KnonikStorage):
    """KnonikStorage over raw LIBERO HDF5 files (the format-vs-loader control).

    Args:
        files: LIBERO HDF5 files; episodes are their demos in file order, then demo order
            (the order ``knonik convert`` writes them in).

    Keyword Args:
        **kwargs: :class:`~knonik_torchrl.storages.KnonikStorage` options (``cache``,
            ``keys``, ``episodes``, ``max_active_episodes``, ...).
    """

    def __init__(self, files: Sequence[str | os.PathLike[str]], **kwargs: Any) -> None:
        self.files = [os.fspath(f) for f in files]
        if kwargs.get("writable"):
            raise ValueError("HDF5FrameStorage is read-only; pass writable=False")
        super().__init__(self.files[0], **kwargs)

    def _open(self) -> None:
        dataset = _HDF5Episodes(self.files)
        self._dataset = dataset
        lengths = dataset.episode_lengths
        if self.episodes_requested is None:
            ids = np.arange(lengths.size, dtype=np.int64)
        else:
            ids = np.asarray(self.episodes_requested, dtype=np.int64)
        self._set_view(ids, lengths[ids], dataset.schema)

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["files"] = list(self.files)
        return state


class WindowLoader:
    """An endless iterable of common-format batches from a replay buffer, with ``close()``."""

    def __init__(self, kind: str, buffer: Any, storage: Any, *, batch_size: int, seq_len: int,
                 obs_keys: Sequence[str]) -> None:
        self.kind = kind
        self.buffer = buffer
        self.storage = storage
        self.batch_size = batch_size
        self.seq_len = seq_len
        self.obs_keys = tuple(obs_keys)
        self.info = {"storage": storage, "buffer": buffer}

    def __iter__(self) -> Iterator[TensorDict]:
        while True:
            yield KnonikLoader.to_common(self.buffer.sample(), batch_size=self.batch_size,
                                         seq_len=self.seq_len, obs_keys=self.obs_keys)

    def state_dict(self) -> dict[str, Any]:
        return dict(self.buffer.sampler.state_dict())

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.buffer.sampler.load_state_dict(state)

    def close(self) -> None:
        self.storage.close()


def knonik_hdf5_loader(
    files: Sequence[str | os.PathLike[str]], *, batch_size: int = 32, seq_len: int = 10,
    obs_keys: Sequence[str] = DEFAULT_OBS_KEYS,
    seed: int = 0, num_workers: int | None = None, cache: str = "mmap",
    cache_dir: str | os.PathLike[str] | None = None, max_active_episodes: int | None = None,
    prefetch: int | None = None,
) -> WindowLoader:
    """The Knonik loader (same options as ``make_loader("knonik", ...)``) over HDF5 files."""
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.samplers import KnonikWindowSampler

    storage = HDF5FrameStorage(
        files, cache=cache, cache_dir=cache_dir, max_active_episodes=max_active_episodes,
        keys=stored_keys(obs_keys), num_workers=num_workers,
    )
    rb = TensorDictReplayBuffer(storage=storage, sampler=KnonikWindowSampler(seq_len, seed=seed),
                                batch_size=batch_size, prefetch=prefetch)
    return WindowLoader("knonik-hdf5", rb, storage, batch_size=batch_size, seq_len=seq_len,
                        obs_keys=obs_keys)


def task_episode_ids(dataset: str | os.PathLike[str], task: int) -> list[int]:
    """Episode indices of a Knonik dataset whose metadata ``task_id`` is ``task``."""
    from knonik_torchrl.format import Dataset

    ds = Dataset(dataset)
    return [i for i in range(len(ds)) if int(ds.episode(i).metadata.get("task_id", -1)) == task]


def make_mode_loader(
    loader: str, source: str | os.PathLike[str], *, task: int | None = None,
    batch_size: int, seq_len: int, obs_keys: Sequence[str], seed: int,
    num_workers: int | None = None, cache: str = "mmap",
    cache_dir: str | os.PathLike[str] | None = None, max_active_episodes: int | None = None,
) -> Any:
    """One loader of the study.

    Args:
        loader: ``"robomimic-hdf5"``, ``"knonik"`` or ``"knonik-hdf5"``.
        source: the task's HDF5 file (``robomimic-hdf5``, ``knonik-hdf5``) or the Knonik
            dataset (``knonik``; only ``task``'s episodes are exposed).
        cache / max_active_episodes: the Knonik loaders' decoded-episode cache and its cap.
    """
    if loader == "knonik-hdf5":
        return knonik_hdf5_loader([source], batch_size=batch_size, seq_len=seq_len,
                                  obs_keys=obs_keys, seed=seed, cache=cache, cache_dir=cache_dir,
                                  max_active_episodes=max_active_episodes)
    if loader == "knonik":
        episodes = task_episode_ids(source, task) if task is not None else None
        return make_loader("knonik", source, batch_size=batch_size, seq_len=seq_len,
                           obs_keys=obs_keys, seed=seed, cache=cache, cache_dir=cache_dir,
                           max_active_episodes=max_active_episodes, episodes=episodes)
    if loader == "robomimic-hdf5":
        return make_loader("robomimic-hdf5", source, batch_size=batch_size, seq_len=seq_len,
                           obs_keys=obs_keys, seed=seed, num_workers=num_workers)
    raise ValueError(f"unknown study loader {loader!r}; expected robomimic-hdf5, knonik or "
                     "knonik-hdf5")


def open_mode_data(
    loader: str, source: str | os.PathLike[str], *, task: int, steps: int,
    footprint: dict[str, Any], instruction: str | None, **kwargs: Any,
) -> Any:
    """A :class:`~knonik_torchrl.trainers.TrainData` for one study cell."""
    from knonik_torchrl.trainers import TrainData

    ld = make_mode_loader(loader, source, task=task, **kwargs)
    return TrainData(
        loader=ld, kind=loader, path=os.fspath(source), windows=steps,
        dataset_bytes=footprint.get("bytes"), raw_bytes=footprint.get("raw_bytes"),
        instruction=instruction, extra={"study_loader": loader},
    )


def batch_digest(batch: TensorDict) -> str:
    """SHA-1 of every tensor of a batch (keys sorted): equal digests = bit-identical batches."""
    h = hashlib.sha1()
    for key in sorted(batch.keys(include_nested=True, leaves_only=True), key=str):
        t = batch.get(key)
        h.update(str(key).encode())
        h.update(str(t.dtype).encode())
        h.update(t.contiguous().view(torch.uint8).numpy().tobytes() if t.dtype != torch.bool
                 else t.numpy().tobytes())
    return h.hexdigest()
