"""A PyTorch ``Dataset`` of windows and ``make_dataloader`` for loops without TorchRL.

Batches are made whole in the worker: the batch sampler (in the main process, driven by
:class:`~knonik_torchrl.samplers.KnonikWindowSampler`, so the order, the active pool,
resumption and the rank split are the same as with a replay buffer) hands each worker a
list of window ids plus a prefetch hint, and the worker copies the windows into one
``[B, T]`` TensorDict (``Dataset.__getitems__``), skipping per-sample collation.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.utils.data
from tensordict import TensorDict

if TYPE_CHECKING:
    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

# storages/ and samplers/ (and torchrl with them) are imported where they are used, so
# importing the loaders' registry (the CLI and the trainer do) stays cheap.

__all__ = ["KnonikDataset", "WindowBatch", "WindowBatchSampler", "make_dataloader"]


class WindowBatch(list):
    """Window ids of one batch, with the episodes to decode next (``prefetch``)."""

    prefetch: tuple[int, ...] = ()


class KnonikDataset(torch.utils.data.Dataset):
    """Windows of a Knonik dataset as a map-style ``torch.utils.data.Dataset``.

    Item ``i`` is window ``i`` (episodes in order, then anchors): a TensorDict of batch
    ``[frame_stack - 1 + seq_len]`` with the stored keys, ``"episode"``, ``"step"`` and a
    bool ``"mask"``. ``dataset.__getitems__(ids)`` returns the ``[B, T]`` batch at once.

    Args:
        storage: a :class:`KnonikStorage`, or a dataset path (then ``storage_kwargs``
            build one).

    Keyword Args:
        seq_len, frame_stack, pad: window geometry, as in ``KnonikWindowSampler``.
        **storage_kwargs: passed to :class:`KnonikStorage` when ``storage`` is a path.
    """

    def __init__(
        self,
        storage: KnonikStorage | str | os.PathLike,
        *,
        seq_len: int = 10,
        frame_stack: int = 1,
        pad: bool = True,
        **storage_kwargs: Any,
    ) -> None:
        from knonik_torchrl.samplers.windows import WindowIndex
        from knonik_torchrl.storages import KnonikStorage

        if not isinstance(storage, KnonikStorage):
            storage = KnonikStorage(storage, **storage_kwargs)
        elif storage_kwargs:
            raise TypeError(
                f"KnonikDataset: storage options {sorted(storage_kwargs)} apply only when "
                "a path is given, not a KnonikStorage."
            )
        self.storage = storage
        self.seq_len, self.frame_stack, self.pad = seq_len, frame_stack, pad
        self.windows = WindowIndex(
            storage.episode_lengths, seq_len, frame_stack=frame_stack, pad=pad
        )

    def __len__(self) -> int:
        return len(self.windows)

    def _check(self, ids: np.ndarray) -> None:
        if ids.size and (ids.min() < 0 or ids.max() >= len(self.windows)):
            bad = int(ids.min() if ids.min() < 0 else ids.max())
            raise IndexError(
                f"window {bad} is out of range for a KnonikDataset of {len(self)} windows."
            )

    def __getitems__(self, ids: Sequence[int]) -> TensorDict:
        hint = getattr(ids, "prefetch", ())
        if hint:
            self.storage.prefetch(hint)
        flat = np.asarray(ids, dtype=np.int64)
        self._check(flat)
        episodes, anchors = self.windows.locate(flat)
        steps, mask = self.windows.steps(episodes, anchors)
        batch = self.storage.get(torch.from_numpy(steps))
        batch.set("mask", torch.from_numpy(mask).to(batch.device))
        return batch

    def __getitem__(self, i: int) -> TensorDict:
        return self.__getitems__([int(i)])[0]


def _collate(batch: Any) -> Any:
    """Batches arrive whole from ``__getitems__``; nothing to collate."""
    return batch


class _Lengths:
    """What the window sampler sees of a storage, in the DataLoader's main process."""

    def __init__(self, lengths: np.ndarray, budget: Any = None) -> None:
        self.episode_lengths = lengths
        self.budget = budget  # the storage's ResidencyBudget: sizes the sampler's pool
        self.hint: tuple[int, ...] = ()

    def __len__(self) -> int:
        return int(self.episode_lengths.sum())

    def prefetch(self, episode_ids: Sequence[int]) -> None:
        self.hint = tuple(int(e) for e in episode_ids)


class WindowBatchSampler(torch.utils.data.Sampler):
    """Batches of window ids drawn by a :class:`KnonikWindowSampler`.

    One pass yields ``num_batches`` batches (default: windows // batch_size). The window
    sampler's state carries over between passes; ``state_dict`` resumes it exactly.
    """

    def __init__(
        self,
        sampler: KnonikWindowSampler,
        lengths: np.ndarray,
        batch_size: int,
        *,
        budget: Any = None,
        num_batches: int | None = None,
    ) -> None:
        self.sampler = sampler
        self.view = _Lengths(np.asarray(lengths, dtype=np.int64), budget)
        self.batch_size = int(batch_size)
        windows = sampler.sampleable_count(self.view)
        self.num_batches = num_batches if num_batches is not None else max(1, windows // batch_size)

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self) -> Iterator[WindowBatch]:
        for _ in range(self.num_batches):
            ids = self.sampler.sample_windows(self.view, self.batch_size)
            batch = WindowBatch(ids.tolist())
            batch.prefetch = self.view.hint
            yield batch

    def state_dict(self) -> dict[str, Any]:
        return self.sampler.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.sampler.load_state_dict(state)


def make_dataloader(
    path: str | os.PathLike | KnonikStorage,
    *,
    batch_size: int,
    seq_len: int = 10,
    num_workers: int = 0,
    shuffle: bool = True,
    seed: int | None = None,
    cache: str = "mmap",
    max_active_episodes: int | None = None,
    cache_dir: str | os.PathLike | None = None,
    keys: Sequence[str | tuple[str, ...]] | None = None,
    episodes: Sequence[int] | None = None,
    pad: bool = True,
    frame_stack: int = 1,
    without_replacement: bool = True,
    num_batches: int | None = None,
    rank: int | None = None,
    world_size: int | None = None,
    warmup: bool = True,
    pin_memory: bool = False,
    multiprocessing_context: str | None = None,
    **storage_kwargs: Any,
) -> torch.utils.data.DataLoader:
    """A ``DataLoader`` of ``[batch_size, seq_len]`` window TensorDicts.

    Args:
        path: dataset directory (or a ready :class:`KnonikStorage`).

    Keyword Args:
        batch_size: windows per batch.
        seq_len, frame_stack, pad: window geometry (robomimic semantics).
        num_workers: DataLoader worker processes (0: load in this process; the storage's
            decode threads still run in the background). With ``cache="mmap"`` workers
            share decoded episodes through the page cache.
        shuffle, seed, without_replacement, rank, world_size, warmup: the
            :class:`KnonikWindowSampler` order (default: epoch-style shuffled passes,
            the first batches from a growing prefix of episodes while the cache warms;
            ``rank``/``world_size`` default to ``torch.distributed``'s when initialised).
        cache, max_active_episodes, cache_dir, keys, episodes, **storage_kwargs: the
            :class:`KnonikStorage` (with a cap, batches come from an active pool;
            ``cache_limit="20GB"``, the mmap cache's disk budget, is shared by the
            workers; ``tier_limit``, the ram cache's compressed tier, is per worker;
            ``storage_options`` for a dataset URL such as ``s3://bucket/ds``).
        num_batches: batches per pass (default: windows // batch_size).
        pin_memory, multiprocessing_context: passed to ``DataLoader``.

    Returns:
        A DataLoader whose ``batch_sampler.state_dict()`` resumes the order.
    """
    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

    if isinstance(path, KnonikStorage):
        storage = path
    else:
        storage = KnonikStorage(
            path,
            cache=cache,
            max_active_episodes=max_active_episodes,
            cache_dir=cache_dir,
            keys=keys,
            episodes=episodes,
            **storage_kwargs,
        )
    dataset = KnonikDataset(storage, seq_len=seq_len, frame_stack=frame_stack, pad=pad)
    sampler = KnonikWindowSampler(
        seq_len,
        seed=seed,
        pad=pad,
        shuffle=shuffle,
        frame_stack=frame_stack,
        without_replacement=without_replacement,
        rank=rank,
        world_size=world_size,
        warmup=warmup,
    )
    batch_sampler = WindowBatchSampler(
        sampler,
        storage.episode_lengths,
        batch_size,
        budget=storage.budget,
        num_batches=num_batches,
    )
    return torch.utils.data.DataLoader(
        dataset,
        batch_sampler=batch_sampler,
        num_workers=num_workers,
        collate_fn=_collate,
        pin_memory=pin_memory,
        multiprocessing_context=multiprocessing_context if num_workers else None,
        persistent_workers=num_workers > 0,
    )
