"""Decoded-episode caches: in process memory (``"ram"``) or memory-mapped files (``"mmap"``).

Both hold at most ``capacity`` decoded episodes, and (given ``capacity_bytes`` and a
size function) at most that many decoded bytes, decodes in flight included; the least
recently used episode goes first. They decode in background threads on
:meth:`EpisodeCache.prefetch`; the video and zstd decoders release the GIL, so threads
decode in parallel with the training loop.

The mmap cache writes each decoded array once, as a ``.npy`` file named by the episode's
cache token (checksum + codec chain) under ``cache_dir``, and maps it read-only: the OS
page cache holds the pages, every process on the host shares them (DataLoader workers,
several runs), the files survive restarts, and pages are evictable, so memory pressure
costs speed instead of crashing. Files appear atomically (temporary file + rename), so
processes racing to decode one episode never see a partial file.
"""

from __future__ import annotations

import mmap
import os
import re
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

__all__ = ["EpisodeCache", "default_cache_dir", "CACHE_MODES"]

CACHE_MODES = ("ram", "mmap")

Decoder = Callable[[int, Sequence[str]], Mapping[str, np.ndarray]]
Tokenizer = Callable[[int], str]
Sizer = Callable[[int], int]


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
        capacity: most episodes resident at once, decodes in flight included (``None``:
            no cap).
        capacity_bytes: most decoded bytes resident at once, decodes in flight included
            (each at its full decoded size plus its ``workspace``); needs ``nbytes``.
            ``None``: no byte cap.
            One decode may run whenever its output fits, whatever its workspace (so
            memory stays within ``capacity_bytes`` plus one decoder workspace), and into
            an empty cache, so an episode larger than the budget is still served.
        nbytes: ``nbytes(episode) -> int``, the decoded size of an episode (known before
            decoding it, e.g. from its length and the schema).
        workspace: ``workspace(episode) -> int``, what a decode of ``episode`` holds
            besides its output while in flight (compressed blob, decoder frames); counted
            against ``capacity_bytes`` for each decode in flight.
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
        capacity_bytes: int | None = None,
        nbytes: Sizer | None = None,
        workspace: Sizer | None = None,
        cache_dir: str | None = None,
        num_workers: int | None = None,
        transform: Callable[[str, np.ndarray], np.ndarray] | None = None,
        suffix: str = "",
    ) -> None:
        if mode not in CACHE_MODES:
            raise ValueError(f"cache={mode!r} is not a cache mode; use one of {CACHE_MODES}.")
        if capacity is not None and capacity < 1:
            raise ValueError(f"max_active_episodes must be >= 1 or None, got {capacity}.")
        if capacity_bytes is not None and (capacity_bytes < 1 or nbytes is None):
            raise ValueError(
                f"capacity_bytes={capacity_bytes} needs to be >= 1 and an nbytes(episode) "
                f"function (got nbytes={nbytes!r})."
            )
        self._decode = decode
        self._token = token
        self.keys = list(keys)
        self.mode = mode
        self.capacity = capacity
        self.capacity_bytes = capacity_bytes
        self._nbytes = nbytes
        self._workspace = workspace
        self.cache_dir = cache_dir or default_cache_dir()
        self.num_workers = num_workers or min(8, os.cpu_count() or 1)
        self._transform = transform
        self._suffix = suffix
        self._entries: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._pending: dict[int, Future] = {}
        self._lock = threading.Lock()
        self._wanted: list[int] = []
        self._pool: ThreadPoolExecutor | None = None
        if self._capped:
            bound_malloc_retention()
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
        if self._capped:
            with self._lock:  # make room for the decodes this batch waits on
                missing = [e for e in episodes if e not in self._entries and e not in self._pending]
                if missing:  # hinted episodes go too, least wanted first, if need be
                    self._make_room(set(episodes), missing, hinted=self._wanted)
        self.prefetch(episodes, _force=True)
        return {e: self.get(e) for e in episodes}

    def prefetch(self, episodes: Iterable[int], *, _force: bool = False) -> None:
        """Decode ``episodes`` in the background (a hint; the caps are never exceeded).

        ``episodes`` is in priority order; only the first ``capacity`` are considered.
        Those resident are marked recently used; a decode starts only once episodes
        not asked for have been evicted to make room (a decode in flight counts as one
        episode of its full decoded size plus its workspace: the decoders write straight
        into its output), so memory stays within ``capacity`` decoded episodes and
        ``capacity_bytes`` (see :meth:`_make_room` for the exceptions).
        Decodes start in priority order: one that does not fit yet holds back the
        ones after it.
        """
        with self._lock:
            wanted: list[int] = []
            episodes = [int(e) for e in episodes]
            if not _force:
                self._wanted = episodes  # resumed as each background decode finishes
            # Never evict one hinted episode to decode another: everything considered
            # (the first ``capacity`` hinted, plus the standing hint) stays.
            considered = episodes if _force or self.capacity is None else episodes[: self.capacity]
            keep = set(considered) | set(self._wanted[: self.capacity or None])
            for episode in episodes:
                if self.capacity is not None and not _force and len(wanted) >= self.capacity:
                    break
                wanted.append(episode)
                if episode in self._entries:
                    self._entries.move_to_end(episode)
                    continue
                if episode in self._pending:
                    continue
                if self._capped and not self._make_room(keep, [episode]) and not _force:
                    break
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(
                        self.num_workers, thread_name_prefix="knonik-decode"
                    )
                self._pending[episode] = self._pool.submit(self._background, episode)

    @property
    def _capped(self) -> bool:
        return self.capacity is not None or self.capacity_bytes is not None

    def _size(self, episode: int) -> int:
        return 0 if self._nbytes is None else int(self._nbytes(episode))

    def _work(self, episode: int) -> int:
        return 0 if self._workspace is None else int(self._workspace(episode))

    def held_bytes(self) -> int:
        """Bytes held: resident episodes, plus decodes in flight (output + workspace)."""
        with self._lock:
            return self._held_bytes(set(self._entries), set(self._pending))

    def _held_bytes(self, resident: set[int], decoding: set[int]) -> int:
        # a finished decode is inserted just before it leaves ``_pending``: count it once
        return sum(self._size(e) for e in resident | decoding) + sum(
            self._work(e) for e in decoding - resident
        )

    def _fits(
        self, new: Sequence[int], *, in_flight: bool = True, workspace: bool = True
    ) -> bool:
        resident = set(self._entries)
        decoding = set(self._pending) if in_flight else set()
        starting = {e for e in new if e not in resident and e not in decoding}
        if self.capacity is not None:
            if len(resident | decoding) + len(starting) > self.capacity:
                return False
        if self.capacity_bytes is not None:
            held = (
                self._held_bytes(resident, decoding | starting)
                if workspace
                else sum(self._size(e) for e in resident | decoding | starting)
            )
            if held > self.capacity_bytes:
                return False
        return True

    def _make_room(
        self, keep: set[int], new: Sequence[int], *, hinted: Sequence[int] = ()
    ) -> bool:
        """Evict least recently used episodes not in ``keep`` until ``new`` decodes fit;
        whether they may start.

        Episodes in ``hinted`` (priority order) go last, the least wanted first.

        A decode in flight counts as one episode of its full decoded size against the
        caps: the decoders write frames straight into its output, so a decode peaks at
        the output plus its workspace (compressed blob, decoder frames). Two exceptions
        keep the loop going: with no other decode in flight, decodes whose outputs fit
        may start (so one runs whatever its decoder's workspace: memory stays within the
        caps plus one workspace), and any decode may start into an empty cache (an
        episode larger than the budget, alone). A batch's own episodes are decoded
        whatever the caps say (:meth:`get_many`).
        """
        spare = set(hinted)
        last = [e for e in reversed(hinted) if e not in keep]
        while not self._fits(new):
            victim = next((e for e in self._entries if e not in keep and e not in spare), None)
            if victim is None:
                victim = next((e for e in last if e in self._entries), None)
            if victim is None:
                if self._pending:
                    return False
                return not self._entries or self._fits(new, workspace=False)
            del self._entries[victim]
        return True

    def _background(self, episode: int) -> dict[str, np.ndarray]:
        try:
            arrays = self._load(episode)
            trim_malloc()
            with self._lock:
                self._insert(episode, arrays)
        finally:
            with self._lock:
                self._pending.pop(episode, None)
                wanted = self._wanted
        if wanted:  # carry on with the hint (not after a failure: get() reports those)
            self.prefetch(wanted)
        return arrays

    def _insert(self, episode: int, arrays: dict[str, np.ndarray]) -> None:
        self._entries[episode] = arrays
        self._entries.move_to_end(episode)
        if not self._capped:
            return
        wanted = set(self._wanted[: self.capacity or None])
        # Decodes in flight were counted before they started; only the resident count here.
        while len(self._entries) > 1 and not self._fits((), in_flight=False):  # LRU, spare hints
            victim = next((e for e in self._entries if e not in wanted and e != episode), None)
            if victim is None:
                if self.capacity is None or len(self._entries) <= self.capacity:
                    break  # over the byte cap on hinted episodes only: they go first later
                victim = next(iter(self._entries))
            del self._entries[victim]

    # ------------------------------------------------------------- decoding
    def _load(self, episode: int) -> dict[str, np.ndarray]:
        self.loads += 1
        if self.mode == "ram":
            self.decodes += 1
            return self._decoded(episode, self.keys)
        directory = os.path.join(self.cache_dir, _safe(self._token(episode)))
        paths = {
            key: os.path.join(directory, f"{_safe(key)}{self._suffix}.npy") for key in self.keys
        }
        missing = [key for key, path in paths.items() if not os.path.exists(path)]
        if missing:
            self.decodes += 1
            os.makedirs(directory, exist_ok=True)
            for key, array in self._decoded(episode, missing).items():
                _write_npy_atomic(paths[key], array)
        return {key: _map_npy(path) for key, path in paths.items()}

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
        """Block until every background decode (including those queued meanwhile) finished."""
        while True:
            with self._lock:
                futures = list(self._pending.values())
            if not futures:
                return
            for future in futures:
                try:
                    future.result()
                except Exception:
                    pass

    def clear(self) -> None:
        """Drop every resident episode (mmap files stay on disk).

        The standing prefetch hint is dropped first and queued decodes are cancelled,
        so only the decodes already running finish (and are dropped too).
        """
        with self._lock:
            self._wanted = []
            for episode, future in list(self._pending.items()):
                if future.cancel():
                    del self._pending[episode]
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


def _libc() -> Any:
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt, libc.malloc_trim  # noqa: B018 - glibc only
        return libc
    except (OSError, AttributeError):
        return None


_LIBC = _libc()
_MALLOC_BOUNDED = False


def bound_malloc_retention() -> bool:
    """Make glibc return large freed blocks to the OS at once (``M_MMAP_THRESHOLD`` = 1 MiB).

    glibc raises its mmap threshold each time a large block is freed, after which decoded
    episodes come from the heap and evicted ones stay in the process's RSS (measured
    here: 300 MiB instead of 130 MiB with 8 LIBERO episodes resident). Called by caches
    with a ``capacity``; costs a page fault per 4 KiB of each new large allocation (the
    batches). Returns whether the setting was applied (False off glibc).
    """
    global _MALLOC_BOUNDED
    if not _MALLOC_BOUNDED and _LIBC is not None:
        _MALLOC_BOUNDED = bool(_LIBC.mallopt(-3, 1 << 20))  # M_MMAP_THRESHOLD
    return _MALLOC_BOUNDED


def trim_malloc() -> None:
    """Give freed decoder buffers (in every thread's malloc arena) back to the OS."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


def _map_npy(path: str) -> np.ndarray:
    """Map a ``.npy`` file read-only with its page tables populated up front.

    ``MAP_POPULATE`` takes the page faults here (in the decode thread that prefetches)
    instead of in the batch copy; the pages are the page cache's, shared by every process.
    """
    flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read_header = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, fortran, dtype = read_header(f)
        offset = f.tell()
        if fortran or dtype.hasobject:
            return np.load(path, mmap_mode="r")
        size = os.fstat(f.fileno()).st_size
        if size == offset:  # empty array: nothing to map
            return np.zeros(shape, dtype)
        buffer = mmap.mmap(f.fileno(), size, flags=flags, prot=mmap.PROT_READ)
    count = int(np.prod(shape))
    return np.frombuffer(buffer, dtype=dtype, count=count, offset=offset).reshape(shape)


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
