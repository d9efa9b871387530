"""A PyTorch ``Dataset`` of windows and ``make_dataloader`` for loops without TorchRL.

Batches are made whole in the worker: the batch sampler (in the main process, driven by
:class:`~knonik_torchrl.samplers.KnonikWindowSampler`, so the order, the active pool,
resumption and the rank split are the same as with a replay buffer) hands each worker a
list of window ids plus a prefetch hint, and the worker copies the windows into one
``[B, T]`` TensorDict (``Dataset.__getitems__``), skipping per-sample collation.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.utils.data
from tensordict import TensorDict

from knonik_torchrl.loaders.base import check_positive_int

if TYPE_CHECKING:
    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

# storages/ and samplers/ (and torchrl with them) are imported where they are used, so
# importing the loaders' registry (the CLI and the trainer do) stays cheap.

__all__ = [
    "KnonikDataset",
    "WindowBatch",
    "WindowBatchSampler",
    "WindowDataLoader",
    "make_dataloader",
    "rank_window_counts",
]


class WindowBatch(list):
    """Window ids of one batch, with the episodes to decode next (``prefetch``)."""

    prefetch: tuple[int, ...] = ()


class KnonikDataset(torch.utils.data.Dataset):
    """Windows of a Knonik dataset as a map-style ``torch.utils.data.Dataset``.

    Item ``i`` is window ``i`` (episodes in order, then anchors): a TensorDict of batch
    ``[frame_stack - 1 + seq_len]`` with the stored keys, ``"episode"``, ``"step"`` and a
    bool ``"mask"``. ``dataset.__getitems__(ids)`` returns the ``[B, T]`` batch at once
    (one gather), so a stock ``DataLoader`` needs ``collate_fn=KnonikDataset.collate``
    (torch's default collate cannot stack TensorDicts): ``DataLoader(ds, batch_size=32,
    shuffle=True, collate_fn=ds.collate)``, also over a ``Subset``. :func:`make_dataloader`
    sets it, with the window sampler's order and prefetch hints.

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

    @staticmethod
    def collate(batch: Any) -> Any:
        """A DataLoader's ``collate_fn``: the batch of :meth:`__getitems__` as it is (a list
        of single windows, from a dataset wrapper without ``__getitems__``, is stacked)."""
        if isinstance(batch, list):
            return torch.stack(batch)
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


def _check_sizes(where: str, **sizes: int | None) -> None:
    """Each of ``batch_size``, ``seq_len``, ``num_batches`` given (not None) is an int >= 1."""
    units = {"batch_size": "windows per batch", "seq_len": "steps per window",
             "num_batches": "batches per pass"}  # fmt: skip
    for name, value in sizes.items():
        if value is not None or name != "num_batches":
            check_positive_int(value, name, where=where, unit=units[name])


def rank_window_counts(
    sampler: KnonikWindowSampler, lengths: np.ndarray, *, where: str = "make_dataloader"
) -> list[int]:
    """Windows each rank of ``sampler``'s job draws from (one epoch's worth per rank).

    The rank split depends only on the episode lengths, the seed, ``shuffle`` and the
    world size (:class:`~knonik_torchrl.samplers.shard.RankShard`), so every rank
    computes the same list locally, without a collective. O(episodes x world size).

    Raises:
        ValueError: some rank gets no window (more ranks than episodes with windows):
            raised on every rank, so that no rank waits for one that failed.

    Examples:
        >>> from knonik_torchrl.samplers import KnonikWindowSampler
        >>> s = KnonikWindowSampler(2, seed=0, rank=1, world_size=2)
        >>> rank_window_counts(s, np.array([3, 5, 4, 9]))
        [12, 9]
    """
    from knonik_torchrl.samplers.shard import RankShard
    from knonik_torchrl.samplers.windows import window_counts

    lengths = np.asarray(lengths, dtype=np.int64)
    counts = [
        len(RankShard(lengths, seq_len=sampler.seq_len, frame_stack=sampler.frame_stack,
                      pad=sampler.pad, seed=sampler.seed, shuffle=sampler.shuffle,
                      rank=r, world_size=sampler.world_size).windows)
        for r in range(sampler.world_size)
    ]  # fmt: skip
    if lengths.size and min(counts) == 0:
        empty = [r for r, n in enumerate(counts) if n == 0]
        holding = int(np.count_nonzero(window_counts(
            lengths, sampler.seq_len, frame_stack=sampler.frame_stack, pad=sampler.pad)))
        fix = (f"use world_size <= {holding} or add episodes" if holding < sampler.world_size
               else "use pad=True or a shorter seq_len, so that more episodes hold a window")
        raise ValueError(
            f"{where}: ranks {empty[:8]} of world_size={sampler.world_size} get no "
            f"window of seq_len={sampler.seq_len} from the {lengths.size} episode(s) "
            f"({holding} of them hold a window; the split is by episode), so the ranks "
            f"could not run the same number of batches: {fix}"
        )
    return counts


def _check_process_local(path: str | os.PathLike, num_workers: int) -> None:
    """Refuse DataLoader workers for a ``memory://`` dataset, which they cannot see."""
    url = os.fspath(path)
    if num_workers > 0 and isinstance(url, str) and url.lower().startswith("memory://"):
        raise ValueError(
            f"make_dataloader: {url} is a memory:// dataset, which lives only in this "
            f"process's memory, so num_workers={num_workers} worker processes cannot open "
            "it; pass num_workers=0, or write the dataset to a local path or an object "
            "store (s3://...)"
        )


class WindowBatchSampler(torch.utils.data.Sampler):
    """Batches of window ids drawn by a :class:`KnonikWindowSampler`.

    One pass yields ``num_batches`` batches (default: windows // batch_size). The window
    sampler's state carries over between passes; ``state_dict`` resumes it exactly.

    With ``world_size > 1`` the ranks split the dataset by episode, so their shares hold
    different numbers of windows; a DDP loop must still run the same number of steps on
    every rank (else the rank with more batches waits forever in an all-reduce). So the
    default ``num_batches`` is the **smallest** rank's windows // batch_size on every
    rank (:func:`rank_window_counts`, computed locally: the split depends only on the
    lengths, the seed and the world size). Like ``DistributedSampler(drop_last=True)``
    this keeps a pass within one epoch on every rank (``without_replacement``: no rank
    sees a window twice in a pass): every rank's epoch holds the smallest rank's count
    of windows (a larger rank leaves the rest of its shuffled windows out, others each
    epoch). The
    window sampler decides where an epoch ends: :func:`make_dataloader` builds it with
    ``drop_last=True``, so every batch is full and the fewer than ``batch_size``
    windows an epoch has left are skipped (a dataset with fewer windows than one batch
    gives one short batch of all of them). Pass the same ``seed`` on every rank;
    ``num_batches`` overrides.

    DataLoader workers make batches ahead of the caller (``num_workers *
    prefetch_factor`` of them), so the window sampler itself stands that far ahead of the
    batches received. Under a :class:`WindowDataLoader` (what :func:`make_dataloader`
    returns), which reports each batch it hands out (:meth:`consumed`), the batch sampler
    records the window sampler's state before each batch it yields and
    :meth:`state_dict` is the state before the first batch the caller has **not**
    received: a run resumed from it sees exactly the batches the interrupted one would
    have seen next, whatever ``num_workers`` and ``prefetch_factor``. Records of received
    batches are dropped (at most the batches in flight are kept). Batches drawn but never
    received (a pass left early: the DataLoader drops its workers' prefetched batches when
    the next pass starts) are skipped as they would be without a resume. Iterated by
    anything else (a plain ``DataLoader``, a loop), :meth:`state_dict` is the window
    sampler's own, ahead by the batches drawn but not consumed.

    Raises:
        ValueError: ``batch_size`` or ``num_batches`` is not an int >= 1; some rank of a
            job gets no window (see :func:`rank_window_counts`).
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
        _check_sizes(type(self).__name__, batch_size=batch_size, num_batches=num_batches)
        self.sampler = sampler
        self.view = _Lengths(np.asarray(lengths, dtype=np.int64), budget)
        self.batch_size = int(batch_size)
        if num_batches is None:
            # the smallest rank's windows (this rank's own share checked first): a pass
            # stays within every rank's epoch
            windows = sampler.epoch_windows(self.view)
            if sampler.world_size > 1:  # a rank without windows fails on every rank
                rank_window_counts(sampler, self.view.episode_lengths)
            num_batches = max(1, windows // self.batch_size)
        self.num_batches = int(num_batches)
        self._tracking = False  # a WindowDataLoader reports the batches it hands out
        self._drawn = 0  # batches yielded (drawn from the window sampler)
        self._received = 0  # batches the caller received (when tracking)
        # (batch number, window sampler state before it) of the batches not received yet
        self._before: deque[tuple[int, dict[str, Any]]] = deque()

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self) -> Iterator[WindowBatch]:
        if self._tracking and self._drawn > self._received:
            # a new pass: the batches drawn last pass but never received are gone (the
            # DataLoader drops what its workers had prefetched); number on from here
            self._drawn = self._received
            self._before.clear()
        for _ in range(self.num_batches):
            if self._tracking:
                self._before.append((self._drawn, self.sampler.state_dict()))
            ids = self.sampler.sample_windows(self.view, self.batch_size)
            batch = WindowBatch(ids.tolist())
            batch.prefetch = self.view.hint
            self._drawn += 1
            yield batch

    def track_consumption(self) -> None:
        """From now on, record states so that :meth:`state_dict` follows :meth:`consumed`."""
        self._tracking = True
        self._received = self._drawn
        self._before.clear()

    def consumed(self, batches: int = 1) -> None:
        """The caller received ``batches`` more batches (the :class:`WindowDataLoader`
        iterator calls it for each batch it hands out)."""
        self._received += batches
        while self._before and self._before[0][0] < self._received:
            self._before.popleft()

    def state_dict(self) -> dict[str, Any]:
        """The window sampler's state before the first batch the caller has not received
        (tracked by a :class:`WindowDataLoader`; else the window sampler's own state)."""
        if self._tracking and self._before and self._before[0][0] == self._received:
            return self._before[0][1]
        return self.sampler.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from ``state``: the next batch drawn is the one it was saved before."""
        self.sampler.load_state_dict(state)
        self._drawn = self._received
        self._before.clear()


class _CountingIterator:
    """A DataLoader iterator that reports each batch it hands out to the batch sampler.

    Every other attribute is the wrapped iterator's (``_shutdown_workers`` and the rest
    that :func:`~knonik_torchrl.loaders.base.stop_dataloader_workers` reads).
    """

    def __init__(self, inner: Any, batch_sampler: WindowBatchSampler) -> None:
        self._inner = inner
        self._batch_sampler = batch_sampler

    def __iter__(self) -> _CountingIterator:
        return self

    def __next__(self) -> Any:
        batch = next(self._inner)
        self._batch_sampler.consumed()
        return batch

    def __len__(self) -> int:
        return len(self._inner)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class WindowDataLoader(torch.utils.data.DataLoader):
    """The ``DataLoader`` :func:`make_dataloader` returns: its position is exact.

    Its iterators count the batches they hand out, so ``batch_sampler.state_dict()``
    (and :meth:`state_dict`, the same state) is the position of the first batch not yet
    received, however many batches the workers have made ahead (see
    :class:`WindowBatchSampler`); :meth:`load_state_dict` resumes from it, as
    torchdata's ``StatefulDataLoader`` does. Batches received inside a pass are counted
    at once (pin-memory and worker threads included: the count is taken in the
    caller's thread, when ``next()`` returns).

    :meth:`close` (or leaving a ``with`` block) stops its worker processes, the batches
    they have in flight received first (:func:`~knonik_torchrl.loaders.base.
    stop_dataloader_workers`), and closes the storage when :func:`make_dataloader`
    opened it (a :class:`KnonikStorage` passed in stays open: it is the caller's).
    """

    batch_sampler: WindowBatchSampler
    dataset: KnonikDataset

    def __init__(self, dataset: KnonikDataset, *, batch_sampler: WindowBatchSampler,
                 owns_storage: bool = False, **kwargs: Any) -> None:  # fmt: skip
        super().__init__(dataset, batch_sampler=batch_sampler, **kwargs)
        batch_sampler.track_consumption()
        self._owns_storage = owns_storage

    def close(self) -> None:
        """Stop the workers (their batches in flight received and dropped) and close the
        storage if this loader opened it. Iterating again afterwards starts new workers
        (and, with a closed storage, fails); later calls do nothing more."""
        from knonik_torchrl.loaders.base import stop_dataloader_workers

        iterator, self._iterator = self._iterator, None  # persistent workers' iterator
        try:
            if iterator is not None:
                stop_dataloader_workers(iterator)
        finally:
            if self._owns_storage:
                self.dataset.storage.close()

    def __enter__(self) -> WindowDataLoader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Any:
        return _CountingIterator(super().__iter__(), self.batch_sampler)

    def state_dict(self) -> dict[str, Any]:
        """The window sampler's state before the first batch not yet received (plain data)."""
        return self.batch_sampler.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`state_dict` (or ``batch_sampler.state_dict()``)."""
        self.batch_sampler.load_state_dict(state)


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
) -> WindowDataLoader:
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
        num_batches: batches per pass (default: windows // batch_size; with several
            ranks, the smallest rank's on every rank: see :class:`WindowBatchSampler`).
        pin_memory, multiprocessing_context: passed to ``DataLoader``.

    Returns:
        A :class:`WindowDataLoader` (a ``DataLoader``) whose ``batch_sampler.state_dict()``
        (or ``state_dict()``) is the position before the first batch the caller has not
        received, with any ``num_workers``: ``load_state_dict`` of it resumes the order.

    Raises:
        ValueError: ``batch_size``, ``seq_len`` or ``num_batches`` is not an int >= 1;
            ``memory://`` with ``num_workers > 0``; a rank of the job gets no window.
    """
    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

    _check_sizes("make_dataloader", batch_size=batch_size, seq_len=seq_len,
                 num_batches=num_batches)  # fmt: skip
    _check_process_local(path.path if isinstance(path, KnonikStorage) else path, num_workers)
    if isinstance(path, KnonikStorage):
        storage = path
    else:
        storage = KnonikStorage(path, cache=cache, max_active_episodes=max_active_episodes,
                                cache_dir=cache_dir, keys=keys, episodes=episodes,
                                **storage_kwargs)  # fmt: skip
    dataset = KnonikDataset(storage, seq_len=seq_len, frame_stack=frame_stack, pad=pad)
    sampler = KnonikWindowSampler(
        seq_len,
        seed=seed,
        pad=pad,
        shuffle=shuffle,
        frame_stack=frame_stack,
        without_replacement=without_replacement,
        drop_last=True,  # a pass is windows // batch_size full batches: one epoch each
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
    return WindowDataLoader(
        dataset,
        batch_sampler=batch_sampler,
        num_workers=num_workers,
        collate_fn=KnonikDataset.collate,  # batches arrive whole from __getitems__
        pin_memory=pin_memory,
        multiprocessing_context=multiprocessing_context if num_workers else None,
        persistent_workers=num_workers > 0,
        owns_storage=not isinstance(path, KnonikStorage),
    )
