"""The active-pool order: windows from a few resident episodes that take turns.

Used when the storage's residency budget caps its decoded episodes (``max_active_episodes=k``) or a
``pool_size`` is given. Episodes enter the pool in a seeded queue (one pass after
another, :data:`~knonik_torchrl.samplers.streams.QUEUE_STREAM`); each batch draws its
windows from the live entries in proportion to their window counts, and without
replacement inside a visit (:data:`~knonik_torchrl.samplers.streams.VISIT_STREAM`); an
entry retires once it has yielded its share, and the next queued episode, decoded in
the background meanwhile, takes its place. The very first pool is staggered (shares
``1/size, 2/size, ...`` of the counts) so that retirements are spread out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from knonik_torchrl.samplers.orders import epoch_done
from knonik_torchrl.samplers.shard import RankShard
from knonik_torchrl.samplers.warmup import WarmupSchedule

__all__ = [
    "Hint", "PoolEntry", "PoolCapacity", "pool_capacity", "EpisodeQueue", "ActivePoolOrder"
]

#: Called with sub-episodes to decode next, most wanted first (the storage's prefetch).
Hint = Callable[[Sequence[int] | np.ndarray], None]


@dataclass
class PoolEntry:
    """One episode visit in the active pool.

    Args:
        episode: the sub-episode (position among the rank's episodes).
        epoch: the queue pass that seeds this visit's window order.
        share: windows the visit yields before it retires.
        drawn: windows yielded so far (the next one is ``visit_order[drawn]``).
    """

    episode: int
    epoch: int
    share: int
    drawn: int = 0


@dataclass(frozen=True)
class PoolCapacity:
    """How large the active pool may grow.

    Args:
        episodes: most entries in the pool.
        depth: episodes decoded ahead of the pool (prefetch hints beyond it).
        steps: most steps the pool's episodes hold together (None: no step cap); the
            pool then keeps at least one entry.
    """

    episodes: int
    depth: int
    steps: float | None = None


class PoolBudget(Protocol):
    """What the pool reads of a storage's residency budget (``storage.budget``).

    ``capacity``: the count cap k (None: uncapped); ``pool_limits(reserve)``: the most
    episodes and steps an active pool may hold with ``reserve`` episodes decoded ahead
    of it (``.episodes``, ``.steps``). The storage owns the arithmetic (k mean-sized
    decoded episodes); the sampler only picks the reserve.
    """

    capacity: int | None

    def pool_limits(self, reserve: int) -> Any: ...


def pool_capacity(
    pool_size: int | None,
    prefetch_depth: int | None,
    budget: PoolBudget | None,
) -> PoolCapacity | None:
    """The active pool's capacity, or None when the sampler uses no pool.

    A ``pool_size`` wins (depth 2 unless given, no step cap). Otherwise a storage budget
    with a count cap ``k`` sizes it: depth 0, 1 or 2 episodes decoded ahead as ``k``
    grows, and ``budget.pool_limits(depth)`` for the rest.

    Examples:
        >>> from types import SimpleNamespace as NS
        >>> budget = NS(capacity=4, pool_limits=lambda r: NS(episodes=4 - r, steps=(4 - r) * 10.0))
        >>> pool_capacity(None, None, budget)
        PoolCapacity(episodes=3, depth=1, steps=30.0)
        >>> pool_capacity(3, None, budget), pool_capacity(None, None, None)
        (PoolCapacity(episodes=3, depth=2, steps=None), None)
    """
    if pool_size is not None:
        return PoolCapacity(pool_size, 2 if prefetch_depth is None else prefetch_depth)
    k = None if budget is None else budget.capacity
    if k is None:
        return None
    depth = prefetch_depth
    if depth is None:
        depth = 0 if k == 1 else 1 if k <= 4 else 2
    limits = budget.pool_limits(depth)  # type: ignore[union-attr]
    return PoolCapacity(int(limits.episodes), depth, limits.steps)


class EpisodeQueue:
    """Position in the endless queue of episodes that enter the pool, pass after pass.

    Episodes without windows are skipped.

    Examples:
        >>> shard = RankShard(np.array([3, 0, 4]), seq_len=2, seed=0, shuffle=False)
        >>> q = EpisodeQueue()
        >>> q.peek(shard, 3), [q.next(shard) for _ in range(3)], (q.epoch, q.pos)
        ([0, 2, 0], [0, 2, 0], (1, 1))
    """

    def __init__(self) -> None:
        self.epoch = 0  # the queue pass
        self.pos = 0  # next position in that pass's queue

    @property
    def started(self) -> bool:
        return self.epoch != 0 or self.pos != 0

    def next(self, shard: RankShard) -> int:
        """Take the next sub-episode with windows."""
        while True:
            queue = shard.queue(self.epoch)
            if self.pos >= queue.size:
                self.epoch, self.pos = self.epoch + 1, 0
                continue
            sub_ep = int(queue[self.pos])
            self.pos += 1
            if shard.counts[sub_ep] > 0:
                return sub_ep

    def peek(self, shard: RankShard, count: int) -> list[int]:
        """The next ``count`` sub-episodes with windows, not taken (a bounded look)."""
        out: list[int] = []
        epoch, pos = self.epoch, self.pos
        for _ in range(4 * count + 4):
            if len(out) >= count:
                break
            queue = shard.queue(epoch)
            if pos >= queue.size:
                epoch, pos = epoch + 1, 0
                continue
            if shard.counts[queue[pos]] > 0:
                out.append(int(queue[pos]))
            pos += 1
        return out


class ActivePoolOrder:
    """The active-pool order (see the module docstring); its state: the entries and queue.

    Examples:
        >>> shard = RankShard(np.array([3, 5, 4, 6]), seq_len=2, seed=0)
        >>> order, hints = ActivePoolOrder(), []
        >>> episodes, anchors = order.draw(shard, np.random.default_rng(0), 6,
        ...                                PoolCapacity(2, 1), WarmupSchedule(), hints.append)
        >>> len(order.entries), hints[0] == shard.queue(0)[:1].tolist()  # only its episode
        (2, True)
    """

    def __init__(self) -> None:
        self.entries: list[PoolEntry] = []
        self.queue = EpisodeQueue()
        # epoch-style passes (the sampler's without_replacement or shuffle=False): windows
        # drawn in the current pass, and whether the last draw ended one
        self.pass_drawn = 0
        self.ran_out = False

    def pass_batch(self, windows: int, batch_size: int, drop_last: bool) -> int:
        """Windows the next batch draws when passes hold ``windows`` (an epoch's worth):
        ``batch_size``, or the pass's remainder (``drop_last=False``, or an epoch smaller
        than one batch)."""
        left = windows - self.pass_drawn
        return batch_size if drop_last and windows >= batch_size else min(batch_size, left)

    def end_pass(self, drawn: int, windows: int, batch_size: int, drop_last: bool) -> int:
        """Count a batch of ``drawn`` windows (:meth:`pass_batch`'s); set :attr:`ran_out`
        when it ended the pass (``drop_last``: when the next would not be full).

        Returns the windows the pass has left that ``drop_last`` skips: the caller draws
        and drops them, so that every pass consumes an epoch's worth of the stream (left
        in it, they opened the next pass, which then slid further into the queue's next
        epoch pass after pass, repeating windows within a pass).
        """
        self.pass_drawn += drawn
        left = windows - self.pass_drawn
        self.ran_out = epoch_done(left, batch_size, drop_last)
        if not self.ran_out:
            return 0
        self.pass_drawn = 0
        return max(left, 0) if drop_last else 0

    def restart(self) -> None:
        """Empty the pool (the storage changed); the queue goes on where it was."""
        self.entries = []

    def fill(self, shard: RankShard, size: int, budget: float | None, *, warming: bool) -> None:
        """Top the pool up to ``size`` entries within ``budget`` steps (one entry at least)."""
        # the very first pool (nothing taken from the queue yet) is staggered; a pool
        # emptied later (one long episode at a time) refills with whole shares
        first = not self.entries and not self.queue.started
        held = sum(int(shard.lengths[entry.episode]) for entry in self.entries)
        while len(self.entries) < size:
            if budget is not None and self.entries:
                upcoming = self.queue.peek(shard, 1)
                if upcoming and held + int(shard.lengths[upcoming[0]]) > budget:
                    break  # wait for a retirement to make room
            # the pass the queue stands at before taking: when that pass is used up, the
            # episode comes from the next pass's queue but its visit keeps this number
            epoch = self.queue.epoch
            sub_ep = self.queue.next(shard)
            count = int(shard.counts[sub_ep])
            share = count
            if first:  # stagger the first pool so episodes retire one at a time
                # (with the warm-up, the first entries enter first, so they keep the most)
                rank = size - len(self.entries) if warming else len(self.entries) + 1
                share = max(1, math.ceil(count * rank / size))
            self.entries.append(PoolEntry(sub_ep, epoch, share))
            held += int(shard.lengths[sub_ep])

    def draw(
        self,
        shard: RankShard,
        rng: np.random.Generator,
        batch_size: int,
        capacity: PoolCapacity,
        warmup: WarmupSchedule,
        hint: Hint | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(sub_episode, anchor)`` of the next ``batch_size`` windows; hints decodes.

        ``warmup`` bounds how many entries are live this batch (and advances);
        ``hint`` (None: no prefetching) is asked for the pool and the next episodes.
        """
        size, depth, steps = capacity.episodes, capacity.depth, capacity.steps
        self.fill(shard, size, steps, warming=warmup.warming)
        active = warmup.live(len(self.entries))
        # The first batch asks only for the episodes it draws from, so that no other
        # decode competes with theirs; later batches hint the pool and the next episodes.
        first = warmup.first
        if first:
            if hint is not None:
                hint([entry.episode for entry in self.entries[:active]])
        else:
            self._prefetch(shard, hint, depth)
        warmup.advance()
        sub_eps = np.empty(batch_size, dtype=np.int64)
        windows = np.empty(batch_size, dtype=np.int64)
        # Episodes that retire during this batch are still read by this batch's
        # ``storage.get``: the hints below keep them first, so the cache does not evict
        # them for the next decode (and then decode them again, synchronously, in get).
        # Episodes joining the pool during a batch go live with the next batch (unless
        # every live one retired): a batch reads only the pool it started with, which
        # fits the storage's cache, while the newcomers decode in the background.
        # Between two retirements the live set, and so the categorical over it (weights:
        # window counts), is fixed: its draws are made in one vectorised call, and those
        # left after a retirement are drawn again over the new live set.
        retired: list[int] = []
        live = min(active, len(self.entries))
        i = 0
        while i < batch_size:
            if live == 0:
                live = min(active, len(self.entries))
            ids = [entry.episode for entry in self.entries[:live]]
            cum = np.cumsum(shard.counts[ids].astype(np.float64))
            picks = np.searchsorted(cum, rng.random(batch_size - i) * cum[-1], "right")
            for j in picks.tolist():
                entry = self.entries[j]
                sub_eps[i] = entry.episode
                windows[i] = shard.visit_order(entry.episode, entry.epoch)[entry.drawn]
                entry.drawn += 1
                i += 1
                if entry.drawn < entry.share:
                    continue
                self.entries.pop(j)
                live -= 1  # the live entries lead the pool; newcomers join at its end
                retired.append(entry.episode)
                self.fill(shard, size, steps, warming=warmup.warming)
                if not first:
                    self._prefetch(shard, hint, depth, retired)
                elif hint is not None:  # the first batch draws from its successor now
                    ahead = retired[::-1] + [e.episode for e in self.entries[:active]]
                    hint(list(dict.fromkeys(ahead))[: active + depth])
                break  # the live set changed
        return sub_eps, windows + shard.windows.anchor0

    def _prefetch(
        self, shard: RankShard, hint: Hint | None, depth: int, retired: list[int] | None = None
    ) -> None:
        """Hint ``retired`` (still read by the batch being drawn), the pool, the next ones."""
        if hint is None:
            return
        pool = [entry.episode for entry in self.entries]
        wanted = list(dict.fromkeys((retired or [])[::-1] + pool + self.queue.peek(shard, depth)))
        # at most pool + depth episodes (what the cache holds): a retiree delays the
        # decode of the farthest next episode by a batch
        hint(wanted[: len(pool) + depth])

    def state_dict(self) -> dict[str, Any]:
        return {
            "entries": [asdict(entry) for entry in self.entries],
            "queue_epoch": self.queue.epoch,
            "queue_pos": self.queue.pos,
            "pass_drawn": self.pass_drawn,
            "ran_out": self.ran_out,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.entries = [
            PoolEntry(**{name: int(value) for name, value in entry.items()})
            for entry in state["entries"]
        ]
        self.queue.epoch = int(state["queue_epoch"])
        self.queue.pos = int(state["queue_pos"])
        # states saved before passes existed: a pass starts here
        self.pass_drawn = int(state.get("pass_drawn", 0))
        self.ran_out = bool(state.get("ran_out", False))
