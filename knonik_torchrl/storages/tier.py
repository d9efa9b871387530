"""The second tier of a capped ``ram`` cache: decoded episodes kept zstd-compressed in RAM.

With ``KnonikStorage(path, cache="ram", max_active_episodes=k, tier_limit="2GB")`` the
cache still holds at most ``k`` decoded episodes (the sampler's pool and its prefetch,
as before), and a :class:`CompressedTier` beside it holds up to ``tier_limit`` bytes of
decoded episodes recompressed with zstd level 1, in chunks of about 1 MiB of steps (21
frames of a 128x128 RGB camera). An episode that comes back to the pool is rebuilt from
the tier (every chunk decompressed into one array per key, in a decode thread) instead
of being decoded from its video again: the eviction that made a capped ``ram`` cache
decode-bound now costs a decompression.

Measured on 3 LIBERO-Object episodes (127-128 steps, two 128x128 cameras, lossless
preset, CPU time on a busy 2-core machine): a video decode of an episode takes 358 ms;
rebuilding it from the tier 13.5 ms (zstd-1 decompresses agentview at ~39k frames/s,
eye-in-hand at ~12k); compressing it once, when it is first decoded, ~45 ms. An episode
(12.6 MB decoded) takes ~4.8 MB in the tier (agentview 7.5x, eye-in-hand 1.6x in 21-frame
chunks; one frame at a time they compress only 1.2x and 1.6x).

Admission: the tier keeps the first episodes that fit and evicts none. The sampler
brings episodes into its pool in a new seeded permutation each pass, a cyclic pattern
for which least-recently-used keeps almost nothing: simulated over 20 passes, a tier of
C of N episodes serves C/N of the later visits when it keeps its first episodes, and
about (C/N)**2 / 2 with LRU (C = N/4: 25% against 3.9%; N/2: 50% against 16%).
An episode that does not fit is not compressed again.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import zstandard

from knonik_torchrl.errors import CodecError

__all__ = ["CompressedTier", "TierStats", "CHUNK_BYTES", "TIER_LEVEL"]

#: Target bytes of steps per compressed chunk (zstd finds redundancy across frames).
CHUNK_BYTES = 1 << 20
#: zstd level of the tier (1: the fastest to decompress at a useful ratio).
TIER_LEVEL = 1


@dataclass(frozen=True)
class _Packed:
    """One array, compressed in chunks of ``rows`` steps."""

    dtype: np.dtype
    shape: tuple[int, ...]
    chunks: tuple[bytes, ...]

    @property
    def nbytes(self) -> int:
        return sum(len(chunk) for chunk in self.chunks)


@dataclass(frozen=True)
class TierStats:
    """What a tier holds and served (:meth:`CompressedTier.stats`).

    Args:
        episodes: episodes held.
        nbytes: their compressed bytes.
        raw_nbytes: their decoded bytes.
        hits: episodes rebuilt from the tier.
        misses: lookups of episodes it did not hold.
        refused: episodes that did not fit (never compressed again).
    """

    episodes: int
    nbytes: int
    raw_nbytes: int
    hits: int
    misses: int
    refused: int


_LOCAL = threading.local()


def _compressor() -> zstandard.ZstdCompressor:
    ctx = getattr(_LOCAL, "cctx", None)
    if ctx is None:
        ctx = _LOCAL.cctx = zstandard.ZstdCompressor(level=TIER_LEVEL)
    return ctx


def _decompressor() -> zstandard.ZstdDecompressor:
    ctx = getattr(_LOCAL, "dctx", None)
    if ctx is None:
        ctx = _LOCAL.dctx = zstandard.ZstdDecompressor()
    return ctx


def _pack(array: np.ndarray, chunk_bytes: int) -> _Packed:
    array = np.ascontiguousarray(array)
    steps = array.shape[0] if array.ndim else 1
    row_bytes = array.nbytes // steps if steps else 0
    rows = max(1, chunk_bytes // max(1, row_bytes))
    count = -(-steps // rows) if array.size else 0
    flat = array.reshape(-1).view(np.uint8)
    step = rows * row_bytes
    cctx = _compressor()
    chunks = tuple(cctx.compress(flat[i * step : (i + 1) * step].data) for i in range(count))
    return _Packed(array.dtype, tuple(array.shape), chunks)


def _unpack(packed: _Packed, episode: int, key: str) -> np.ndarray:
    out = np.empty(packed.shape, packed.dtype)
    view = out.reshape(-1).view(np.uint8).data
    dctx = _decompressor()
    offset = 0
    for chunk in packed.chunks:
        with dctx.stream_reader(chunk) as reader:
            while offset < len(view):
                got = reader.readinto(view[offset:])
                if not got:
                    break
                offset += got
    if offset != len(view):
        raise CodecError(
            f"compressed tier: key {key!r} of episode {episode} decompressed to {offset} "
            f"bytes, expected {len(view)} (dtype {packed.dtype}, shape {packed.shape}); "
            "this is a bug: please report it with the dataset's `knonik info`."
        )
    return out


class CompressedTier:
    """Decoded episodes zstd-compressed in RAM, within a byte limit (module docstring).

    Args:
        limit: most compressed bytes held.

    Keyword Args:
        chunk_bytes: target bytes of steps per compressed chunk.

    Thread safety: every method may be called from any thread; one lock guards the
    entries and counters, and compression and decompression run outside it.

    Examples:
        >>> tier = CompressedTier(1 << 20)
        >>> tier.put(3, {"a": np.zeros((50, 8), np.float32)}), tier.get(4)
        (True, None)
        >>> back = tier.get(3)
        >>> back["a"].shape, back["a"].dtype, float(back["a"].sum()), 3 in tier
        ((50, 8), dtype('float32'), 0.0, True)
    """

    def __init__(self, limit: int, *, chunk_bytes: int = CHUNK_BYTES) -> None:
        if limit < 1 or chunk_bytes < 1:
            raise ValueError(
                f"CompressedTier: limit and chunk_bytes must be >= 1 byte, got {limit} and "
                f"{chunk_bytes}."
            )
        self.limit = int(limit)
        self.chunk_bytes = int(chunk_bytes)
        self._lock = threading.Lock()
        self._entries: dict[int, dict[str, _Packed]] = {}
        self._refused: set[int] = set()
        self._nbytes = 0
        self._raw = 0
        self._hits = 0
        self._misses = 0

    def put(self, episode: int, arrays: Mapping[str, np.ndarray]) -> bool:
        """Keep ``arrays`` of ``episode`` compressed if they fit; whether the tier holds it.

        An episode already held is kept as it is; one that did not fit before, or that
        finds the tier full, is not compressed.
        """
        with self._lock:
            if episode in self._entries:
                return True
            if episode in self._refused or self._nbytes >= self.limit:
                self._refused.add(episode)
                return False
        packed = {key: _pack(array, self.chunk_bytes) for key, array in arrays.items()}
        size = sum(p.nbytes for p in packed.values())
        with self._lock:
            if episode in self._entries:
                return True
            if self._nbytes + size > self.limit:
                self._refused.add(episode)
                return False
            self._entries[episode] = packed
            self._nbytes += size
            self._raw += sum(int(np.asarray(a).nbytes) for a in arrays.values())
            return True

    def get(self, episode: int) -> dict[str, np.ndarray] | None:
        """The arrays of ``episode`` decompressed (fresh, writable), or None if not held."""
        with self._lock:
            packed = self._entries.get(episode)
            if packed is None:
                self._misses += 1
                return None
            self._hits += 1
        return {key: _unpack(p, episode, key) for key, p in packed.items()}

    def discard(self, episode: int) -> None:
        """Forget ``episode`` (its memory goes; it may be admitted again)."""
        with self._lock:
            packed = self._entries.pop(episode, None)
            self._refused.discard(episode)
            if packed is not None:
                self._nbytes -= sum(p.nbytes for p in packed.values())
                self._raw -= sum(
                    int(np.prod(p.shape, dtype=np.int64)) * p.dtype.itemsize
                    for p in packed.values()
                )

    def clear(self) -> None:
        """Forget every episode (the counters stay)."""
        with self._lock:
            self._entries.clear()
            self._refused.clear()
            self._nbytes = self._raw = 0

    @property
    def nbytes(self) -> int:
        """Compressed bytes held."""
        with self._lock:
            return self._nbytes

    def stats(self) -> TierStats:
        """Episodes and bytes held, and lookups served, at one instant."""
        with self._lock:
            return TierStats(
                len(self._entries), self._nbytes, self._raw, self._hits, self._misses,
                len(self._refused),
            )

    def __contains__(self, episode: object) -> bool:
        with self._lock:
            return episode in self._entries

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)
