"""Reading episode bytes in few requests, and ahead of time.

An episode file is a preamble, a JSON header and 64-byte aligned blobs, one per key
(:mod:`knonik_torchrl.format.episode`). A reader that wants a subset of the keys reads
the header (cached per episode by :class:`~knonik_torchrl.format.Dataset`), then only
those blobs: :func:`coalesce` merges blobs lying close together into one range, so the
usual "all cameras and low-dim keys" subset costs one request after the header, and a
key subset that is most of the file is read with the header in one request
(:func:`plan_read`). On an object store every request is a round trip (tens of
milliseconds), so the request count is what these functions keep low.

:class:`Prefetcher` fetches the compressed bytes of the episodes a sampler will decode
next, in I/O threads, while earlier episodes decode: remote latency is hidden the way
the decoded cache already hides decode time. It holds at most ``max_bytes`` of fetched
(and in-flight) bytes, least recently hinted first out; each entry is handed over once,
to the read that decodes it.

Lock convention: :class:`Prefetcher` guards its entries with one lock; public methods
take it, no I/O runs under it (fetches run in its threads, :meth:`Prefetcher.take`
waits for one outside it).
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor

__all__ = ["Prefetcher", "coalesce", "plan_read"]

#: ``{key: blob}``: bytes, or views into one fetched range.
Blobs = dict[str, bytes | memoryview]


def coalesce(spans: Iterable[tuple[int, int]], gap: int) -> list[tuple[int, int]]:
    """Merge ``[start, end)`` byte spans that overlap or lie at most ``gap`` bytes apart.

    Examples:
        >>> coalesce([(128, 256), (0, 64), (300, 400), (5000, 6000)], gap=50)
        [(0, 64), (128, 400), (5000, 6000)]
        >>> coalesce([(0, 10), (20, 30)], gap=0)
        [(0, 10), (20, 30)]
    """
    merged: list[tuple[int, int]] = []
    for start, end in sorted(spans):
        if merged and start - merged[-1][1] <= gap:
            merged[-1] = (merged[-1][0], max(end, merged[-1][1]))
        else:
            merged.append((start, end))
    return merged


def plan_read(wanted: int, file_size: int, *, header_known: bool, whole_fraction: float) -> str:
    """How to read ``wanted`` blob bytes of a ``file_size``-byte episode file.

    ``"whole"``: one request for the whole file (the header is not known yet and the
    blobs are at least ``whole_fraction`` of the file, so a separate header request
    would cost a round trip to save little); ``"ranges"``: the header (unless known),
    then the coalesced blob ranges.

    Examples:
        >>> plan_read(900, 1000, header_known=False, whole_fraction=0.5)
        'whole'
        >>> plan_read(900, 1000, header_known=True, whole_fraction=0.5)
        'ranges'
        >>> plan_read(100, 1000, header_known=False, whole_fraction=0.5)
        'ranges'
    """
    if not header_known and wanted >= whole_fraction * file_size:
        return "whole"
    return "ranges"


class Prefetcher:
    """Compressed episode bytes fetched ahead, in threads, within a byte budget.

    Args:
        fetch: ``fetch(episode, keys) -> {key: blob bytes}`` (run in the I/O threads).
        size: ``size(episode, keys) -> bytes`` the fetch will hold (from the manifest).

    Keyword Args:
        max_bytes: most bytes held, fetched and in flight together.
        workers: I/O threads (each fetch waits on the network, not the CPU).

    Examples:
        >>> p = Prefetcher(lambda e, keys: {k: bytes(e) for k in keys},
        ...                lambda e, keys: e * len(keys), max_bytes=10, workers=1)
        >>> p.hint([4, 3, 5], ("a",))  # 4 + 3 bytes fit, 5 more would not
        >>> p.take(4, ("a",)), p.take(4, ("a",)), sorted(p.held())
        ({'a': b'\\x00\\x00\\x00\\x00'}, None, [3])
        >>> p.close()
    """

    def __init__(
        self,
        fetch: Callable[[int, tuple[str, ...]], Blobs],
        size: Callable[[int, tuple[str, ...]], int],
        *,
        max_bytes: int,
        workers: int = 8,
    ) -> None:
        self._fetch = fetch
        self._size = size
        self.max_bytes = int(max_bytes)
        self.workers = int(workers)
        self._lock = threading.Lock()
        # (episode, keys) -> (future, bytes held), least recently hinted first
        self._entries: OrderedDict[tuple[int, tuple[str, ...]], tuple[Future, int]] = OrderedDict()
        self._held = 0
        self._pool: ThreadPoolExecutor | None = None
        self._pid = os.getpid()
        self.fetched = 0  # fetches started
        self.hits = 0  # reads served from a fetch started ahead
        self.dropped = 0  # fetched entries evicted before any read took them

    def hint(self, episodes: Sequence[int], keys: Sequence[str]) -> None:
        """Fetch these episodes' ``keys`` next, most wanted first, as the budget allows.

        Entries already held are marked recently hinted; to make room, entries not in
        this hint are dropped, least recently hinted first (in-flight ones finish first).
        A fetch that does not fit holds back the ones after it, as the decoded cache does.
        """
        chosen = tuple(keys)
        wanted = [(int(e), chosen) for e in dict.fromkeys(episodes)]
        keep = set(wanted)
        with self._lock:
            self._forget_parent()
            for item in wanted:
                if item in self._entries:
                    self._entries.move_to_end(item)
                    continue
                need = int(self._size(*item))
                if not self._make_room(need, keep):
                    break
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="knonik-fetch")
                self._entries[item] = (self._pool.submit(self._fetch, *item), need)
                self._held += need
                self.fetched += 1

    def _forget_parent(self) -> None:
        """In a forked child, drop the parent's entries and pool (its threads are not here)."""
        if self._pid != os.getpid():
            self._entries.clear()
            self._held = 0
            self._pool = None
            self._pid = os.getpid()

    def _make_room(self, need: int, keep: set[tuple[int, tuple[str, ...]]]) -> bool:
        """Drop finished entries outside ``keep`` until ``need`` fits (the lock is held)."""
        if self._held + need <= self.max_bytes:
            return True
        for item, (future, size) in list(self._entries.items()):
            if item in keep or not future.done():
                continue
            del self._entries[item]
            self._held -= size
            self.dropped += 1
            if self._held + need <= self.max_bytes:
                return True
        return not self._entries and need > self.max_bytes  # one too large, alone: allowed

    def take(self, episode: int, keys: Sequence[str]) -> Blobs | None:
        """The fetched blobs of ``episode`` (waiting for a fetch in flight), handed over
        once; ``None`` if none was started or it failed (the caller reads them itself,
        and so meets the error)."""
        item = (int(episode), tuple(keys))
        with self._lock:
            self._forget_parent()
            entry = self._entries.pop(item, None)
            if entry is not None:
                self._held -= entry[1]
        if entry is None:
            return None
        try:
            blobs = entry[0].result()
        except Exception:
            return None
        with self._lock:
            self.hits += 1
        return blobs

    def held(self) -> list[int]:
        """Episodes fetched or in flight now."""
        with self._lock:
            return [episode for episode, _ in self._entries]

    def held_bytes(self) -> int:
        with self._lock:
            return self._held

    def close(self) -> None:
        """Drop every entry and stop the I/O threads (fetches running finish first)."""
        with self._lock:
            pool, self._pool = self._pool, None
            for future, _ in self._entries.values():
                future.cancel()
            self._entries.clear()
            self._held = 0
        if pool is not None:
            pool.shutdown(wait=True)
