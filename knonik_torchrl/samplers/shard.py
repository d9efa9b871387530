"""RankShard: one rank's episodes of a storage, their windows, and the seeded orders over them.

Pure numpy and immutable once built (the memoised orders are caches of pure functions of
the seed), so every sampling order can be tested on a shard built from a list of lengths.
A storage that grows needs a new shard.

Building a shard is O(episodes) (the rank split, the window offsets, the warm-up order
and its cumulative window counts); nothing in it is O(windows): the epoch orders over
all windows are :class:`~knonik_torchrl.samplers.streams.SeededBijection` s, evaluated
a batch at a time.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from knonik_torchrl.samplers.streams import (
    EPOCH_STREAM,
    QUEUE_STREAM,
    RANK_STREAM,
    VISIT_STREAM,
    WARMUP_STREAM,
    SeededBijection,
    seeded_permutation,
)
from knonik_torchrl.samplers.windows import WindowIndex

__all__ = ["RankShard"]

_QUEUE_MEMO = 4  # episode queues kept (asked for several times a batch)
_VISIT_MEMO = 4096  # per-visit window orders kept


class RankShard:
    """The episodes of one rank (a seeded split of the storage's) and their windows.

    Positions inside the shard ("sub-episodes", ``0..len(episodes)-1``) are what the
    orders work with; :attr:`episodes` maps them to the storage's episode ids.

    Args:
        lengths: the storage's episode lengths (``storage.episode_lengths``).

    Keyword Args:
        seq_len, frame_stack, pad: the window geometry (see :class:`WindowIndex`).
        seed: seeds the rank split and every order of the shard.
        shuffle: False keeps the storage's order everywhere (split and orders).
        rank, world_size: this rank gets ``split[rank::world_size]`` of the seeded split.

    Examples:
        >>> shard = RankShard(np.array([3, 5, 4]), seq_len=2, seed=0, rank=0, world_size=2)
        >>> shard.episodes.tolist(), len(shard.windows), shard.signature
        ([0, 1], 8, (3, 12))
        >>> shard.storage_ids([1, 1, 0])
        [1, 0]
    """

    def __init__(
        self,
        lengths: np.ndarray,
        *,
        seq_len: int,
        frame_stack: int = 1,
        pad: bool = True,
        seed: int,
        shuffle: bool = True,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        lengths = np.asarray(lengths, dtype=np.int64)
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        #: ``(episodes, steps)`` of the storage the shard was built for.
        self.signature = (int(lengths.size), int(lengths.sum()))
        #: windows over all the storage's episodes (maps to global step indices).
        self.index = WindowIndex(lengths, seq_len, frame_stack=frame_stack, pad=pad)
        split = seeded_permutation(self.seed, RANK_STREAM, n=lengths.size, shuffle=self.shuffle)
        #: storage ids of this rank's episodes, ascending.
        self.episodes = np.sort(split[rank::world_size]).astype(np.int64)
        #: their lengths.
        self.lengths = lengths[self.episodes]
        #: mean length over the storage's episodes (the unit of its byte cap).
        self.mean_length = float(lengths.mean()) if lengths.size else 0.0
        #: windows over this rank's episodes (flat window ids the orders draw).
        self.windows = WindowIndex(self.lengths, seq_len, frame_stack=frame_stack, pad=pad)
        #: windows an epoch yields on every rank: the smallest rank's count, as
        #: ``DistributedSampler(drop_last=True)`` evens ranks out (a larger rank's epoch
        #: leaves the rest of its shuffled windows out, others each epoch); one rank: all.
        self.epoch_windows = len(self.windows)
        if world_size > 1:
            per_episode = self.index.counts
            self.epoch_windows = int(min(
                per_episode[split[r::world_size]].sum() for r in range(world_size)))
        self._queues: dict[int, np.ndarray] = {}
        self._visits: dict[tuple[int, int], np.ndarray] = {}
        self._epoch: tuple[int, SeededBijection] | None = None
        self._warmup_order: np.ndarray | None = None
        self._warmup_held: np.ndarray | None = None
        self._warmup_perm: tuple[tuple[int, int], SeededBijection] | None = None

    @property
    def counts(self) -> np.ndarray:
        """Windows each of the rank's episodes yields."""
        return self.windows.counts

    def storage_ids(self, sub_episodes: Sequence[int] | np.ndarray) -> list[int]:
        """Storage episode ids of ``sub_episodes``, first occurrences in order."""
        return [int(e) for e in dict.fromkeys(int(x) for x in self.episodes[sub_episodes])]

    def queue(self, pass_: int) -> np.ndarray:
        """The rank's episodes in the order they enter the active pool in ``pass_``."""
        order = self._queues.get(pass_)
        if order is None:
            order = seeded_permutation(
                self.seed, QUEUE_STREAM, pass_, n=self.episodes.size, shuffle=self.shuffle
            )
            if len(self._queues) > _QUEUE_MEMO:
                self._queues.clear()
            self._queues[pass_] = order
        return order

    def visit_order(self, sub_episode: int, pass_: int) -> np.ndarray:
        """Window offsets of ``sub_episode`` in the order its visit from ``pass_`` yields them."""
        key = (sub_episode, pass_)
        order = self._visits.get(key)
        if order is None:
            count = int(self.counts[sub_episode])
            order = seeded_permutation(
                self.seed, VISIT_STREAM, pass_, sub_episode, n=count, shuffle=self.shuffle
            )
            if len(self._visits) > _VISIT_MEMO:
                self._visits.clear()
            self._visits[key] = order
        return order

    def epoch_order(self, epoch: int) -> SeededBijection:
        """The order of the rank's flat window ids in ``epoch``, evaluated lazily."""
        if self._epoch is None or self._epoch[0] != epoch:
            order = SeededBijection(
                self.seed, EPOCH_STREAM, epoch, n=len(self.windows), shuffle=self.shuffle
            )
            self._epoch = (epoch, order)
        return self._epoch[1]

    def epoch_permutation(self, epoch: int) -> np.ndarray:
        """Flat window ids of the rank in the order ``epoch`` yields them.

        The whole array (O(windows)): for tests and inspection; sampling evaluates
        :meth:`epoch_order` a batch at a time.
        """
        return self.epoch_order(epoch).order()

    @property
    def warmup_order(self) -> np.ndarray:
        """Sub-episodes with windows, in the seeded order the warm-up prefix grows along.

        The first queue pass, so with an active pool the warm-up and the pool agree.
        """
        if self._warmup_order is None:
            queue = self.queue(0)
            self._warmup_order = queue[self.counts[queue] > 0]
        return self._warmup_order

    @property
    def warmup_held(self) -> np.ndarray:
        """Cumulative window counts along :attr:`warmup_order` (computed once).

        ``warmup_held[p - 1]`` windows lie in a prefix of ``p`` episodes; a prefix's
        "warm-up window" ``j`` (``0 <= j < warmup_held[p - 1]``) is :meth:`warmup_locate`.
        """
        if self._warmup_held is None:
            self._warmup_held = np.cumsum(self.counts[self.warmup_order])
        return self._warmup_held

    def warmup_locate(self, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(sub_episode, anchor)`` of warm-up windows ``j``: windows numbered along
        :attr:`warmup_order`, episode after episode. O(log episodes) each."""
        held = self.warmup_held
        j = np.asarray(j, dtype=np.int64)
        k = np.searchsorted(held, j, side="right")
        order = self.warmup_order
        before = held[k] - self.counts[order[k]]
        return order[k].astype(np.int64), j - before + self.windows.anchor0

    def warmup_permutation(self, epoch: int, windows: int) -> SeededBijection:
        """The order in which ``epoch``'s warm-up takes the first ``windows`` warm-up windows."""
        key = (epoch, windows)
        if self._warmup_perm is None or self._warmup_perm[0] != key:
            order = SeededBijection(
                self.seed, WARMUP_STREAM, epoch, windows, n=windows, shuffle=self.shuffle
            )
            self._warmup_perm = (key, order)
        return self._warmup_perm[1]
