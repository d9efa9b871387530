"""Where decoded episodes live: in process memory (:class:`RamBackend`) or in mapped files
(:class:`MmapBackend`).

A backend turns an episode id into its decoded arrays (``load``) and reports what it
took (:class:`Loaded`); it knows nothing of caps, eviction or threads beyond being safe
to call from several decode threads at once. :class:`~knonik_torchrl.storages.cache.EpisodeCache`
holds the loaded arrays and decides what stays (:mod:`knonik_torchrl.storages.budget`).

The mmap backend writes each decoded array once, as an entry file under
``cache_dir/<episode cache token>/<key><suffix>.knkc``, and maps it read-only: the OS
page cache holds the pages, every process on the host shares them (DataLoader workers,
several runs), the files survive restarts, and pages are evictable, so memory pressure
costs speed instead of crashing. Files appear atomically (temporary file + rename), so
processes racing to decode one episode never see a partial file.

Entries carry what they claim (:mod:`knonik_torchrl.storages.entries`). Each file starts
with a header recording the episode's cache token (its checksum + codec chain), the
exact key, the variant (``suffix``), the dtype, the shape, the byte length and a CRC-32
of the decoded bytes; the data follows, 64-byte aligned. The first time a process maps
an entry (a backend remembers the files it verified by device, inode, size and mtime)
it checks all of it: a flipped or zeroed byte, a truncated, empty or longer file,
another dtype or shape than the storage expects, another key's or episode's file, or a
header left over from other content is dropped and re-decoded with a
:class:`CacheWarning` naming the file and what failed; it is never served. The check is
a CRC-32 pass over the mapped pages. Measured on a 150-step LIBERO-like episode (2 x
128x128x3 uint8 cameras + low-dim, 14.8 MB decoded, lossless preset; 2 cores, busy):
the first map with the check takes 9.9 ms, a later re-map 0.7 ms, decoding 1.6-3.0 s:
the check costs 0.3-0.6% of a decode (BLAKE2b-128 would take 50 ms, 3%; a re-map of a
verified file skips it). The CRC guards against accidents (disk errors, torn writes,
stray edits, old files), not against someone who may write the cache directory: they
can rewrite a header too. A file changed in place while a process holds it mapped is
not re-checked (the mapping sees the change).

File names are injective: a name's bytes outside ``[A-Za-z0-9_-]`` are percent-encoded
(``obs/pos`` -> ``obs%2Fpos``, ``obs_pos`` stays), long names end in a digest of the
exact name (:func:`~knonik_torchrl.storages.entries.entry_name`). The ``.npy`` files of
earlier versions, which had neither, are never read; delete them to reclaim their space.

When an entry cannot be written (``ENOSPC``/``EDQUOT`` on a full cache disk, or any other
``OSError``), the episode is served from the arrays just decoded, in process memory, with
a :class:`CacheWarning`; no partial file is left and sampling carries on.

With ``cache_limit`` the entries under ``cache_dir`` stay within a disk budget shared by
every process using the directory, whole episodes evicted least recently used first
(:mod:`~knonik_torchrl.storages.disk_budget`); every mmap backend, limited or not, marks
the episode it is writing so that no process evicts it meanwhile. A ram backend may keep
decoded episodes compressed beside the cache (``tier_limit``,
:mod:`~knonik_torchrl.storages.tier`), so that an evicted episode is rebuilt, not decoded.

Sharing a cache directory between users: entry files are created ``0o666 & ~umask`` and
directories ``0o777 & ~umask`` (the umask is read once per process, at the first write),
so under umask 022 every user can read the entries but only their creator can add or
replace them. For a group to share one cache, make it a group-owned setgid directory and
have its users write with umask 002::

    sudo mkdir -p /srv/knonik-cache
    sudo chgrp ml /srv/knonik-cache && sudo chmod 2775 /srv/knonik-cache
    export KNONIK_CACHE_DIR=/srv/knonik-cache   # in each user's environment
    umask 002                                   # before starting Python

The setgid bit gives each new episode directory the group ``ml`` (and the setgid bit);
umask 002 makes entries and directories group-writable, so any member can replace an
entry that failed verification. Do not set the sticky bit (``chmod +t``): it forbids
replacing another user's entry, and those episodes are then served from memory.
"""

from __future__ import annotations

import os
import threading
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from knonik_torchrl.errors import InvalidArgumentError
from knonik_torchrl.storages.disk_budget import DiskBudget
from knonik_torchrl.storages.entries import (
    FULL_DISK_ERRNOS,
    BadEntry,
    Identity,
    check_suffix,
    drop_entry,
    entry_file,
    entry_name,
    entry_size,
    open_entry,
    write_entry,
)
from knonik_torchrl.storages.sizes import parse_size
from knonik_torchrl.storages.tier import CompressedTier

__all__ = [
    "CACHE_MODES",
    "Backend",
    "CacheWarning",
    "Loaded",
    "MmapBackend",
    "RamBackend",
    "cache_limits",
    "decode_arrays",
    "default_cache_dir",
    "make_backend",
]

CACHE_MODES = ("ram", "mmap")

Decoder = Callable[[int, Sequence[str]], Mapping[str, np.ndarray]]
Tokenizer = Callable[[int], str]
Transform = Callable[[str, np.ndarray], np.ndarray]
Expectation = Callable[[int, str], tuple[np.dtype, tuple[int, ...]]]


class CacheWarning(UserWarning):
    """A decoded-cache entry failed verification and was dropped, or could not be written."""


def default_cache_dir() -> str:
    """``$KNONIK_CACHE_DIR``, else ``$XDG_CACHE_HOME/knonik/decoded`` (``~/.cache``)."""
    explicit = os.environ.get("KNONIK_CACHE_DIR")
    if explicit:
        return explicit
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "knonik", "decoded")


@dataclass(frozen=True)
class Loaded:
    """One episode brought in by a backend, and what it took.

    Args:
        arrays: ``{key: array}`` of every key.
        decoded: the episode was decoded (not found whole on disk).
        rejected: mmap entries that failed verification and were dropped.
        fallback: entries could not be written: (some of) ``arrays`` are in memory.
    """

    arrays: dict[str, np.ndarray]
    decoded: bool = True
    rejected: int = 0
    fallback: bool = False


class Backend(Protocol):
    """What :class:`~knonik_torchrl.storages.cache.EpisodeCache` needs of a backend."""

    keys: list[str]

    def load(self, episode: int) -> Loaded:
        """The decoded arrays of ``episode`` (called from several threads at once)."""
        ...


def decode_arrays(
    decode: Decoder, episode: int, keys: Sequence[str], transform: Transform | None = None
) -> dict[str, np.ndarray]:
    """``keys`` of ``episode`` decoded, passed through ``transform`` and made C-contiguous.

    Examples:
        >>> out = decode_arrays(lambda e, keys: {k: np.arange(4.0)[::2] for k in keys}, 0, ["a"],
        ...                     lambda key, a: a.astype(np.float32))
        >>> out["a"], out["a"].flags.c_contiguous
        (array([0., 2.], dtype=float32), True)
    """
    arrays = decode(episode, keys)
    out = {}
    for key in keys:
        array = arrays[key]
        if transform is not None:
            array = transform(key, array)
        out[key] = np.ascontiguousarray(array)
    return out


class RamBackend:
    """Decodes into process memory; nothing is written anywhere.

    Args:
        decode: ``decode(episode, keys) -> {key: array}``.
        keys: the keys to decode.

    Keyword Args:
        transform: applied to each decoded array (e.g. cast to float32).
        tier: a :class:`~knonik_torchrl.storages.tier.CompressedTier` that keeps decoded
            episodes compressed: an episode it holds is rebuilt from it (``decoded`` is
            then False) instead of decoded, and each decoded episode is offered to it.
    """

    def __init__(
        self,
        decode: Decoder,
        keys: Sequence[str],
        *,
        transform: Transform | None = None,
        tier: CompressedTier | None = None,
    ) -> None:
        self._decode = decode
        self.keys = list(keys)
        self._transform = transform
        self.tier = tier

    def load(self, episode: int) -> Loaded:
        if self.tier is not None:
            arrays = self.tier.get(episode)
            if arrays is not None:
                return Loaded(arrays, decoded=False)
        arrays = decode_arrays(self._decode, episode, self.keys, self._transform)
        if self.tier is not None:
            self.tier.put(episode, arrays)
        return Loaded(arrays)


class MmapBackend:
    """Decodes once into checked entry files and maps them (see the module docstring).

    Args:
        decode: ``decode(episode, keys) -> {key: array}``.
        token: ``token(episode) -> str``, the identity of the decoded content; names the
            episode's directory and is recorded in each entry.
        keys: the keys to decode.

    Keyword Args:
        cache_dir: where the entries live (default :func:`default_cache_dir`).
        transform: applied to each decoded array before it is written; its identity
            must be part of ``suffix``.
        suffix: appended to file names (dtype choices and such): ``""`` or dot-led
            ``[A-Za-z0-9_-]`` parts (``".float32"``); recorded in each entry. A mapping
            gives each key its own (missing keys: ``""``), so keys a transform leaves
            alone share their entries with caches of other transforms.
        expect: ``expect(episode, key) -> (dtype, shape)``, what an entry must hold
            (after ``transform``); another dtype or shape is dropped and re-decoded.
            ``None``: the entry's own header is trusted for both.
        cache_limit: most bytes of entries under ``cache_dir``, shared with every process
            using it: least recently used episodes are evicted to make room
            (:mod:`~knonik_torchrl.storages.disk_budget`); ``None``: no limit.

    Thread safety: ``load`` may run in several threads at once; the memo of verified
    files has its own lock, held only to read or update it; the disk budget takes its
    lock file.
    """

    def __init__(
        self,
        decode: Decoder,
        token: Tokenizer,
        keys: Sequence[str],
        *,
        cache_dir: str | None = None,
        transform: Transform | None = None,
        suffix: str | Mapping[str, str] = "",
        expect: Expectation | None = None,
        cache_limit: int | None = None,
    ) -> None:
        self._decode = decode
        self._token = token
        self.keys = list(keys)
        self._transform = transform
        self.cache_dir = cache_dir or default_cache_dir()
        given = suffix if isinstance(suffix, Mapping) else dict.fromkeys(self.keys, suffix)
        self.suffixes = {key: check_suffix(given.get(key, "")) for key in self.keys}
        self._expect = expect
        self.disk = DiskBudget(self.cache_dir, cache_limit)
        self.disk.trim()  # an earlier run may have left more than this limit
        self._verified: dict[str, Identity] = {}  # path -> identity of the file checked
        self._verified_lock = threading.Lock()

    def load(self, episode: int) -> Loaded:
        token = self._token(episode)
        directory = os.path.join(self.cache_dir, entry_name(token))
        paths = {key: os.path.join(directory, entry_file(key, self.suffixes[key]))
                 for key in self.keys}  # fmt: skip
        arrays: dict[str, np.ndarray] = {}
        rejected = 0
        for key, path in paths.items():
            array, bad = self._map(episode, token, key, path, then="decoding the episode again")
            rejected += bad
            if array is not None:
                arrays[key] = array
        missing = {key: paths[key] for key in self.keys if key not in arrays}
        if not missing:
            self.disk.touch(os.path.basename(directory))  # the budget's access time
            return Loaded(arrays, decoded=False, rejected=rejected)
        stored, bad_after_write, fallback = self._store(episode, token, directory, missing)
        arrays.update(stored)
        return Loaded(
            {key: arrays[key] for key in self.keys},
            rejected=rejected + bad_after_write,
            fallback=fallback,
        )

    def _map(
        self, episode: int, token: str, key: str, path: str, *, then: str
    ) -> tuple[np.ndarray | None, bool]:
        """``(array, rejected)``: ``key``'s verified entry, mapped, or None if there is none
        or it failed verification (then dropped, with a :class:`CacheWarning`)."""
        expect = None if self._expect is None else self._expect(episode, key)
        with self._verified_lock:
            known = self._verified.get(path)
        try:
            array, ident = open_entry(
                path, token=token, key=key, variant=self.suffixes[key], expect=expect, known=known
            )
        except FileNotFoundError:
            return None, False
        except BadEntry as bad:
            with self._verified_lock:
                self._verified.pop(path, None)
            drop_entry(path, bad.ident)
            warnings.warn(
                f"{path}: decoded-cache entry of key {key!r} (episode {episode}, token "
                f"{token!r}) failed verification: {bad.reason}; dropped it, {then}.",
                CacheWarning,
                stacklevel=4,
            )
            return None, True
        with self._verified_lock:
            self._verified[path] = ident
        return array, False

    def _store(
        self, episode: int, token: str, directory: str, paths: Mapping[str, str]
    ) -> tuple[dict[str, np.ndarray], int, bool]:
        """Decode ``paths``' keys, write their entries and map them: ``(arrays, rejected,
        fallback)``.

        The entries' bytes are reserved in the disk budget first (:meth:`DiskBudget.writing`:
        least recently used episodes make room; this directory is not evicted while it is
        written). An entry that cannot be written (full disk, quota, permissions) is
        served from the decoded array in memory, with one :class:`CacheWarning` for the
        episode.
        """
        decoded = decode_arrays(self._decode, episode, list(paths), self._transform)
        out: dict[str, np.ndarray] = {}
        rejected = 0
        failure: tuple[str, OSError] | None = None
        need = sum(entry_size(token, key, self.suffixes[key], decoded[key]) for key in paths)
        try:
            with self.disk.writing(os.path.basename(directory), need):
                rejected, failure = self._write(episode, token, paths, decoded, out)
        except OSError as exc:  # no reservation: the directory, lock or marker failed
            failure = failure or (directory, exc)
        for key in paths:
            out.setdefault(key, decoded[key])
        if failure is not None:
            kept = sum(out[k].nbytes for k in paths if out[k] is decoded[k])
            self._warn_fallback(episode, kept, *failure)
        return out, rejected, failure is not None

    def _write(
        self,
        episode: int,
        token: str,
        paths: Mapping[str, str],
        decoded: Mapping[str, np.ndarray],
        out: dict[str, np.ndarray],
    ) -> tuple[int, tuple[str, OSError] | None]:
        """Write and map each entry into ``out`` until one fails: ``(rejected, failure)``."""
        rejected = 0
        for key, path in paths.items():
            try:
                ident = write_entry(path, token=token, key=key, variant=self.suffixes[key],
                                    array=decoded[key])
            except OSError as exc:
                return rejected, (path, exc)
            with self._verified_lock:  # our own bytes: their CRC was taken as written
                self._verified[path] = ident
            mapped, bad = self._map(
                episode, token, key, path, then="serving the decoded arrays from memory"
            )
            rejected += bad
            if mapped is not None:
                out[key] = mapped
        return rejected, None

    def _warn_fallback(self, episode: int, kept: int, where: str, error: OSError) -> None:
        fix = (
            f"free space under {self.cache_dir}"
            if error.errno in FULL_DISK_ERRNOS
            else f"make {self.cache_dir} writable for this user (see the notes on sharing "
            "in knonik_torchrl.storages.backends)"
        )
        warnings.warn(
            f"{where}: cannot write the decoded cache of episode {episode} "
            f"({error.strerror or error}, errno {error.errno}); serving its {kept} decoded "
            f"bytes from process memory this time, sampling goes on. To cache it, {fix}, "
            "point KNONIK_CACHE_DIR (or cache_dir=) elsewhere, or use cache='ram'.",
            CacheWarning,
            stacklevel=5,
        )


def cache_limits(
    mode: str, cache_limit: int | str | None, tier_limit: int | str | None
) -> tuple[int | None, int | None]:
    """``(cache_limit, tier_limit)`` in bytes, checked against cache mode ``mode``.

    ``cache_limit`` bounds the files of an ``"mmap"`` cache, ``tier_limit`` the
    compressed second tier of a ``"ram"`` cache (:mod:`~knonik_torchrl.storages.tier`);
    each is an int of bytes or a string such as ``"20GB"``
    (:func:`~knonik_torchrl.storages.sizes.parse_size`).

    Raises:
        ValueError: an unknown mode, or a size that is not one.
        InvalidArgumentError: a limit of the other mode (a ``ValueError``).

    Examples:
        >>> cache_limits("mmap", "2GiB", None), cache_limits("ram", None, 10**9)
        ((2147483648, None), (None, 1000000000))
    """
    if mode not in CACHE_MODES:
        raise ValueError(f"cache={mode!r} is not a cache mode; use one of {CACHE_MODES}.")
    disk = parse_size(cache_limit, name="cache_limit")
    tier = parse_size(tier_limit, name="tier_limit")
    if disk is not None and mode == "ram":
        raise InvalidArgumentError(
            f"cache_limit={cache_limit!r} bounds the files of an mmap cache, and cache='ram' "
            "writes none: bound a ram cache with max_active_episodes (and its compressed "
            "tier with tier_limit), or use cache='mmap'."
        )
    if tier is not None and mode == "mmap":
        raise InvalidArgumentError(
            f"tier_limit={tier_limit!r} sizes the compressed tier of a ram cache; an mmap "
            "cache maps evicted episodes from its files instead (bound them with "
            "cache_limit): use cache='ram' with tier_limit, or drop tier_limit."
        )
    return disk, tier


def make_backend(
    mode: str,
    decode: Decoder,
    token: Tokenizer,
    keys: Sequence[str],
    *,
    cache_dir: str | None = None,
    transform: Transform | None = None,
    suffix: str | Mapping[str, str] = "",
    expect: Expectation | None = None,
    cache_limit: int | str | None = None,
    tier_limit: int | str | None = None,
) -> Backend:
    """The backend of cache mode ``mode`` (one of :data:`CACHE_MODES`), with its limits
    (:func:`cache_limits`).

    Raises:
        ValueError: an unknown mode, a bad limit, or (``"mmap"``) a suffix that cannot
            name files.
    """
    disk, tier = cache_limits(mode, cache_limit, tier_limit)
    if mode == "ram":
        return RamBackend(
            decode, keys, transform=transform,
            tier=None if tier is None else CompressedTier(tier),
        )  # fmt: skip
    return MmapBackend(decode, token, keys, cache_dir=cache_dir, transform=transform,
                       suffix=suffix, expect=expect, cache_limit=disk)


def warn_unbounded_mapping(
    cache_limit: int | None, capped: bool, decoded_nbytes: int, where: str
) -> None:
    """Warn when a ``cache_limit`` cannot bound the disk: no residency cap, and more
    decoded bytes than the limit (the process keeps every episode it read mapped, and an
    evicted entry's blocks stay allocated until its last mapping goes)."""
    if cache_limit is None or capped or decoded_nbytes <= cache_limit:
        return
    warnings.warn(
        f"{where}: cache_limit={cache_limit} bytes bounds the cache directory, but without "
        "max_active_episodes this process keeps every episode it reads mapped, and an "
        "evicted entry's blocks stay allocated until its last mapping goes: up to the "
        f"{decoded_nbytes} decoded bytes of the visible episodes may stay on disk. Pass "
        "max_active_episodes=k (k mean-sized decoded episodes within cache_limit).",
        CacheWarning,
        stacklevel=3,
    )
