"""WarmupSchedule: the first batches draw from a growing prefix of the episode order.

Uniform sampling makes the very first batch touch most episodes, and a cold cache must
decode all of them before that batch exists. During the warm-up, batch ``b`` draws only
from the first ``episodes * 2**b`` episodes of the seeded order (at least enough of them
to hold a batch of windows); the warm-up ends at the first batch whose prefix would
cover every episode. The schedule is a pure function of the batch index, the batch
size and the window counts, never of timing or of what the cache holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["WarmupSchedule"]


@dataclass
class WarmupSchedule:
    """Where the warm-up stands: whether it runs, and how many of its batches were drawn.

    Args:
        episodes: episodes the first batch draws from (the prefix doubles every batch).
        warming: the warm-up is still running (False: sample strictly from now on).
        batches: warm-up batches drawn so far.

    Examples:
        >>> w = WarmupSchedule(episodes=1)
        >>> counts = np.array([4, 4, 4, 4, 4, 4, 4, 4])  # windows of the ordered episodes
        >>> sizes = []
        >>> while (size := w.prefix(counts, batch_size=2)) is not None:
        ...     sizes.append(size)
        ...     w.advance()
        >>> sizes, w.warming
        ([1, 2, 4], False)
        >>> w, live = WarmupSchedule(episodes=1), []  # an active pool of 5 entries
        >>> for _ in range(4):
        ...     live.append(w.live(5))
        ...     w.advance()
        >>> live, w.warming
        ([1, 2, 4, 5], False)
    """

    episodes: int = 1
    warming: bool = True
    batches: int = 0

    @property
    def limit(self) -> int:
        """Episodes the next batch may draw from: ``episodes * 2**batches``."""
        return self.episodes << min(self.batches, 62)

    @property
    def first(self) -> bool:
        """The next batch is the warm-up's first (it hints only its own episodes)."""
        return self.warming and self.batches == 0

    def prefix(self, counts: np.ndarray, batch_size: int) -> int | None:
        """Leading episodes of the warm-up order the next batch draws from.

        Args:
            counts: windows of each episode, in the warm-up order.
            batch_size: windows in the batch; the prefix holds at least that many.

        Returns:
            The prefix length, or None once the warm-up is over (it ends here when the
            prefix would cover every episode).
        """
        return self.prefix_held(np.cumsum(counts), batch_size)

    def prefix_held(self, held: np.ndarray, batch_size: int) -> int | None:
        """:meth:`prefix` from the cumulative counts ``held = np.cumsum(counts)``.

        O(log episodes): the sampler computes ``held`` once per storage
        (:attr:`~knonik_torchrl.samplers.shard.RankShard.warmup_held`).
        """
        if not self.warming:
            return None
        size = self.limit
        if size < held.size:  # at least a batch of distinct windows
            size = max(size, int(np.searchsorted(held, batch_size)) + 1)
        if size >= held.size:
            self.warming = False
            return None
        return size

    def live(self, available: int) -> int:
        """How many of ``available`` active-pool entries the next batch draws from.

        The warm-up ends here once that is all of them.
        """
        if not self.warming:
            return available
        active = min(available, self.limit)
        self.warming = active < available
        return active

    def advance(self) -> None:
        """Count a drawn batch (a no-op once the warm-up is over)."""
        if self.warming:
            self.batches += 1

    def stop(self) -> None:
        """End the warm-up now (orders that need none)."""
        self.warming = False

    def state_dict(self) -> dict[str, Any]:
        return {"warming": self.warming, "batches": self.batches}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.warming = bool(state["warming"])
        self.batches = int(state["batches"])
