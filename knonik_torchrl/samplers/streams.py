"""Named random streams of the window sampler.

Every random choice of :class:`~knonik_torchrl.samplers.KnonikWindowSampler` comes from
a NumPy generator seeded with ``[seed, STREAM, *key]``: one stream per kind of choice,
keyed by what it orders, so a choice never depends on how many draws another one made
(an epoch's permutation is the same whether the warm-up ran or not, an episode's window
order the same whatever the pool around it). The numbers are part of the sampled
sequences: changing one changes every seeded run (``tests/test_golden_batches.py``).

Orders over a few thousand items are NumPy permutations (:func:`seeded_permutation`);
orders over every window of a dataset (hundreds of millions) are never materialised:
:class:`SeededBijection` evaluates a seeded permutation of ``range(n)`` at the positions
asked for (and inverts it), in O(1) per value after an O(1) setup.

Examples:
    >>> seeded_permutation(0, EPOCH_STREAM, 0, n=5).tolist() == (
    ...     np.random.default_rng([0, EPOCH_STREAM, 0]).permutation(5).tolist())
    True
    >>> seeded_permutation(0, EPOCH_STREAM, 0, n=5, shuffle=False).tolist()
    [0, 1, 2, 3, 4]
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DRAW_STREAM",
    "QUEUE_STREAM",
    "VISIT_STREAM",
    "EPOCH_STREAM",
    "WARMUP_STREAM",
    "RANK_STREAM",
    "draw_generator",
    "seeded_permutation",
    "SeededBijection",
]

#: ``[seed, DRAW_STREAM]``: the one generator whose state advances batch by batch (kept
#: in ``state_dict``): uniform window ids, warm-up draws, the pool's length-weighted picks.
DRAW_STREAM = 0
#: ``[seed, QUEUE_STREAM, pass]``: the order in which the rank's episodes enter the active
#: pool in queue pass ``pass``; pass 0 is also the order the warm-up prefix grows along.
QUEUE_STREAM = 1
#: ``[seed, VISIT_STREAM, pass, episode]``: the order of an episode's windows during its
#: pool visit that entered in queue pass ``pass`` (``episode``: position in the rank).
VISIT_STREAM = 2
#: ``[seed, EPOCH_STREAM, epoch]``: the permutation of all the rank's windows in an epoch
#: (``without_replacement=True``).
EPOCH_STREAM = 3
#: ``[seed, WARMUP_STREAM, epoch, windows]``: the order in which a warm-up batch of an
#: epoch (``without_replacement=True``) takes the windows of a prefix of ``windows``
#: windows (the prefix's episodes' windows, in warm-up order).
WARMUP_STREAM = 4
#: ``[seed, RANK_STREAM]``: the permutation of the storage's episodes dealt out to ranks
#: (``rank::world_size``), the same on every rank.
RANK_STREAM = 9


def draw_generator(seed: int) -> np.random.Generator:
    """A fresh generator of the ``DRAW_STREAM`` for ``seed``."""
    return np.random.Generator(np.random.PCG64([seed, DRAW_STREAM]))


def seeded_permutation(
    seed: int, stream: int, *key: int, n: int, shuffle: bool = True
) -> np.ndarray:
    """``arange(n)`` permuted by stream ``[seed, stream, *key]`` (in order without shuffle)."""
    if not shuffle:
        return np.arange(n)
    return np.random.default_rng([seed, stream, *key]).permutation(n)


_ROUNDS = 4  # Feistel rounds (Luby-Rackoff: 4 make a pseudo-random permutation)
_C1 = np.uint64(0xBF58476D1CE4E5B9)  # splitmix64's finaliser constants
_C2 = np.uint64(0x94D049BB133111EB)


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: a bijective 64-bit mix with full avalanche (wraps)."""
    z = (z ^ (z >> np.uint64(30))) * _C1
    z = (z ^ (z >> np.uint64(27))) * _C2
    return z ^ (z >> np.uint64(31))


class SeededBijection:
    """A seeded order of ``range(n)`` that is never materialised: slot ``s`` holds ``perm(s)``.

    A balanced Feistel network permutes the ``slots`` (the smallest power of 4 that is at
    least ``n``, so fewer than ``4 n``), its round keys drawn from ``[seed, stream, *key]``;
    the order is the slots' values that are ``< n``, in slot order (a uniformly random
    permutation restricted to a subset is a uniformly random permutation of it). A
    window of slots costs one vectorised pass, a value's slot one inverse pass: building
    one is O(1), and nothing grows with ``n``. Without ``shuffle`` slot ``s`` holds ``s``
    (``slots == n``).

    Args:
        seed, stream, key: the named stream (see the module docstring).

    Keyword Args:
        n: the size of the domain.
        shuffle: False gives the identity order.

    Examples:
        >>> perm = SeededBijection(0, EPOCH_STREAM, 0, n=10)
        >>> perm.slots
        16
        >>> values, slots = perm.scan(0, perm.slots)
        >>> sorted(values.tolist()) == list(range(10)), values.tolist() != list(range(10))
        (True, True)
        >>> bool((perm.slot_of(values) == slots).all()), perm.order().tolist() == values.tolist()
        (True, True)
        >>> SeededBijection(0, EPOCH_STREAM, 0, n=4, shuffle=False).order().tolist()
        [0, 1, 2, 3]
    """

    def __init__(self, seed: int, stream: int, *key: int, n: int, shuffle: bool = True):
        self.n = int(n)
        self.shuffle = bool(shuffle) and self.n > 1
        half = max(1, -(-max(self.n - 1, 1).bit_length() // 2))
        #: slots ``0..slots-1``; ``n`` of them hold a value of the order.
        self.slots = (1 << (2 * half)) if self.shuffle else self.n
        self._half = np.uint64(half)
        self._mask = np.uint64((1 << half) - 1)
        keys = np.random.default_rng([seed, stream, *key]).integers(0, 2**63, _ROUNDS)
        self._keys = [np.uint64(k) for k in keys.tolist()]

    def __len__(self) -> int:
        return self.n

    def _rounds(self, x: np.ndarray, forward: bool) -> np.ndarray:
        half, mask = self._half, self._mask
        left, right = x >> half, x & mask
        if forward:
            for k in self._keys:
                left, right = right, left ^ (_mix(right ^ k) & mask)
        else:
            for k in reversed(self._keys):
                left, right = right ^ (_mix(left ^ k) & mask), left
        return ((left << half) | right).astype(np.int64)

    def scan(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """``(values, slots)`` of the order held by slots ``start..stop-1``, in slot order."""
        slots = np.arange(max(0, start), min(stop, self.slots), dtype=np.int64)
        if not self.shuffle:
            return slots, slots.copy()
        values = self._rounds(slots.astype(np.uint64), True)
        inside = values < self.n
        return values[inside], slots[inside]

    def slot_of(self, values: np.ndarray) -> np.ndarray:
        """The slots holding ``values`` (each in ``[0, n)``)."""
        values = np.asarray(values, dtype=np.int64)
        if not self.shuffle:
            return values.copy()
        return self._rounds(values.astype(np.uint64), False)

    def order(self) -> np.ndarray:
        """The whole order as an array: O(n) time and memory, for tests and small domains."""
        return np.concatenate(
            [self.scan(s, s + (1 << 20))[0] for s in range(0, self.slots, 1 << 20)]
            or [np.empty(0, dtype=np.int64)]
        )
