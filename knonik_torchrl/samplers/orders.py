"""The two orders over all of a rank's windows: uniform, and epochs without replacement.

An order draws a batch of windows of a :class:`~knonik_torchrl.samplers.shard.RankShard`
as ``(sub_episode, anchor)`` arrays. During the warm-up the sampler passes a ``prefix``
(the batch may draw from the first ``prefix`` episodes of ``shard.warmup_order``, see
:class:`~knonik_torchrl.samplers.warmup.WarmupSchedule`); ``None`` means the strict
order. Random draws come from the generator the sampler passes (its ``DRAW_STREAM``),
seeded permutations from the shard; an order's own state is only its position.

Every draw is O(batch x log episodes), whatever the number of windows: no array over
all windows (or all episodes) is built or scanned per batch.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from knonik_torchrl.samplers.shard import RankShard

__all__ = ["WindowOrder", "UniformOrder", "EpochOrder", "epoch_done"]


class WindowOrder(Protocol):
    """What the sampler needs of an order over all of a rank's windows."""

    ran_out: bool

    def draw(
        self, shard: RankShard, rng: np.random.Generator, batch_size: int, prefix: int | None,
    ) -> tuple[np.ndarray, np.ndarray]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class UniformOrder:
    """Uniform over every window of the rank, with replacement: a true global shuffle.

    With a warm-up ``prefix``: uniform over the windows of the first ``prefix`` episodes
    of ``shard.warmup_order``. Stateless (every draw comes from ``rng``); ``ran_out`` is
    False after every draw (it never runs out; setting it, as ``ReplayBuffer.__iter__``
    may, only sets the flag until the next draw).

    Examples:
        >>> shard = RankShard(np.array([3, 5]), seq_len=2, seed=0)
        >>> episodes, anchors = UniformOrder().draw(shard, np.random.default_rng(0), 4, None)
        >>> bool(((anchors >= 0) & (anchors < shard.lengths[episodes])).all())
        True
        >>> episodes, _ = UniformOrder().draw(shard, np.random.default_rng(0), 4, 1)
        >>> episodes.tolist() == [int(shard.warmup_order[0])] * 4
        True
    """

    def __init__(self) -> None:
        self.ran_out = False

    def draw(
        self, shard: RankShard, rng: np.random.Generator, batch_size: int, prefix: int | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        self.ran_out = False
        if prefix is None:
            return shard.windows.locate(rng.integers(0, len(shard.windows), batch_size))
        held = int(shard.warmup_held[prefix - 1])
        return shard.warmup_locate(rng.integers(0, held, batch_size))

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


def epoch_done(left: int, batch_size: int, drop_last: bool) -> bool:
    """Whether an epoch (pass) with ``left`` windows still to draw has ended: none left,
    or, with ``drop_last``, too few for a full batch.

    Examples:
        >>> epoch_done(0, 4, False), epoch_done(3, 4, False), epoch_done(3, 4, True)
        (True, False, True)
    """
    return left <= 0 or (drop_last and left < batch_size)


#: The epoch order's layout (kept in its state; a state without it is refused).
_EPOCH_LAYOUT = "bijection-1"


class EpochOrder:
    """Epochs: each a seeded permutation of all the rank's windows (in order without shuffle).

    The permutation is ``shard.epoch_order(epoch)``, a
    :class:`~knonik_torchrl.samplers.streams.SeededBijection` read from a cursor (its
    next slot), never materialised. Every window comes exactly once per epoch, and no
    batch mixes two epochs; :attr:`ran_out` is True after the draw that ended an epoch.
    As TorchRL's ``SamplerWithoutReplacement(drop_last=...)``: with ``drop_last=False``
    the epoch's last batch holds only the windows left (a short batch); with
    ``drop_last=True`` the epoch ends after its last full batch, the fewer than
    ``batch_size`` windows left are skipped (an epoch smaller than one batch still comes
    whole). With a warm-up ``prefix`` a batch takes windows of the first
    ``prefix`` episodes of the warm-up order that the epoch has not yielded yet, in the
    order ``shard.warmup_permutation(epoch, windows)`` gives them (then the next windows
    at the cursor, if too few), and the cursor later skips them ("taken"), so the
    warm-up only reorders the epoch. ``taken`` holds at most a batch per warm-up batch
    (``log2(episodes)`` of them). ``ran_out`` is a plain flag, as TorchRL's
    ``SamplerWithoutReplacement.ran_out``: setting it (``ReplayBuffer.__iter__`` clears
    it at each pass) moves nothing, and each draw sets it anew.

    Examples:
        >>> shard = RankShard(np.array([3, 5]), seq_len=2, seed=0)
        >>> order = EpochOrder()
        >>> drawn = [order.draw(shard, None, 3, None) for _ in range(3)]
        >>> [d[0].size for d in drawn], order.ran_out, order.state_dict()["epoch"]
        ([3, 3, 2], True, 1)
        >>> ids = np.concatenate([shard.windows.window_id(*d) for d in drawn])
        >>> sorted(ids.tolist())
        [0, 1, 2, 3, 4, 5, 6, 7]
        >>> order = EpochOrder(drop_last=True)
        >>> [order.draw(shard, None, 3, None)[0].size for _ in range(2)], order.ran_out
        ([3, 3], True)
    """

    def __init__(self, drop_last: bool = False) -> None:
        self.drop_last = bool(drop_last)
        self.epoch = 0
        self.cursor = 0  # next slot of the epoch's order
        self.yielded = 0  # windows of the epoch drawn so far (at the cursor or taken ahead)
        # window ids drawn ahead of the cursor by the warm-up, sorted (a few hundred at most)
        self.taken = np.empty(0, dtype=np.int64)
        self.ran_out = False

    def draw(
        self, shard: RankShard, rng: np.random.Generator | None, batch_size: int,
        prefix: int | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The next ``batch_size`` windows of the epoch order (``rng`` is not used)."""
        return shard.windows.locate(self._next_ids(shard, batch_size, prefix))

    def _next_ids(self, shard: RankShard, batch_size: int, prefix: int | None) -> np.ndarray:
        n = shard.epoch_windows  # this rank's windows, or fewer: the smallest rank's
        if len(shard.windows) == 0:
            raise ValueError(
                f"EpochOrder: the shard holds no window (lengths "
                f"{shard.lengths[:8].tolist()}); use pad=True or a shorter seq_len."
            )
        if n == 0:
            raise ValueError(
                "EpochOrder: another rank of the job holds no window, so an epoch, which "
                "every rank draws alike, holds none: use fewer ranks than episodes with "
                "windows"
            )
        self.ran_out = False
        if prefix is not None and batch_size < n - self.yielded:
            # Take the batch from the prefix windows this epoch has not yielded, and mark
            # them so the cursor skips them later: each window still comes once.
            ids = self._from_prefix(shard, batch_size, prefix)
            if ids.size < batch_size:  # too few left there: the next ones at the cursor
                ids = np.concatenate([ids, self._from_cursor(shard, batch_size - ids.size)])
        else:
            ids = self._from_cursor(shard, batch_size)  # the epoch's next ones: maybe fewer
        if (epoch_done(n - self.yielded, batch_size, self.drop_last)
                or self.cursor >= shard.epoch_order(self.epoch).slots):  # fmt: skip
            self.epoch, self.cursor, self.yielded, self.ran_out = self.epoch + 1, 0, 0, True
            self.taken = np.empty(0, dtype=np.int64)
        return ids

    def _is_taken(self, ids: np.ndarray) -> np.ndarray:
        """Whether each of ``ids`` is taken: O(len(ids) x log taken)."""
        taken = self.taken
        if not taken.size:
            return np.zeros(ids.shape, dtype=bool)
        at = np.minimum(np.searchsorted(taken, ids), taken.size - 1)
        return taken[at] == ids

    def _from_cursor(self, shard: RankShard, count: int) -> np.ndarray:
        """Up to ``count`` windows of this epoch from the cursor on, skipping taken ones."""
        order = shard.epoch_order(self.epoch)
        n = len(shard.windows)  # the order's density; the epoch ends at epoch_windows
        need = min(count, shard.epoch_windows - self.yielded)
        parts = []
        while need > 0 and self.cursor < order.slots:
            # about ``n / slots`` of the slots hold a window: scan a little more than that
            span = -(-need * order.slots // n) * 5 // 4 + 16
            stop = min(self.cursor + span, order.slots)
            values, slots = order.scan(self.cursor, stop)
            ahead = self._is_taken(values)
            fresh, fresh_slots = values[~ahead], slots[~ahead]
            if fresh.size > need:  # the cursor stops right after the last one used
                stop = int(fresh_slots[need - 1]) + 1
                fresh = fresh[:need]
            passed = values[ahead & (slots < stop)]
            if passed.size:  # the cursor passed them: nothing to skip any more
                self.taken = np.setdiff1d(self.taken, passed)
            self.cursor = stop
            self.yielded += int(fresh.size)
            need -= int(fresh.size)
            parts.append(fresh)
        return np.concatenate(parts) if parts else np.empty(0, dtype=np.int64)

    def _from_prefix(self, shard: RankShard, count: int, prefix: int) -> np.ndarray:
        """Up to ``count`` windows of the prefix the epoch has not yielded; marks them taken.

        Scans the prefix's warm-up permutation from its start: a window is skipped when
        taken already or behind the cursor. The scan stops after ``4 * (count + taken)``
        windows' worth of slots (plus a few): enough unless the cursor has passed most of
        the prefix, and then the batch is completed from the cursor.
        """
        windows = int(shard.warmup_held[prefix - 1])
        perm = shard.warmup_permutation(self.epoch, windows)
        epoch_order = shard.epoch_order(self.epoch)
        taken = self.taken.size
        limit = min(perm.slots, -(-4 * (count + taken) * perm.slots // windows) + 64)
        parts: list[np.ndarray] = []
        found, start = 0, 0
        while found < count and start < limit:
            span = -(-(count - found + taken) * perm.slots // windows) * 5 // 4 + 16
            stop = min(start + span, limit)
            ids = shard.windows.window_id(*shard.warmup_locate(perm.scan(start, stop)[0]))
            free = ~self._is_taken(ids)
            if self.cursor:
                free &= epoch_order.slot_of(ids) >= self.cursor
            ids = ids[free][: count - found]
            parts.append(ids)
            found += int(ids.size)
            start = stop
        chosen = np.concatenate(parts) if parts else np.empty(0, dtype=np.int64)
        self.taken = np.union1d(self.taken, chosen)
        self.yielded += int(chosen.size)
        return chosen

    def state_dict(self) -> dict[str, Any]:
        return {
            "layout": _EPOCH_LAYOUT,
            "epoch": self.epoch,
            "cursor": self.cursor,
            "yielded": self.yielded,
            "taken": self.taken.tolist(),
            "ran_out": self.ran_out,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("layout") != _EPOCH_LAYOUT:
            raise ValueError(
                f"EpochOrder.load_state_dict: the state has layout "
                f"{state.get('layout')!r}, expected {_EPOCH_LAYOUT!r} (epochs as seeded "
                "bijections, taken windows by id): it was saved by an earlier version whose "
                "epoch order differs; start the epoch afresh (a new sampler) instead."
            )
        self.epoch = int(state["epoch"])
        self.cursor = int(state["cursor"])
        self.yielded = int(state["yielded"])
        self.taken = np.unique(np.asarray(state["taken"], dtype=np.int64))
        self.ran_out = bool(state["ran_out"])
