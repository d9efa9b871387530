"""The decoded-episode cache: a threaded shell over a backend and a residency budget.

:class:`EpisodeCache` holds decoded episodes in least-recently-used order and decodes in
background threads on :meth:`EpisodeCache.prefetch`; the video and zstd decoders
release the GIL, so threads decode in parallel with the training loop. Where the arrays
live is the backend's business (:class:`~knonik_torchrl.storages.backends.RamBackend`,
process memory; :class:`~knonik_torchrl.storages.backends.MmapBackend`, checked entry
files mapped read-only and shared by every process on the host: see
:mod:`knonik_torchrl.storages.backends`); which episodes may stay, and which decodes may
start, is the budget's (:class:`~knonik_torchrl.storages.budget.ResidencyBudget`). The
cache only carries out the budget's decisions, under its lock.
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from knonik_torchrl.storages.backends import (
    CACHE_MODES,
    Backend,
    CacheWarning,
    Decoder,
    Expectation,
    Loaded,
    Tokenizer,
    default_cache_dir,
    make_backend,
)
from knonik_torchrl.storages.budget import Plan, ResidencyBudget, Sizer
from knonik_torchrl.storages.entries import CACHE_FORMAT_VERSION, entry_file, entry_name
from knonik_torchrl.storages.memory import trim_malloc
from knonik_torchrl.storages.tier import CompressedTier

__all__ = [
    "EpisodeCache",
    "CacheSnapshot",
    "CacheWarning",
    "default_cache_dir",
    "entry_name",
    "entry_file",
    "CACHE_MODES",
    "CACHE_FORMAT_VERSION",
]

@dataclass(frozen=True)
class CacheSnapshot:
    """What a cache held at one instant (:meth:`EpisodeCache.snapshot`).

    Args:
        resident: episodes resident, least recently used first.
        in_flight: episodes decoding in the background (a decode that just landed can
            be in both for an instant).
        resident_nbytes: bytes of the resident episodes' arrays.
    """

    resident: tuple[int, ...]
    in_flight: tuple[int, ...]
    resident_nbytes: int


class EpisodeCache:
    """An LRU cache of decoded episodes with background decoding.

    Args:
        decode: ``decode(episode, keys) -> {key: array}`` (called from worker threads).
        token: ``token(episode) -> str``, the identity of the decoded content; names the
            mmap files' directory and is recorded in each entry.
        keys: the keys to decode.

    Keyword Args:
        mode: ``"ram"`` or ``"mmap"``: the backend
            (:func:`~knonik_torchrl.storages.backends.make_backend`).
        budget: the :class:`~knonik_torchrl.storages.budget.ResidencyBudget` (caps,
            sizes and the admission and eviction rules); or give its parts:
        capacity, capacity_bytes, nbytes, workspace: build the budget
            ``ResidencyBudget(capacity, capacity_bytes, nbytes, workspace)``: most
            episodes and most decoded bytes resident at once, decodes in flight included
            (each at its full decoded size plus its workspace), and the size functions.
        cache_dir: where the mmap cache lives (default :func:`default_cache_dir`).
        num_workers: decode threads (default: the CPU count, at most 8).
        transform: applied to each decoded array before caching (e.g. cast to float32);
            its identity must be part of ``suffix``.
        suffix: appended to mmap file names (dtype choices and such): ``""`` or dot-led
            ``[A-Za-z0-9_-]`` parts (``".float32"``), or a mapping key -> suffix;
            recorded in each entry.
        expect: ``expect(episode, key) -> (dtype, shape)``, what a cached array must be
            (after ``transform``); an mmap entry of another dtype or shape is dropped and
            re-decoded. ``None``: the entry's own header is trusted for both.
        cache_limit: ``"mmap"``: most bytes of entry files under ``cache_dir``, shared by
            every process using it (least recently used episodes are evicted:
            :mod:`~knonik_torchrl.storages.disk_budget`); an int or ``"20GB"``.
        tier_limit: ``"ram"``: most bytes of the compressed second tier
            (:class:`~knonik_torchrl.storages.tier.CompressedTier`), from which an evicted
            episode is rebuilt instead of decoded; an int or ``"2GB"``. Neither limit
            changes the budget: the cache still holds at most ``capacity`` decoded
            episodes.

    The cache sets no process-wide malloc option; with a cap, call
    :func:`~knonik_torchrl.storages.memory.release_freed_memory_to_os` once (a
    :class:`~knonik_torchrl.storages.KnonikStorage` does) so that evicted episodes leave
    the RSS.

    Counters (read them, never write; updated under the lock as each load completes):
    ``decodes`` episodes decoded (not found whole on disk), ``loads`` episodes brought
    into the cache (decoded or mapped), ``rejected`` mmap entries that failed
    verification and were dropped, ``fallbacks`` episodes served from process memory
    because their entries could not be written.

    Errors: an exception raised by a background decode reaches the caller, as is: the
    caller of :meth:`get` / :meth:`get_many` waiting for that episode, else the next
    :meth:`wait`. A failed episode is not cached, and a later read decodes it again.

    Lock convention: one lock, ``_lock``, guards the resident episodes, the decodes in
    flight, the standing prefetch hint, the errors not yet reported and the counters.
    Every public method takes it itself and is safe to call from any thread (the
    properties read the budget, which is immutable, without it). Every ``_private``
    method expects the caller to hold it, except the three that block or decode, which
    must be called without it and take it for their updates: ``_load`` and
    ``_background`` (decode threads) and ``_join`` (waits for them).
    Decoding and file I/O never run under the lock; the budget's pure methods do.
    """

    def __init__(
        self,
        decode: Decoder,
        token: Tokenizer,
        keys: Sequence[str],
        *,
        mode: str = "mmap",
        budget: ResidencyBudget | None = None,
        capacity: int | None = None,
        capacity_bytes: int | None = None,
        nbytes: Sizer | None = None,
        workspace: Sizer | None = None,
        cache_dir: str | None = None,
        num_workers: int | None = None,
        transform: Callable[[str, np.ndarray], np.ndarray] | None = None,
        suffix: str | Mapping[str, str] = "",
        expect: Expectation | None = None,
        cache_limit: int | str | None = None,
        tier_limit: int | str | None = None,
    ) -> None:
        parts = {"capacity": capacity, "capacity_bytes": capacity_bytes, "nbytes": nbytes,
                 "workspace": workspace}
        if budget is None:
            budget = ResidencyBudget(capacity, capacity_bytes, nbytes, workspace)
        elif any(value is not None for value in parts.values()):
            given = sorted(name for name, value in parts.items() if value is not None)
            raise ValueError(
                f"EpisodeCache: pass either budget= or {given}, not both: the budget "
                "already holds the caps and the size functions."
            )
        self.backend: Backend = make_backend(
            mode, decode, token, keys, cache_dir=cache_dir, transform=transform,
            suffix=suffix, expect=expect, cache_limit=cache_limit, tier_limit=tier_limit,
        )
        self.keys = list(keys)
        self.mode = mode
        self.num_workers = num_workers or min(8, os.cpu_count() or 1)
        self._budget = budget
        self._lock = threading.Lock()
        self._entries: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._pending: dict[int, Future] = {}
        self._wanted: list[int] = []  # the standing prefetch hint, most wanted first
        self._errors: dict[int, Exception] = {}  # background failures not yet reported
        self._pool: ThreadPoolExecutor | None = None
        self.decodes = 0  # episodes decoded by this cache (not found on disk)
        self.loads = 0  # episodes brought into the cache (decoded or mapped)
        self.rejected = 0  # mmap entries dropped: they failed verification
        self.fallbacks = 0  # episodes served from memory: their entries could not be written

    # ------------------------------------------------------------------ budget
    @property
    def budget(self) -> ResidencyBudget:
        """The residency budget; setting it (say, once the mean episode length moved)
        applies from the next decision on."""
        return self._budget

    @budget.setter
    def budget(self, budget: ResidencyBudget) -> None:
        with self._lock:
            self._budget = budget

    @property
    def tier(self) -> CompressedTier | None:
        """The compressed second tier of a ``ram`` cache with a ``tier_limit`` (else None)."""
        return getattr(self.backend, "tier", None)

    @property
    def capacity(self) -> int | None:
        """Most episodes resident (the budget's count cap)."""
        return self._budget.capacity

    @property
    def capacity_bytes(self) -> int | None:
        """Most decoded bytes resident (the budget's byte cap)."""
        return self._budget.capacity_bytes

    # ----------------------------------------------------------------- reading
    def get(self, episode: int) -> dict[str, np.ndarray]:
        """The decoded arrays of ``episode`` (blocks until decoded).

        Raises:
            Exception: whatever the decode of ``episode`` raised (in the background or
                here).
        """
        with self._lock:
            entry = self._entries.get(episode)
            if entry is not None:
                self._entries.move_to_end(episode)
                return entry
            future = self._pending.get(episode)
            self._errors.pop(episode, None)  # this call decodes it again or reports it
        if future is not None:
            try:
                return future.result()
            except BaseException:
                with self._lock:
                    self._errors.pop(episode, None)  # reported here, not by wait()
                raise
        arrays = self._load(episode)
        with self._lock:
            self._insert(episode, arrays)
        return arrays

    def get_many(self, episodes: Iterable[int]) -> dict[int, dict[str, np.ndarray]]:
        """Decoded arrays of several episodes, decoding the missing ones in parallel.

        The budget makes room for them (:meth:`ResidencyBudget.plan_batch`), but they
        are decoded whatever the caps say: the caller reads them now.
        """
        episodes = list(dict.fromkeys(int(e) for e in episodes))
        with self._lock:
            plan = self._budget.plan_batch(
                self._entries.keys(), self._pending.keys(), episodes, self._wanted
            )
            self._apply(plan)
        return {e: self.get(e) for e in episodes}

    def prefetch(self, episodes: Iterable[int]) -> None:
        """Decode ``episodes`` in the background: a hint, in priority order, that stands
        until the next one (each finished decode resumes it).

        Only the first ``capacity`` are considered; those resident are marked recently
        used; a decode starts once the budget made room for it without evicting another
        hinted episode (:meth:`ResidencyBudget.plan_hint`), so memory stays within the
        caps. Decodes start in priority order: one that does not fit yet holds back the
        ones after it.
        """
        with self._lock:
            self._wanted = [int(e) for e in episodes]
            self._resume_hint()

    # --------------------------------------------------- private, lock held
    def _resume_hint(self) -> None:
        plan = self._budget.plan_hint(self._entries.keys(), self._pending.keys(), self._wanted)
        self._apply(plan)

    def _apply(self, plan: Plan) -> None:
        """Carry out a budget's plan: evict, mark recently used, start decodes."""
        self._evict(plan.victims)
        for episode in plan.touch:
            self._entries.move_to_end(episode)
        for episode in plan.start:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(
                    self.num_workers, thread_name_prefix="knonik-decode"
                )
            self._pending[episode] = self._pool.submit(self._background, episode)

    def _evict(self, victims: Iterable[int]) -> None:
        """The one way episodes leave the cache, bar :meth:`clear`."""
        for victim in victims:
            del self._entries[victim]

    def _insert(self, episode: int, arrays: dict[str, np.ndarray]) -> None:
        self._entries[episode] = arrays
        self._entries.move_to_end(episode)
        self._evict(self._budget.settle(self._entries.keys(), episode, self._wanted))

    def _count(self, loaded: Loaded) -> None:
        self.loads += 1
        self.decodes += loaded.decoded
        self.rejected += loaded.rejected
        self.fallbacks += loaded.fallback

    # ------------------------------------------------ private, lock not held
    def _load(self, episode: int) -> dict[str, np.ndarray]:
        loaded = self.backend.load(episode)
        with self._lock:
            self._count(loaded)
        return loaded.arrays

    def _background(self, episode: int) -> dict[str, np.ndarray]:
        try:
            arrays = self._load(episode)
            trim_malloc()
        except BaseException as exc:
            with self._lock:
                self._pending.pop(episode, None)
                if isinstance(exc, Exception):
                    self._errors[episode] = exc
            raise  # not carrying on with the hint: it would decode this episode again
        with self._lock:
            self._insert(episode, arrays)
            self._pending.pop(episode, None)
            self._resume_hint()
        return arrays

    def _join(self) -> None:
        """Block until no decode is in flight (those queued meanwhile included)."""
        while True:
            with self._lock:
                futures = list(self._pending.values())
            if not futures:
                return
            concurrent.futures.wait(futures)

    # ---------------------------------------------------------------- admin
    def resident(self) -> list[int]:
        """Episodes in the cache now, least recently used first."""
        with self._lock:
            return list(self._entries)

    def pending(self) -> list[int]:
        """Episodes decoding in the background now."""
        with self._lock:
            return list(self._pending)

    def snapshot(self) -> CacheSnapshot:
        """Resident episodes, decodes in flight and resident bytes, at one instant."""
        with self._lock:
            return CacheSnapshot(
                tuple(self._entries),
                tuple(self._pending),
                sum(a.nbytes for arrays in self._entries.values() for a in arrays.values()),
            )

    def held_bytes(self) -> int:
        """Bytes held: resident episodes, plus decodes in flight (output + workspace)."""
        with self._lock:
            return self._budget.held(self._entries, self._pending)

    def wait(self) -> None:
        """Block until every background decode (including those queued meanwhile) finished.

        Raises:
            Exception: the first error a background decode raised that no :meth:`get`
                reported yet (the others are dropped with it: those episodes are not
                cached, and reading one decodes it again).
        """
        self._join()
        with self._lock:
            errors = list(self._errors.values())
            self._errors.clear()
        if errors:
            raise errors[0]

    def clear(self) -> None:
        """Drop every resident episode (mmap files stay on disk, the compressed tier keeps
        its episodes).

        The standing prefetch hint is dropped first and queued decodes are cancelled,
        so only the decodes already running finish (and are dropped too); the errors of
        background decodes not yet reported are dropped with them.
        """
        with self._lock:
            self._wanted = []
            for episode, future in list(self._pending.items()):
                if future.cancel():
                    del self._pending[episode]
        self._join()
        with self._lock:
            self._entries.clear()
            self._errors.clear()

    def close(self) -> None:
        """:meth:`clear`, then stop the decode threads and empty the compressed tier."""
        self.clear()
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
        if self.tier is not None:
            self.tier.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)
