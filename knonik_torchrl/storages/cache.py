"""Decoded-episode caches: in process memory (``"ram"``) or memory-mapped files (``"mmap"``).

Both hold at most ``capacity`` decoded episodes (least recently used goes first) and
decode in background threads on :meth:`EpisodeCache.prefetch`; the video and zstd
decoders release the GIL, so threads decode in parallel with the training loop.

The mmap cache writes each decoded array once, as a ``.npy`` file named by the episode's
cache token (checksum + codec chain) under ``cache_dir``, and maps it read-only: the OS
page cache holds the pages, every process on the host shares them (DataLoader workers,
several runs), the files survive restarts, and pages are evictable, so memory pressure
costs speed instead of crashing. Files appear atomically (temporary file + rename), so
processes racing to decode one episode never see a partial file.
"""

from __future__ import annotations

import os
import re
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

__all__ = ["EpisodeCache", "default_cache_dir", "CACHE_MODES"]

CACHE_MODES = ("ram", "mmap")

Decoder = Callable[[int, Sequence[str]], Mapping[str, np.ndarray]]
Tokenizer = Callable[[int], str]


def default_cache_dir() -> str:
    """``$KNONIK_CACHE_DIR``, else ``$XDG_CACHE_HOME/knonik/decoded`` (``~/.cache``)."""
    explicit = os.environ.get("KNONIK_CACHE_DIR")
    if explicit:
        return explicit
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "knonik", "decoded")


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


class EpisodeCache:
    """An LRU cache of decoded episodes with background decoding.

    Args:
        decode: ``decode(episode, keys) -> {key: array}`` (called from worker threads).
        token: ``token(episode) -> str``, the identity of the decoded content; names the
            mmap files.
        keys: the keys to decode.

    Keyword Args:
        mode: ``"ram"`` or ``"mmap"``.
        capacity: most episodes resident at once (``None``: no cap).
        cache_dir: where the mmap cache lives (default :func:`default_cache_dir`).
        num_workers: decode threads (default: the CPU count, at most 8).
        transform: applied to each decoded array before caching (e.g. cast to float32);
            its identity must be part of ``suffix``.
        suffix: appended to mmap file names (dtype choices and such).
    """

    def __init__(
        self,
        decode: Decoder,
        token: Tokenizer,
        keys: Sequence[str],
        *,
        mode: str = "mmap",
        capacity: int | None = None,
        cache_dir: str | None = None,
        num_workers: int | None = None,
        transform: Callable[[str, np.ndarray], np.ndarray] | None = None,
        suffix: str = "",
    ) -> None:
        if mode not in CACHE_MODES:
            raise ValueError(f"cache={mode!r} is not a cache mode; use one of {CACHE_MODES}.")
        if capacity is not None and capacity < 1:
            raise ValueError(f"max_active_episodes must be >= 1 or None, got {capacity}.")
        self._decode = decode
        self._token = token
        self.keys = list(keys)
        self.mode = mode
        self.capacity = capacity
        self.cache_dir = cache_dir or default_cache_dir()
        self.num_workers = num_workers or min(8, os.cpu_count() or 1)
        self._transform = transform
        self._suffix = suffix
        self._entries: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._pending: dict[int, Future] = {}
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None
        self.decodes = 0  # episodes decoded by this cache (not found on disk)
        self.loads = 0  # episodes brought into the cache (decoded or mapped)

    # ----------------------------------------------------------------- reading
    def get(self, episode: int) -> dict[str, np.ndarray]:
        """The decoded arrays of ``episode`` (blocks until decoded)."""
        with self._lock:
            entry = self._entries.get(episode)
            if entry is not None:
                self._entries.move_to_end(episode)
                return entry
            future = self._pending.get(episode)
        if future is not None:
            return future.result()
        arrays = self._load(episode)
        with self._lock:
            self._insert(episode, arrays)
        return arrays

    def get_many(self, episodes: Iterable[int]) -> dict[int, dict[str, np.ndarray]]:
        """Decoded arrays of several episodes, decoding the missing ones in parallel."""
        episodes = list(dict.fromkeys(int(e) for e in episodes))
        self.prefetch(episodes, _force=True)
        return {e: self.get(e) for e in episodes}

    def prefetch(self, episodes: Iterable[int], *, _force: bool = False) -> None:
        """Decode ``episodes`` in the background (a hint; the cap is never exceeded).

        ``episodes`` is in priority order. Those already resident are marked recently
        used so they stay; only the first ``capacity`` of them are considered, so the
        decodes started here evict only episodes that were not asked for.
        """
        with self._lock:
            slots = 0
            for episode in episodes:
                episode = int(episode)
                slots += 1
                if self.capacity is not None and not _force and slots > self.capacity:
                    break
                if episode in self._entries:
                    self._entries.move_to_end(episode)
                    continue
                if episode in self._pending:
                    continue
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(
                        self.num_workers, thread_name_prefix="knonik-decode"
                    )
                self._pending[episode] = self._pool.submit(self._background, episode)

    def _background(self, episode: int) -> dict[str, np.ndarray]:
        try:
            arrays = self._load(episode)
            with self._lock:
                self._insert(episode, arrays)
            return arrays
        finally:
            with self._lock:
                self._pending.pop(episode, None)

    def _insert(self, episode: int, arrays: dict[str, np.ndarray]) -> None:
        self._entries[episode] = arrays
        self._entries.move_to_end(episode)
        if self.capacity is not None:
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)

    # ------------------------------------------------------------- decoding
    def _load(self, episode: int) -> dict[str, np.ndarray]:
        self.loads += 1
        if self.mode == "ram":
            self.decodes += 1
            return self._decoded(episode, self.keys)
        directory = os.path.join(self.cache_dir, _safe(self._token(episode)))
        paths = {key: os.path.join(directory, f"{_safe(key)}{self._suffix}.npy") for key in self.keys}
        missing = [key for key, path in paths.items() if not os.path.exists(path)]
        if missing:
            self.decodes += 1
            os.makedirs(directory, exist_ok=True)
            for key, array in self._decoded(episode, missing).items():
                _write_npy_atomic(paths[key], array)
        return {key: np.load(path, mmap_mode="r") for key, path in paths.items()}

    def _decoded(self, episode: int, keys: Sequence[str]) -> dict[str, np.ndarray]:
        arrays = self._decode(episode, keys)
        out = {}
        for key in keys:
            array = arrays[key]
            if self._transform is not None:
                array = self._transform(key, array)
            out[key] = np.ascontiguousarray(array)
        return out

    # ---------------------------------------------------------------- admin
    def resident(self) -> list[int]:
        """Episodes in the cache now, least recently used first."""
        with self._lock:
            return list(self._entries)

    def pending(self) -> list[int]:
        with self._lock:
            return list(self._pending)

    def wait(self) -> None:
        """Block until every background decode has finished."""
        with self._lock:
            futures = list(self._pending.values())
        for future in futures:
            future.result()

    def clear(self) -> None:
        """Drop every resident episode (mmap files stay on disk)."""
        self.wait()
        with self._lock:
            self._entries.clear()

    def close(self) -> None:
        self.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __len__(self) -> int:
        return len(self._entries)


def _write_npy_atomic(path: str, array: np.ndarray) -> None:
    directory = os.path.dirname(path)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npy", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            np.lib.format.write_array(f, array, allow_pickle=False)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
