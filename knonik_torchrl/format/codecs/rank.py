"""Ranking exact candidate chains by a quick proxy, so only the best few run slowly.

A low-dim policy lists many exact chains: transforms (delta, delta of delta, zigzag),
a byte layout (bytes, shuffle by time or by column, most significant plane first) and
an entropy coder (zstd 19, LZMA). The coder at its slow setting is what costs: about
30 ms a chain on one LIBERO ``states`` array. :func:`shortlist` groups the chains by
everything up to their array->bytes codec, sizes each group once with zstd level 3
in place of its bytes->bytes codecs (a millisecond), and keeps the chains of the
groups within ``tolerance`` of the smallest (by default only the smallest group: its
zstd 19 and LZMA chains); the policy then encodes only those. On LIBERO-Object (5
episodes, 55 low-dim keys, the ``lossless`` preset's 17 candidates) the shortlist's
best is 0.05% larger in all than the exhaustive search's (0.01% with
``tolerance=0.01``, which encodes twice as many chains fully).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from knonik_torchrl.errors import CodecError
from knonik_torchrl.format.codecs.array import Zstd
from knonik_torchrl.format.codecs.base import CodecChain, encode_chain

__all__ = ["RANK_LEVEL", "RANK_TOLERANCE", "shortlist"]

#: zstd level that stands in for a chain's bytes->bytes codecs when ranking.
RANK_LEVEL = 3
#: groups whose proxy size is within this fraction of the smallest are encoded fully.
RANK_TOLERANCE = 0.0


def _prefix(chain: CodecChain) -> CodecChain:
    """``chain`` up to and including its array->bytes codec."""
    end = next((i for i, c in enumerate(chain) if c.kind == "array_to_bytes"), len(chain) - 1)
    return tuple(chain[: end + 1])


def shortlist(
    candidates: Sequence[CodecChain], array: np.ndarray, *, tolerance: float = RANK_TOLERANCE
) -> tuple[CodecChain, ...]:
    """The candidates worth encoding in full, in their given order.

    Chains sharing everything before their bytes->bytes codecs form a group; each group
    is sized once with ``Zstd(RANK_LEVEL)`` in their place (a group without them, e.g.
    ``(Bytes(),)``, at its real size). The chains of every group within ``tolerance``
    of the smallest are kept. Groups whose proxy cannot encode the array are dropped,
    unless none can: then every candidate is returned, so that the policy's own encode
    reports why each one fails.

    Examples:
        >>> from knonik_torchrl.format.codecs import Bytes, Delta, Shuffle, Zstd
        >>> from knonik_torchrl.format.codecs.array import Lzma
        >>> chains = [(Bytes(), Zstd(19)), (Delta(), Shuffle(), Zstd(19)),
        ...           (Delta(), Shuffle(), Lzma())]
        >>> smooth = np.cumsum(np.ones((200, 3)), axis=0)
        >>> [[c.name for c in chain] for chain in shortlist(chains, smooth)]
        [['delta', 'shuffle', 'zstd'], ['delta', 'shuffle', 'lzma']]
    """
    groups: dict[CodecChain, bool] = {}
    for chain in candidates:
        prefix = _prefix(tuple(chain))
        groups[prefix] = groups.get(prefix, False) or len(chain) > len(prefix)
    if len(groups) < 2:
        return tuple(candidates)
    sizes: dict[CodecChain, int] = {}
    for prefix, compressed in groups.items():
        proxy = (*prefix, Zstd(RANK_LEVEL)) if compressed else prefix
        try:
            sizes[prefix] = len(encode_chain(proxy, array))
        except CodecError:
            continue
    if not sizes:
        return tuple(candidates)
    bound = min(sizes.values()) * (1.0 + tolerance)
    return tuple(c for c in candidates if sizes.get(_prefix(tuple(c)), bound + 1) <= bound)
