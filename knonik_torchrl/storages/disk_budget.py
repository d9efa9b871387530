"""A disk budget for the mmap cache directory, shared by every process that uses it.

``KnonikStorage(path, cache="mmap", cache_limit="20GB")`` keeps the decoded-episode
entries under its ``cache_dir`` within ``cache_limit`` bytes by evicting whole episodes
(an episode's directory, every key and variant in it), least recently used first, across
every process that shares the directory. The rule is :func:`choose_evictions`, a pure
function of a :func:`scan`; :class:`DiskBudget` carries it out under a lock file.

The protocol (POSIX, one host; every process of a shared cache directory follows it, with
or without a limit):

- ``cache_dir/.knonik-cache.lock`` is locked (``fcntl.flock``, exclusive) around every
  scan-and-evict and every reservation, so two processes (or threads) never evict for
  each other's room at once.
- Before it writes an episode's entries, a process reserves their size under the lock:
  it evicts least recently used episodes until the entries on disk plus every live
  reservation plus its own fit the limit, then creates the episode directory and a
  marker ``<episode>/.writing-<id>`` holding ``"<reserved bytes> <bytes already there>"``,
  which it keeps locked (``flock``) until its entries are in place. A directory with a
  live marker (one another process holds locked) is never evicted; a marker nobody holds
  is left from a crashed writer and is removed by the next scan.
- Access time is the episode directory's mtime: a process sets it each time it maps the
  episode's entries (:meth:`DiskBudget.touch`) and when it finishes writing them. So the
  least recently used episode is the one no process mapped for longest.
- An evicted directory is renamed to ``cache_dir/.evicting-<id>`` (readers then see all of
  it or none of it) and removed. A process that has the entries mapped keeps its
  mappings: POSIX frees an unlinked file's blocks when the last mapping goes. So the
  directory holds at most ``cache_limit`` (plus the reservations of writes that could not
  make room: an episode larger than the limit is still written, alone), and the disk
  holds besides it the evicted episodes that processes still map, each process at most
  its ``max_active_episodes`` (its resident episodes); without a cap a process keeps
  every episode it mapped (:class:`~knonik_torchrl.storages.backends.CacheWarning` says
  so).
- A reservation is each entry's size at most (:func:`~knonik_torchrl.storages.entries.
  entry_size`); after the write the directory is trimmed to the limit again by the
  files' sizes.

Sizes are the files' apparent sizes (``st_size``), which is what the limit bounds; a
scan lists the directory (one ``stat`` per file), once per episode written.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import stat
import uuid
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass

__all__ = [
    "LOCK_FILE",
    "DiskEntry",
    "DiskBudget",
    "choose_evictions",
    "scan",
]

LOCK_FILE = ".knonik-cache.lock"
_WRITING = ".writing-"
_EVICTING = ".evicting-"


@dataclass(frozen=True)
class DiskEntry:
    """One episode directory of the cache, as a :func:`scan` found it.

    Args:
        name: the directory's name (the episode's encoded cache token).
        nbytes: bytes of its files (temporary files of writes in progress included).
        accessed_ns: its last access (the directory's mtime, ns).
        reserved: bytes live writers reserved in it, beyond what was there before them.
        base: bytes it held when its oldest live reservation was made.
        writing: a live writer holds a marker in it (never evicted).
    """

    name: str
    nbytes: int
    accessed_ns: int
    reserved: int = 0
    base: int = 0
    writing: bool = False

    @property
    def held(self) -> int:
        """Bytes it counts for: its files, or what its writers reserved if more."""
        return max(self.nbytes, self.base + self.reserved) if self.writing else self.nbytes


def choose_evictions(
    entries: Sequence[DiskEntry], limit: int, need: int = 0, keep: Collection[str] = ()
) -> list[str]:
    """Episode directories to evict, least recently used first, until ``need`` more bytes
    fit ``limit`` (the one eviction rule).

    Directories being written and those in ``keep`` are never chosen; when the others
    run out the limit may stay exceeded (the victims so far are still evicted).

    Examples:
        >>> es = [DiskEntry("a", 40, 3), DiskEntry("b", 40, 1), DiskEntry("c", 40, 2),
        ...       DiskEntry("w", 10, 0, reserved=30, writing=True)]
        >>> choose_evictions(es, limit=120, need=40)
        ['b', 'c']
        >>> choose_evictions(es, limit=120, need=40, keep={"c"}), choose_evictions(es, 200)
        (['b', 'a'], [])
    """
    used = sum(entry.held for entry in entries)
    candidates = sorted(
        (e for e in entries if not e.writing and e.name not in keep),
        key=lambda e: (e.accessed_ns, e.name),
    )
    victims: list[str] = []
    for entry in candidates:
        if used + need <= limit:
            break
        victims.append(entry.name)
        used -= entry.held
    return victims


def _marker(path: str) -> tuple[bool, int, int]:
    """``(live, reserved, base)`` of a writing marker; a stale one is removed."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False, 0, 0
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            words = os.pread(fd, 64, 0).split()
            numbers = [int(w) for w in words[:2] if w.isdigit()]
            reserved, base = (numbers + [0, 0])[:2]
            return True, reserved, base
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)  # nobody holds it: its writer is gone
        return False, 0, 0
    finally:
        os.close(fd)


def _scan_episode(path: str, name: str) -> DiskEntry | None:
    try:
        st = os.stat(path)
        if not stat.S_ISDIR(st.st_mode):
            return None
        files = list(os.scandir(path))
    except FileNotFoundError:
        return None
    nbytes = reserved = 0
    base: int | None = None
    writing = stale = False
    for item in files:
        if item.name.startswith(_WRITING):
            live, amount, before = _marker(item.path)
            if live:
                writing = True
                reserved += amount
                base = before if base is None else min(base, before)
            stale = stale or not live
            continue
        with contextlib.suppress(FileNotFoundError):
            if item.is_file(follow_symlinks=False):
                nbytes += item.stat(follow_symlinks=False).st_size
    if stale:  # removing a stale marker is no access: keep the directory's times
        with contextlib.suppress(OSError):
            os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    return DiskEntry(name, nbytes, st.st_mtime_ns, reserved, base or 0, writing)


def scan(cache_dir: str) -> list[DiskEntry]:
    """The episode directories of ``cache_dir`` (dot-names are the budget's own: the lock
    file, markers, directories being removed; leftovers of those are removed here).

    Call it with the lock held (it removes stale markers and leftovers).
    """
    try:
        names = os.listdir(cache_dir)
    except FileNotFoundError:
        return []
    entries = []
    for name in sorted(names):
        path = os.path.join(cache_dir, name)
        if name.startswith(_EVICTING):
            shutil.rmtree(path, ignore_errors=True)  # a remover that did not finish
            continue
        if name.startswith("."):
            continue
        entry = _scan_episode(path, name)
        if entry is not None:
            entries.append(entry)
    return entries


class DiskBudget:
    """The shared LRU disk budget of one cache directory (see the module docstring).

    Args:
        cache_dir: the mmap cache directory.
        limit: most bytes its episode directories hold (``None``: no limit; writes are
            still marked, so that processes with a limit never evict them).

    Safe across threads and processes: each public method that changes the directory
    takes the lock file itself; ``_private`` ones expect it held.
    """

    def __init__(self, cache_dir: str, limit: int | None) -> None:
        self.cache_dir = cache_dir
        self.limit = limit
        self.evictions = 0  # episode directories this process evicted

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        os.makedirs(self.cache_dir, exist_ok=True)
        path = os.path.join(self.cache_dir, LOCK_FILE)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except PermissionError:
            fd = os.open(path, os.O_RDONLY)  # another user's lock file: flock still works
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock

    @contextlib.contextmanager
    def writing(self, name: str, nbytes: int) -> Iterator[str]:
        """Reserve ``nbytes`` to write episode directory ``name``; yields its path.

        Room is made first (least recently used episodes go, never ``name`` nor one being
        written); the directory exists and cannot be evicted until the block ends; then
        it counts as accessed now and the cache is trimmed to the limit again.

        Raises:
            OSError: the directory, the lock file or the marker cannot be created.
        """
        directory = os.path.join(self.cache_dir, name)
        marker = os.path.join(directory, f"{_WRITING}{os.getpid()}-{uuid.uuid4().hex}")
        with self._locked():
            if self.limit is not None:
                entries = scan(self.cache_dir)
                self._evict(choose_evictions(entries, self.limit, nbytes, keep={name}))
            mine = _scan_episode(directory, name)  # what is there already (its base)
            base = 0 if mine is None else mine.nbytes
            os.makedirs(directory, exist_ok=True)
            fd = os.open(marker, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666)
            try:
                os.write(fd, f"{int(nbytes)} {int(base)}".encode())
                fcntl.flock(fd, fcntl.LOCK_EX)
            except BaseException:
                os.close(fd)
                with contextlib.suppress(OSError):
                    os.remove(marker)
                raise
        try:
            yield directory
        finally:
            with contextlib.suppress(OSError):
                os.remove(marker)
            os.close(fd)
            self.touch(name)
            if self.limit is not None:
                with contextlib.suppress(OSError), self._locked():
                    entries = scan(self.cache_dir)
                    self._evict(choose_evictions(entries, self.limit, keep={name}))

    def trim(self) -> None:
        """Evict least recently used episodes down to the limit (none being written): a
        cache an earlier run filled beyond this limit is brought within it at once, not
        only when this process writes."""
        if self.limit is None:
            return
        with contextlib.suppress(OSError), self._locked():
            self._evict(choose_evictions(scan(self.cache_dir), self.limit, keep=set()))

    def touch(self, name: str) -> None:
        """Mark episode directory ``name`` accessed now (gone or unwritable: ignored)."""
        with contextlib.suppress(OSError):
            os.utime(os.path.join(self.cache_dir, name))

    def usage(self) -> int:
        """Bytes the episode directories hold now (reservations aside)."""
        with self._locked():
            return sum(entry.nbytes for entry in scan(self.cache_dir))

    def _evict(self, names: Sequence[str]) -> None:
        for name in names:
            path = os.path.join(self.cache_dir, name)
            gone = os.path.join(self.cache_dir, f"{_EVICTING}{uuid.uuid4().hex}")
            try:
                os.rename(path, gone)
            except OSError as exc:
                if exc.errno in (errno.ENOENT, errno.ENOTDIR):
                    continue
                raise
            shutil.rmtree(gone, ignore_errors=True)
            self.evictions += 1
