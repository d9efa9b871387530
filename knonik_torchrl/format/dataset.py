"""A dataset directory: ``manifest.json`` + ``segments/`` + ``episodes/episode_XXXXXX.knk``.

The manifest (:mod:`knonik_torchrl.format.manifest`: its entries and their validation;
:mod:`knonik_torchrl.format.manifest_log`: the index and its immutable segments) grows
by one segment per commit under a lock file, after the episode file itself is in place,
and the index that lists the segment is replaced atomically last, so a crash never
leaves a half-written episode visible.

Nothing read from a dataset is trusted: the manifest's fields are validated when it is
read (types, ranges, paths that stay inside the dataset directory), and each episode
header is checked against its manifest entry and the schema before any blob is decoded,
so an edited manifest raises :class:`~knonik_torchrl.errors.CorruptEpisodeError` instead
of serving data of another dtype, shape or length.

Lock convention: every write of a dataset file (episode or manifest) happens while
``.manifest.lock`` is held (``fcntl.flock``, local disks only); the public methods take
it, the ``_``-prefixed helpers that write assume it is held.

On an object store (any fsspec URL but ``file://``: :mod:`knonik_torchrl.format.remote`)
there is no lock. A commit there claims its manifest generation with a conditional
create of its segment (``If-None-Match: *`` on S3); a writer that loses the race
re-reads the index and claims the next generation, so concurrent appenders never lose
an episode (:func:`_commit_unlocked`). Episode objects get a name unique to their
writer (``episodes/episode_000042-<writer>.knk``, the number being the index first
tried), so no writer ever overwrites another's, and each is one PUT, before its segment
and the index. If the index stays at the claimed generation for
:data:`COMMIT_WAIT_SECONDS` the writer gives up with
:class:`~knonik_torchrl.errors.CommitConflictError` (or, if the claim is older than
:data:`STALE_TEMP_SECONDS`, a crashed writer's, removes it and goes on).
"""

from __future__ import annotations

import bisect
import contextlib
import copy
import errno
import fcntl
import json
import os
import random
import re
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np

from knonik_torchrl.errors import (
    CommitConflictError,
    CorruptEpisodeError,
    DatasetExistsError,
    DiskFullError,
    InvalidArgumentError,
    KnonikError,
    ReadOnlyDatasetError,
    SchemaMismatchError,
)
from knonik_torchrl.format.encode import check_key_layout, check_metadata, encode_episode
from knonik_torchrl.format.episode import (
    PREAMBLE_SIZE,
    EncodedEpisode,
    EpisodeHeader,
    blob_checksum,
    check_padding,
    decode_keys,
    dumps_json,
    parse_header,
    parse_preamble,
)
from knonik_torchrl.format.fetch import Blobs, Prefetcher, coalesce, plan_read
from knonik_torchrl.format.io import (
    DISK_FULL_ERRNOS,
    FileSystem,
    get_filesystem,
    join,
    remove_stale_temps,
)
from knonik_torchrl.format.manifest import (
    LEGACY_FORMAT_VERSION,
    MANIFEST,
    SEGMENTS_DIR,
    EpisodeInfo,
    empty_manifest,
    manifest_error,
    show_value,
)
from knonik_torchrl.format.manifest_log import (
    SEGMENT_NAME,
    CommitConflict,
    claim_is_stale,
    commit,
    document_at,
    load_document,
    outcome_unknown,
    read_index,
    remove_unlisted_segments,
    upgrade,
    writable_index,
)
from knonik_torchrl.format.manifest_log import check_regular as _check_regular
from knonik_torchrl.format.manifest_log import outside as _outside
from knonik_torchrl.format.manifest_log import real_root as _real_root
from knonik_torchrl.format.presets import Preset, get_preset
from knonik_torchrl.format.spec import ArraySpec, as_index, validate_arrays

__all__ = [
    "Dataset",
    "DatasetWriter",
    "EpisodeInfo",
    "MANIFEST",
    "COMMIT_WAIT_SECONDS",
    "is_dataset",
    "upgrade_dataset",
    "read_episode_file",
    "verify_episode_bytes",
]

LOCK_FILE = ".manifest.lock"
EPISODES_DIR = "episodes"
_HEADER_CACHE = 4096
#: a crashed writer's temporary file is removed by the next writer once its process is
#: gone, or once it is older than this (pid reused, or written on another host).
STALE_TEMP_SECONDS = 15 * 60.0
_EPISODE_NAME = re.compile(r"episode_[0-9]{6,}\.knk")
#: an object-store writer that finds the index stuck at a generation another writer
#: claimed gives up after this many seconds (the claimant is between its segment and
#: its index: normally milliseconds).
COMMIT_WAIT_SECONDS = 30.0
#: default bound of the compressed bytes a remote :class:`Dataset` fetches ahead.
PREFETCH_BYTES = 256 << 20
_REMOTE_HEAD = 64 << 10  # first read of an episode header on an object store
_REMOTE_GAP = 64 << 10  # blobs closer than this are fetched in one ranged request
_LOCAL_GAP = 64  # adjacent blobs only (the alignment padding)
_WHOLE_FRACTION = 0.5  # a key subset this large of a file: read it whole (one request)
_T = TypeVar("_T")


# -- paths inside the dataset directory ---------------------------------------------------
def _resolved(fs: FileSystem, full: str) -> str | None:
    """Where ``full`` leads on the local disk, links followed (``None`` off the local disk)."""
    local = fs.local_path(full)
    return None if local is None else os.path.realpath(local)


def _check_inside(fs: FileSystem, path: str, root: str | None, index: int, rel: str) -> str:
    """``path``/``rel``, if it resolves (symbolic links followed) inside the dataset."""
    full = join(path, rel)
    target = None if root is None else _resolved(fs, full)
    if root is None or target is None:
        return full
    if _outside(root, target):
        raise CorruptEpisodeError(
            f"{join(path, MANIFEST)}: episode {index}: file {rel!r} resolves outside the "
            f"dataset directory {root} (to {target}, through a symbolic link); entries must "
            "name files inside it: replace the link with the file or re-convert the dataset"
        )
    _check_regular(target, f"{join(path, MANIFEST)}: episode {index}: file {rel!r}")
    return full


@contextlib.contextmanager
def _manifest_lock(fs: FileSystem, path: str) -> Iterator[None]:
    """Serialise read-modify-write of the manifest across processes (local disks)."""
    local = fs.local_path(path)
    if local is None:
        yield
        return
    try:
        os.makedirs(local, exist_ok=True)
    except (FileExistsError, NotADirectoryError):  # a file at the path or above it
        raise DatasetExistsError(
            f"{local}: is a file or lies under one, not a dataset directory; a dataset "
            "is a directory: choose another path or remove the file"
        ) from None
    lock = os.path.join(local, LOCK_FILE)
    try:
        # 0o666 less the umask; never follow a link planted under the lock's name
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o666)
    except OSError as exc:
        if os.path.islink(lock):
            raise CorruptEpisodeError(
                f"{lock}: is a symbolic link; the manifest lock must be a regular file inside "
                f"the dataset directory {local}: remove the link"
            ) from None
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise ReadOnlyDatasetError(
                f"{lock}: cannot open the manifest lock for writing ({exc.strerror}), so the "
                f"dataset {local} cannot be changed (every commit takes it: episodes, "
                "metadata, the quarantine list): make the directory writable for this user "
                "or remount it read-write, or copy the dataset somewhere writable"
            ) from exc
        raise
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _as_int(path: str, i: object, what: str = "episode") -> int:
    """``i`` as an int episode index: an ``int``, a numpy integer or anything with
    ``__index__`` (``bool``, floats and other types are a TypeError)."""
    try:
        return as_index(i)
    except TypeError:
        raise TypeError(
            f"{path}: {what} {i!r} is a {type(i).__name__}, not an int; pass integer episode "
            "indices"
        ) from None


def _key_tuple(path: str, keys: Iterable[str]) -> tuple[str, ...]:
    """``keys`` as a tuple; one ``str`` is a TypeError (it would iterate as characters)."""
    if isinstance(keys, str):
        raise TypeError(f"{path}: keys={keys!r} is a str; pass a list of keys, e.g. [{keys!r}]")
    return tuple(keys)


def _quarantine_ids(path: str, episodes: Iterable[object], n: int) -> list[int]:
    """The sorted ids of a quarantine list of a dataset of ``n`` episodes.

    Raises:
        TypeError: an id that is not an integer (``bool`` and floats are refused).
        IndexError: an id outside ``0..n - 1`` (negative ids are refused too).
    """
    ids = set()
    for i in episodes:
        j = _as_int(path, i, "quarantine id")
        if not 0 <= j < n:
            have = f"ids 0..{n - 1}" if n else "no ids"
            raise IndexError(
                f"{path}: quarantine id {j} out of range; the dataset has {n} episodes "
                f"({have}); pass ids in that range (negative ids are not accepted)"
            )
        ids.add(j)
    return sorted(ids)


@contextlib.contextmanager
def _naming_dataset(path: str, what: str) -> Iterator[None]:
    """Prefix a full-disk :class:`OSError` with the dataset and what could not be done."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in DISK_FULL_ERRNOS:
            raise
        raise DiskFullError(exc.errno, f"{path}: {what}: {exc.strerror}") from exc


def _write_manifest(fs: FileSystem, path: str, manifest: Mapping[str, Any]) -> None:
    fs.write_atomic(join(path, MANIFEST), dumps_json(manifest, indent=1).encode("utf-8"))


def _unlocked(fs: FileSystem, path: str) -> bool:
    """Whether ``path`` is on a store without file locks (object stores: claims instead)."""
    return fs.local_path(path) is None


def _commit_unlocked(
    fs: FileSystem, path: str, attempt: Callable[[dict[str, Any]], _T], what: str
) -> _T:
    """Run ``attempt(index)`` (a commit with ``exclusive=True``) until it claims a generation.

    A lost claim (:class:`~knonik_torchrl.format.manifest_log.CommitConflict`) re-reads
    the index: if it moved, the next generation is tried at once; if not, the winner
    is between its claim and its index, and the attempt is retried after a short,
    growing, jittered pause, for at most :data:`COMMIT_WAIT_SECONDS`. A claim older
    than :data:`STALE_TEMP_SECONDS` is a crashed writer's and is removed.

    Raises:
        CommitConflictError: the index stayed at a claimed generation too long.
    """
    seen: int | None = None
    deadline = delay = 0.0
    while True:
        index = writable_index(fs, path, exclusive=True)
        try:
            return attempt(index)
        except CommitConflict as lost:
            generation = int(index.get("generation", 0))
            now = time.monotonic()
            if generation != seen:
                seen, deadline, delay = generation, now + COMMIT_WAIT_SECONDS, 0.01
            elif now > deadline:
                claim = join(path, lost.file)
                if claim_is_stale(fs, claim, STALE_TEMP_SECONDS):
                    fs.remove(claim)
                    continue
                raise CommitConflictError(
                    f"{path}: {what}: another writer created the manifest "
                    f"segment {claim} claiming generation {lost.generation}, but for "
                    f"{COMMIT_WAIT_SECONDS:.0f} s the index {join(path, MANIFEST)} has stayed "
                    f"at generation {generation}; that writer is stalled or crashed after "
                    f"its claim. Retry later; if no other writer runs, delete {claim} "
                    f"(writers remove such claims themselves once they are "
                    f"{STALE_TEMP_SECONDS / 60:.0f} minutes old)"
                ) from None
            time.sleep(delay * (0.5 + random.random()))
            delay = min(delay * 2, 0.5)


def _owned_temp(target: str) -> bool:
    return (
        target == MANIFEST
        or _EPISODE_NAME.fullmatch(target) is not None
        or SEGMENT_NAME.fullmatch(target) is not None
    )


def _remove_stale_temps(fs: FileSystem, path: str) -> list[str]:
    """Remove crashed writers' temporary files of this dataset (the lock is held)."""
    local = fs.local_path(path)
    if local is None:
        return []
    removed = []
    for sub in ("", EPISODES_DIR, SEGMENTS_DIR):
        directory = os.path.join(local, sub) if sub else local
        if os.path.islink(directory):
            continue  # never delete through a link (refused by the writer anyway)
        names = remove_stale_temps(directory, _owned_temp, grace_s=STALE_TEMP_SECONDS)
        removed += [os.path.join(sub, n) if sub else n for n in names]
    return removed


def verify_episode_bytes(file: str, data: bytes, *, deep: bool = False) -> EpisodeHeader:
    """Check a whole ``.knk`` file held in ``data``: preamble, header, padding, checksums.

    ``deep`` also decodes every blob. Returns the parsed header.
    """
    header = parse_header(file, data, len(data))
    check_padding(header, data)
    if deep:
        decode_keys(header, header.blobs, {k: header.blob(data, k) for k in header.blobs})
    for key, entry in header.blobs.items():
        blob = header.blob(data, key)
        if not deep and blob_checksum(blob) != entry.checksum:
            raise CorruptEpisodeError(
                f"{file}: key {key!r}: checksum mismatch: blob hashes to {blob_checksum(blob)}, "
                f"header expects {entry.checksum}"
            )
    return header


def read_episode_file(
    path: str | os.PathLike[str],
    keys: Sequence[str] | None = None,
    *,
    storage_options: Mapping[str, Any] | None = None,
) -> tuple[EpisodeHeader, dict[str, np.ndarray]]:
    """Read one ``.knk`` file without its dataset: ``(header, {key: array})``.

    Every byte is checked (there is no manifest to compare the header against).
    ``storage_options`` configure the filesystem of a URL (see :class:`Dataset`).
    """
    fs, file = get_filesystem(path, storage_options)
    data = fs.read_bytes(file)
    header = parse_header(file, data, len(data))
    check_padding(header, data)
    chosen = list(header.blobs if keys is None else _key_tuple(file, keys))
    for key in chosen:
        _require_key(header, key)
    blobs = {k: header.blob(data, k) for k in header.blob_keys(chosen)}
    return header, decode_keys(header, chosen, blobs)


def _require_key(header: EpisodeHeader, key: str) -> None:
    if key not in header.blobs:
        raise KeyError(f"{header.file}: no key {key!r}; the episode has {sorted(header.blobs)}")


def is_dataset(
    path: str | os.PathLike[str], *, storage_options: Mapping[str, Any] | None = None
) -> bool:
    """Whether ``path`` is a Knonik dataset directory: one holding a :data:`MANIFEST` file.

    The one probe for "a Knonik dataset, or something else (LIBERO HDF5)". Only the
    file's presence is checked, so a damaged manifest still counts: opening the dataset
    (:class:`Dataset`) reports what is wrong with it. A missing path, a plain file or a
    directory without a manifest is not a dataset. URLs are probed as :class:`Dataset`
    reads them (``storage_options`` configure their filesystem); an unknown protocol
    or a missing client package raises rather than answering ``False``.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> is_dataset(d)
        False
        >>> with DatasetWriter(d) as w:
        ...     w.add_episode({"x": np.arange(4)})
        0
        >>> is_dataset(d), is_dataset(os.path.join(d, MANIFEST))
        (True, False)
    """
    fs, root = get_filesystem(path, storage_options)
    manifest = join(root, MANIFEST)
    local = fs.local_path(manifest)
    return os.path.isfile(local) if local is not None else fs.exists(manifest)


def upgrade_dataset(
    path: str | os.PathLike[str], *, storage_options: Mapping[str, Any] | None = None
) -> bool:
    """Rewrite a format-version-1 dataset's manifest in the current layout, in place.

    The episodes and their files are kept; the entries move into one manifest segment
    and ``manifest.json`` becomes the index, replaced in one atomic write. Appending to
    a version-1 dataset (or updating its metadata) does the same first.

    Returns:
        ``True`` if the manifest was rewritten, ``False`` if it was already current.

    Examples:
        >>> import json, tempfile
        >>> d = tempfile.mkdtemp()
        >>> with DatasetWriter(d) as w:
        ...     w.add_episode({"x": np.arange(4)})
        0
        >>> upgrade_dataset(d)
        False
    """
    fs, root = get_filesystem(path, storage_options)
    read_index(fs, root)  # not a dataset: refused before the lock creates anything there
    with _manifest_lock(fs, root):
        index = read_index(fs, root)
        if index["format_version"] != LEGACY_FORMAT_VERSION:
            return False
        with _naming_dataset(root, "cannot upgrade the manifest (it is unchanged)"):
            try:
                upgrade(fs, root, index, exclusive=_unlocked(fs, root))
            except CommitConflict:
                return False  # another writer upgraded it meanwhile (object stores)
    return True


def _check_same_preset(path: str, manifest: Mapping[str, Any], chosen: Preset | None) -> None:
    """Refuse to append episodes of ``chosen`` to a dataset recording another preset."""
    recorded = manifest.get("preset")
    if chosen is not None and chosen.name != recorded:
        raise SchemaMismatchError(
            f"{path}: the dataset was written with preset {recorded!r}, not "
            f"{chosen.name!r}; appending would mix presets in one dataset: omit preset= "
            "(preset=None) to keep the dataset's, or write a new dataset"
        )


def _schema_for(index: Mapping[str, Any], encoded: EncodedEpisode) -> dict[str, Any]:
    """The dataset's schema, or (first episode) the one ``encoded`` sets."""
    return dict(index["schema"]) or {
        k: ArraySpec(a.spec.dtype, a.spec.shape[1:]).to_json() for k, a in encoded.arrays.items()
    }


def _episode_record(
    n: int, rel: str, encoded: EncodedEpisode, data: bytes, checksum: str, meta: dict[str, Any]
) -> dict[str, Any]:
    """The manifest segment record of episode ``n`` stored as ``rel``."""
    entry = EpisodeInfo(
        index=n,
        file=rel,
        length=encoded.length,
        checksum=checksum,
        nbytes=len(data),
        raw_nbytes=encoded.raw_nbytes,
        key_nbytes={k: len(a.data) for k, a in encoded.arrays.items()},
        codecs={k: [c.name for c in a.chain] for k, a in encoded.arrays.items()},
        metadata=meta,
    ).to_json()
    return {"episode": n, **entry}


def _check_header(ds: Dataset, j: int, header: EpisodeHeader) -> EpisodeHeader:
    """Cross-check a parsed header with its manifest entry and the schema.

    The manifest's dtypes and shapes size the storage's buffers, so any difference
    is corruption: data is never cast to what the manifest claims.
    """
    info = ds._episodes[j]
    if header.checksum != info.checksum:
        raise CorruptEpisodeError(
            f"{header.file}: header checksum {header.checksum} does not match the manifest's "
            f"{info.checksum} for episode {j}; the file was replaced or is corrupt"
        )
    if header.length != info.length:
        raise CorruptEpisodeError(
            f"{header.file}: {header.length} steps, the manifest expects {info.length}"
        )
    if header.file_size != info.nbytes:
        raise CorruptEpisodeError(
            f"{header.file}: {header.file_size} bytes, the manifest expects {info.nbytes} "
            f"for episode {j}; restore the manifest or the file"
        )
    keys, schema = set(header.blobs), ds._schema
    if keys != set(schema):
        raise CorruptEpisodeError(
            f"{header.file}: keys do not match the manifest schema: missing "
            f"{sorted(set(schema) - keys)}, unexpected {sorted(keys - set(schema))}; "
            "restore the manifest or the file"
        )
    for key, step in schema.items():
        got = header.blobs[key].spec
        want = (info.length, *step.shape)
        if got.dtype != step.dtype or got.shape != want:
            raise CorruptEpisodeError(
                f"{header.file}: key {key!r}: dtype {got.dtype} with shape {got.shape} in "
                f"the episode, the manifest expects dtype {step.dtype} with shape {want}; "
                "the manifest was edited or the file replaced (data is never cast): "
                "restore it"
            )
        expected_nbytes = info.key_nbytes.get(key)
        actual_nbytes = header.blobs[key].nbytes
        if expected_nbytes is not None and actual_nbytes != expected_nbytes:
            raise CorruptEpisodeError(
                f"{header.file}: key {key!r}: blob of {actual_nbytes} bytes, the manifest "
                f"expects {expected_nbytes}; restore the manifest or the file"
            )
    return header


#: ``quarantine(current_list, episodes) -> ids``: a list computed at commit time.
QuarantineRule = Callable[[frozenset[int], Sequence[EpisodeInfo]], Iterable[int]]


def _commit_from(
    ds: Dataset,
    make: list[dict[str, Any]] | Callable[[dict[str, Any]], list[dict[str, Any]]],
    what: str,
) -> None:
    """Commit records that add no episode (none: no commit), then refresh ``ds``.

    ``make`` is the records, or a function building them from the manifest document
    the commit is made on, read under the dataset's lock (local disks) or again for
    each claim attempt (object stores), so records computed from it (a quarantine list
    derived from the current one) replace exactly that state.
    """
    fs, path = ds._fs, ds.path

    def attempt(index: dict[str, Any], exclusive: bool) -> None:
        records = make(document_at(fs, path, index, ds._segments)) if callable(make) else make
        if records:
            commit(fs, path, index, records, count=0, exclusive=exclusive)

    if ds.remote:
        _commit_unlocked(fs, path, lambda index: attempt(index, True), what)
    else:
        with _manifest_lock(fs, path):
            index = writable_index(fs, path)
            with _naming_dataset(path, what):
                attempt(index, False)
    ds.refresh()


def _episode_copies(doc: Mapping[str, Any]) -> list[EpisodeInfo]:
    """A document's episodes as deep copies: a quarantine rule must not reach the parsed
    segments the dataset caches."""
    return [EpisodeInfo.from_json(i, copy.deepcopy(e)) for i, e in enumerate(doc["episodes"])]


def _quarantine_edit(
    path: str, adding: set[int], releasing: set[int], *, replace: bool = False
) -> Callable[[dict[str, Any]], list[dict[str, Any]]]:
    """The records of a quarantine change, built from the document the commit is made
    on: ids checked against its episodes (the dataset may have grown since it was
    opened), ``adding`` joined to its list (or replacing it), ``releasing`` taken out."""

    def make(doc: dict[str, Any]) -> list[dict[str, Any]]:
        _quarantine_ids(path, adding | releasing, len(doc["episodes"]))  # in range
        now = set(doc["quarantine"])
        new = adding if replace else (now | adding) - releasing
        return [] if new == now and not replace else [{"quarantine": sorted(new)}]

    return make


class Dataset:
    """Read a Knonik dataset directory.

    Args:
        path: the dataset directory: a local path, a ``file://`` URL or any fsspec URL
            (``s3://bucket/ds``, ``gs://``, ``az://``, ``memory://``).

    Keyword Args:
        verify: check each blob's checksum when reading (cheap; on by default).
        storage_options: options of a URL's filesystem, passed to
            ``fsspec.filesystem(protocol, **storage_options)`` (S3: ``{"endpoint_url":
            ..., "key": ..., "secret": ...}``); refused for local paths.
        prefetch_bytes: most compressed bytes :meth:`prefetch` holds fetched ahead
            (object stores only; local files are read when decoded).

    Raises:
        EpisodeNotFoundError: no manifest at ``path``.
        StorageURLError: an unknown URL protocol or bad storage options.
        DependencyUnavailableError: the URL's client package (s3fs...) is missing.
        CorruptEpisodeError: the manifest is not valid (a field of the wrong type or out
            of range, a missing field, an episode file outside the dataset directory).
        UnsupportedFormatVersionError: written by another format version.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with DatasetWriter(d, preset="lossless") as w:
        ...     w.add_episode({"actions": np.ones((3, 7))}, metadata={"task": "demo"})
        0
        >>> ds = Dataset(d)
        >>> len(ds), ds.num_steps, ds.schema["actions"]
        (1, 3, ArraySpec(dtype='float64', shape=(7,)))
        >>> ds.read_episode(0)["actions"].shape, ds.episode(0).metadata["task"]
        ((3, 7), 'demo')
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        verify: bool = True,
        storage_options: Mapping[str, Any] | None = None,
        prefetch_bytes: int = PREFETCH_BYTES,
    ) -> None:
        self._fs, self.path = get_filesystem(path, storage_options)
        self.verify = verify
        self.prefetch_bytes = int(prefetch_bytes)
        self._setup()
        self.refresh()

    def _setup(self) -> None:
        #: the URL's storage options (``{}`` for local paths)
        self.storage_options = dict(getattr(self._fs, "storage_options", {}))
        #: on an object store (no local file, no lock): ranged reads, prefetch, claims
        self.remote = _unlocked(self._fs, self.path)
        self._lock = threading.Lock()
        self._headers: OrderedDict[int, EpisodeHeader] = OrderedDict()
        self._segments: dict[str, Any] = {}  # parsed manifest segments (immutable files)
        self._prefetcher: Prefetcher | None = None

    # -- pickling: reopen in workers ------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "fs": self._fs,
            "verify": self.verify,
            "prefetch_bytes": self.prefetch_bytes,
            "manifest": self._manifest,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._fs, self.path, self.verify = state["fs"], state["path"], state["verify"]
        self.prefetch_bytes = int(state.get("prefetch_bytes", PREFETCH_BYTES))
        self._setup()
        self._set_manifest(state["manifest"])

    def close(self) -> None:
        """Stop the background fetches of :meth:`prefetch` and drop what they hold."""
        with self._lock:
            prefetcher, self._prefetcher = self._prefetcher, None
        if prefetcher is not None:
            prefetcher.close()

    def refresh(self) -> None:
        """Re-read the manifest (to see episodes appended since opening).

        Only the index and the segments not read before are read (segments never change).
        """
        self._set_manifest(load_document(self._fs, self.path, self._segments))

    def _set_manifest(self, manifest: dict[str, Any]) -> None:
        """Adopt a manifest document that :func:`load_document` validated."""
        self._manifest = manifest
        self._episodes = [EpisodeInfo.from_json(i, e) for i, e in enumerate(manifest["episodes"])]
        self._lengths = np.array([e.length for e in self._episodes], dtype=np.int64)
        self._schema = {k: ArraySpec.from_json(v) for k, v in manifest["schema"].items()}
        self._quarantine = frozenset(int(i) for i in manifest.get("quarantine", []))
        self._root = _real_root(self._fs, self.path)
        self._headers.clear()

    # -- summary ----------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._episodes)

    def __repr__(self) -> str:
        return f"Dataset({self.path!r}, episodes={len(self)}, steps={self.num_steps}, preset={self.preset!r})"  # noqa: E501

    @property
    def preset(self) -> str:
        return str(self._manifest.get("preset", ""))

    @property
    def num_steps(self) -> int:
        return int(self._lengths.sum())

    @property
    def episode_lengths(self) -> np.ndarray:
        """Steps per episode, ``np.int64 [N]`` (a copy)."""
        return self._lengths.copy()

    @property
    def schema(self) -> dict[str, ArraySpec]:
        """Key -> :class:`ArraySpec` of one step (dtype and shape without the time axis)."""
        return dict(self._schema)

    @property
    def keys(self) -> list[str]:
        return list(self._schema)

    @property
    def nbytes(self) -> int:
        """Bytes of all episode files on disk."""
        return sum(e.nbytes for e in self._episodes)

    @property
    def raw_nbytes(self) -> int:
        """Bytes of the decoded arrays."""
        return sum(e.raw_nbytes for e in self._episodes)

    def key_nbytes(self) -> dict[str, int]:
        """Compressed bytes per key over all episodes."""
        out = dict.fromkeys(self._schema, 0)
        for e in self._episodes:
            for k, n in e.key_nbytes.items():
                out[k] = out.get(k, 0) + n
        return out

    def key_raw_nbytes(self) -> dict[str, int]:
        """Decoded bytes per key over all episodes."""
        return {k: spec.nbytes * self.num_steps for k, spec in self._schema.items()}

    def decode_workspace(self, i: int, keys: Sequence[str] | None = None) -> int:
        """Upper bound of the memory decoding episode ``i`` takes besides its output arrays.

        :meth:`read_episode` with ``keys`` decodes one key at a time, so this is the
        largest, over ``keys``, of the compressed blob plus its codec chain's workspace
        (:func:`~knonik_torchrl.format.codecs.chain_decode_workspace`), from the manifest
        alone (no file is read). With ``keys=None`` (the whole file is read at once) the
        file's size is added instead of one blob's.

        Raises:
            KeyError: a key not in the episode.
        """
        from knonik_torchrl.format.codecs import chain_decode_workspace, chain_from_json

        e = self.episode(i)
        chosen = list(e.codecs) if keys is None else list(_key_tuple(self.path, keys))
        largest = 0
        for key in chosen:
            if key not in e.codecs or key not in self._schema:
                raise KeyError(
                    f"{self.file(i)}: no key {key!r}; the episode has {sorted(e.codecs)}"
                )
            step = self._schema[key]
            spec = ArraySpec(step.dtype, (e.length, *step.shape))
            work = chain_decode_workspace(chain_from_json(e.codecs[key]), spec)
            blob = 0 if keys is None else int(e.key_nbytes.get(key, 0))
            largest = max(largest, blob + work)
        return largest + (int(e.nbytes) if keys is None else 0)

    def episode(self, i: int) -> EpisodeInfo:
        """The manifest entry of episode ``i`` (metadata, length, checksum, file, bytes)."""
        return self._episodes[self._index(i)]

    def _index(self, i: int) -> int:
        n, j = len(self._episodes), _as_int(self.path, i)
        if not -n <= j < n:
            raise IndexError(f"{self.path}: episode {i} out of range; the dataset has {n} episodes")
        return j % n

    def file(self, i: int) -> str:
        """Full path of episode ``i``'s file.

        Raises:
            CorruptEpisodeError: the path resolves outside the dataset directory (through
                a symbolic link; ``..`` and absolute paths are refused when the manifest
                is read).
        """
        j = self._index(i)
        rel = self._episodes[j].file
        return _check_inside(self._fs, self.path, self._root, j, rel)

    def cache_token(self, i: int) -> str:
        """Identity of episode ``i``'s decoded content: its checksum + a digest of its codecs."""
        e = self.episode(i)
        chains = blob_checksum(json.dumps(e.codecs, sort_keys=True).encode())[:12]
        return f"{e.checksum}-{chains}"

    # -- quarantine and metadata -------------------------------------------------
    @property
    def quarantined(self) -> frozenset[int]:
        return self._quarantine

    def update_metadata(self, i: int, metadata: Mapping[str, Any]) -> None:
        """Merge ``metadata`` into episode ``i``'s metadata (manifest rewritten atomically)."""
        self.update_metadata_many({i: metadata})

    def update_metadata_many(
        self,
        updates: Mapping[int, Mapping[str, Any]],
        *,
        quarantine: QuarantineRule | None = None,
    ) -> None:
        """Merge metadata into several episodes with one commit (one manifest segment).

        Args:
            updates: ``{episode index: metadata to merge}``, indices into the episodes
                the manifest lists when called (it is read again first: ``-1`` is the
                last episode, also one appended by another writer since this object
                read it). Every entry is validated before the manifest is touched, so a
                bad one changes nothing.

        Keyword Args:
            quarantine: also set the quarantine list in the same commit, to
                ``quarantine(current_list, episodes)``: called with the manifest as it
                is at the commit (under the dataset's lock; on an object store, again
                for each claim attempt), ``episodes`` being the :class:`EpisodeInfo`
                entries before this call's metadata is merged. A list derived from the
                current one thus never drops a concurrent writer's entries.
        """
        self.refresh()
        checked = {self._index(i): check_metadata(m) for i, m in updates.items()}
        records: list[dict[str, Any]] = [{"update": j, "metadata": m} for j, m in checked.items()]

        if quarantine is None:
            if records:
                _commit_from(self, records, "cannot update metadata (the manifest is unchanged)")
            return

        def make(doc: dict[str, Any]) -> list[dict[str, Any]]:
            infos = _episode_copies(doc)
            chosen = quarantine(frozenset(doc["quarantine"]), infos)
            ids = _quarantine_ids(self.path, chosen, len(infos))
            return records + ([{"quarantine": ids}] if ids != doc["quarantine"] else [])

        _commit_from(self, make, "cannot update metadata (the manifest is unchanged)")

    def set_quarantine(self, episodes: Iterable[int]) -> None:
        """Replace the quarantine list with ``episodes`` (int ids in range; one commit).

        To add or release some ids, leaving the others as they are when the commit is
        made (other writers' changes included), use :meth:`update_quarantine`.
        """
        chosen = [_as_int(self.path, i, "quarantine id") for i in episodes]
        _commit_from(self, _quarantine_edit(self.path, set(chosen), set(), replace=True),
                     "cannot set the quarantine (the manifest is unchanged)")  # fmt: skip

    def update_quarantine(
        self, add: Iterable[int] = (), remove: Iterable[int] = ()
    ) -> frozenset[int]:
        """Quarantine ``add`` and release ``remove`` in one commit; returns the new list.

        Applied to the list as it is when the commit is made, not as this object last
        read it: an id another writer added or released meanwhile stays so (unlike a
        :meth:`set_quarantine` of a list read earlier). No commit (and no lock: a
        read-only dataset is fine) if the list read now already holds the change.

        Raises:
            TypeError: an id that is not an integer.
            IndexError: an id outside the dataset's episodes (as they are at the commit).
            InvalidArgumentError: an id in both ``add`` and ``remove``.
        """
        adding = {_as_int(self.path, i, "quarantine id") for i in add}
        releasing = {_as_int(self.path, i, "quarantine id") for i in remove}
        if adding & releasing:
            raise InvalidArgumentError(
                f"{self.path}: quarantine ids {sorted(adding & releasing)} are both added and "
                "released; pass each id to one of add/remove"
            )
        if not adding and not releasing:
            return self.quarantined
        self.refresh()  # a change the current list already holds needs no commit (no lock)
        _quarantine_ids(self.path, adding | releasing, len(self._episodes))
        if adding <= self.quarantined and not releasing & self.quarantined:
            return self.quarantined
        _commit_from(self, _quarantine_edit(self.path, adding, releasing),
                     "cannot update the quarantine (the manifest is unchanged)")  # fmt: skip
        return self.quarantined

    # -- reading ---------------------------------------------------------------------
    def read_header(self, i: int) -> EpisodeHeader:
        """The parsed and checked header of episode ``i`` (cached)."""
        j = self._index(i)
        with self._lock:
            header = self._headers.get(j)
            if header is not None:
                self._headers.move_to_end(j)
                return header
        return self._read_head(j)[0]

    def _read_head(self, j: int) -> tuple[EpisodeHeader, bytes]:
        """Read, check and cache episode ``j``'s header; also returns the bytes read (from
        offset 0: on an object store the first read is larger, and may hold blobs)."""
        file = self.file(j)
        if self.remote:  # the manifest knows the size: no HEAD request (checked below)
            size = int(self._episodes[j].nbytes)
            head = self._fs.read_bytes(file, 0, min(size, _REMOTE_HEAD))
        else:
            size = self._fs.size(file)
            head = self._fs.read_bytes(file, 0, 4096)
        header_len, _, _ = parse_preamble(file, head, size)
        if PREAMBLE_SIZE + header_len > len(head):
            head = self._fs.read_bytes(file, 0, PREAMBLE_SIZE + header_len)
        header = self._remember(j, _check_header(self, j, parse_header(file, head, size)))
        return header, head

    def _remember(self, j: int, header: EpisodeHeader) -> EpisodeHeader:
        with self._lock:
            self._headers[j] = header
            while len(self._headers) > _HEADER_CACHE:
                self._headers.popitem(last=False)
        return header

    def read_episode(self, i: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Decode episode ``i``: key -> array of shape ``(length, *step_shape)``.

        With ``keys=None`` the whole file is read in one request and every byte of it is
        checked; with a subset only those blobs are read: the header (cached), then the
        blobs in as few ranged requests as their layout allows (:mod:`~knonik_torchrl.
        format.fetch`), or bytes a :meth:`prefetch` fetched already. Either way the
        header must agree with the manifest (length, checksum, bytes, every key's dtype
        and shape).

        Raises:
            IndexError: ``i`` out of range.
            KeyError: a key not in the episode.
            EpisodeNotFoundError: the episode file is missing.
            CorruptEpisodeError: truncated, corrupt or foreign file, or one that disagrees
                with the manifest (names file and key).
        """
        j = self._index(i)
        file = self.file(j)
        if keys is None:
            data = self._fs.read_bytes(file)
            header = _check_header(self, j, parse_header(file, data, len(data)))
            check_padding(header, data)
            views = {key: header.blob(data, key) for key in header.blobs}
            return decode_keys(header, header.blobs, views, verify=self.verify)
        chosen = _key_tuple(self.path, keys)
        prefetcher = self._prefetcher
        blobs = None if prefetcher is None else prefetcher.take(j, chosen)
        if blobs is None:
            blobs = self._fetch_blobs(j, chosen)
        header = self.read_header(j)
        # decode_keys resolves alias columns from the source keys' blobs, which
        # _fetch_blobs fetched too (header.blob_keys)
        return decode_keys(header, chosen, blobs, verify=self.verify)

    def _fetch_blobs(self, j: int, keys: tuple[str, ...]) -> Blobs:
        """The blobs of ``keys`` of episode ``j``, undecoded, in few requests (header cached)."""
        info, file = self._episodes[j], self.file(j)
        wanted = sum(int(info.key_nbytes.get(k, 0)) for k in keys)
        with self._lock:
            known = j in self._headers
        if self.remote and plan_read(
            wanted, int(info.nbytes), header_known=known, whole_fraction=_WHOLE_FRACTION
        ) == "whole":
            data = self._fs.read_bytes(file)
            header = self._remember(j, _check_header(self, j, parse_header(file, data, len(data))))
            for key in keys:
                _require_key(header, key)
            return {key: header.blob(data, key) for key in header.blob_keys(keys)}
        with self._lock:
            cached = self._headers.get(j)
        head = b""
        if cached is None:
            header, head = self._read_head(j)
        else:
            header = cached
        out: Blobs = {}
        spans = {}
        for key in header.blob_keys(keys):  # keys and the keys their aliases repeat
            _require_key(header, key)
            entry = header.blobs[key]
            lo, hi = entry.start(header.data_start), entry.end(header.data_start)
            if hi <= len(head):  # came with the header's read
                out[key] = memoryview(head)[lo:hi]
            else:
                spans[key] = (lo, hi)
        ranges = coalesce(spans.values(), _REMOTE_GAP if self.remote else _LOCAL_GAP)
        chunks = self._fs.read_ranges([(file, lo, hi - lo) for lo, hi in ranges])
        starts = [lo for lo, _ in ranges]
        for key, (lo, hi) in spans.items():
            r = bisect.bisect_right(starts, lo) - 1
            out[key] = memoryview(chunks[r])[lo - starts[r] : hi - starts[r]]
        return out

    def prefetch(self, episodes: Iterable[int], keys: Sequence[str] | None = None) -> None:
        """Hint: fetch these episodes' compressed ``keys`` (default all) in the background.

        For datasets on object stores: the bytes of each episode (header and wanted
        blobs, as :meth:`read_episode` with the same ``keys`` reads them) are fetched
        in I/O threads, most wanted first, while at most :attr:`prefetch_bytes` are
        held; a later ``read_episode(i, keys)`` decodes them without a request. Each
        call replaces the standing hint (episodes not in it may be dropped to make
        room). Local datasets ignore it: the page cache does this job there.
        """
        if not self.remote or self.prefetch_bytes <= 0:
            return
        chosen = tuple(self._schema) if keys is None else _key_tuple(self.path, keys)
        ids = [self._index(e) for e in episodes]
        with self._lock:
            if self._prefetcher is None:
                self._prefetcher = Prefetcher(
                    self._fetch_blobs, self._fetch_size, max_bytes=self.prefetch_bytes
                )
            prefetcher = self._prefetcher
        prefetcher.hint(ids, chosen)

    def _fetch_size(self, j: int, keys: tuple[str, ...]) -> int:
        """Bytes :meth:`_fetch_blobs` holds for ``keys`` of episode ``j`` (from the manifest)."""
        info = self._episodes[j]
        wanted = sum(int(info.key_nbytes.get(k, 0)) for k in keys)
        return int(info.nbytes) if wanted >= _WHOLE_FRACTION * int(info.nbytes) else wanted

    def verify_episode(self, i: int, *, deep: bool = False) -> None:
        """Check every byte of episode ``i``'s file; ``deep`` also decodes every blob.

        Raises:
            CorruptEpisodeError, EpisodeNotFoundError, UnsupportedFormatVersionError,
            UnknownCodecError.
        """
        j = self._index(i)
        file = self.file(j)
        data = self._fs.read_bytes(file)
        _check_header(self, j, verify_episode_bytes(file, data, deep=deep))

    def iter_episodes(self, keys: Sequence[str] | None = None) -> Iterator[dict[str, np.ndarray]]:
        for i in range(len(self)):
            yield self.read_episode(i, keys)


class DatasetWriter:
    """Create a dataset (or append to one) episode by episode.

    Creation happens under the manifest lock and re-checks for a manifest there, so of
    several writers creating one directory at once exactly one creates it; the others
    append (``append=True``) or raise :class:`DatasetExistsError`, and no committed
    episode is lost. Opening also removes temporary files that crashed writers left
    (:data:`STALE_TEMP_SECONDS`). Files are created with ``0o666`` less the umask.

    On an object store (an fsspec URL) there is no lock: creation is a conditional
    create of ``manifest.json`` and each commit claims its manifest generation (see the
    module docstring), so concurrent creators and appenders behave as above too.

    Args:
        path: dataset directory (local path or fsspec URL); created if missing.

    Keyword Args:
        preset: preset name or :class:`~knonik_torchrl.format.Preset` of a new
            dataset (``None``, the default: ``"lossless"``). When appending, ``None``
            keeps the dataset's own preset (with its recorded codec plan); a preset of
            another name is refused, so one dataset never mixes presets.
        append: open an existing dataset and add episodes after its last one.
        storage_options: options of a URL's filesystem (see :class:`Dataset`).

    Raises:
        DatasetExistsError: ``path`` already holds a dataset and ``append`` is false, or
            is a file (or lies under one).
        SchemaMismatchError: appending with a ``preset`` whose name is not the dataset's.
        OSError: the disk or quota is full (``errno`` ENOSPC/EDQUOT; the message names
            the dataset, the file and the bytes needed); nothing is left half-written.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with DatasetWriter(d) as w:
        ...     w.add_episode({"x": np.arange(4)})
        0
        >>> with DatasetWriter(d, append=True) as w:
        ...     w.add_encoded(encode_episode({"x": np.arange(2)}), metadata={"demo_id": 1})
        1
        >>> Dataset(d).episode_lengths
        array([4, 2])
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        preset: str | Preset | None = None,
        append: bool = False,
        storage_options: Mapping[str, Any] | None = None,
    ) -> None:
        self._fs, self.path = get_filesystem(path, storage_options)
        #: the URL's storage options (``{}`` for local paths)
        self.storage_options = dict(getattr(self._fs, "storage_options", {}))
        self._unlocked = _unlocked(self._fs, self.path)
        self._writer_id = secrets.token_hex(4)  # names this writer's objects (object stores)
        chosen = None if preset is None else get_preset(preset)  # unknown names fail first
        exists = (
            f"{self.path}: already holds a Knonik dataset ({MANIFEST} exists); pass "
            "append=True to add episodes, or choose a new directory"
        )
        if not append and self._fs.exists(join(self.path, MANIFEST)):
            raise DatasetExistsError(exists)  # without touching the directory
        with _manifest_lock(self._fs, self.path):
            #: names (relative to the dataset) of crashed writers' temporary files removed
            self.removed_temps = _remove_stale_temps(self._fs, self.path)
            created = False
            if not self._fs.exists(join(self.path, MANIFEST)):  # again, under the lock
                fresh = get_preset("lossless") if chosen is None else chosen
                created = self._create(empty_manifest(fresh))
                chosen = fresh if created else chosen
            if not created:  # the dataset existed (or a concurrent writer just made it)
                if not append:
                    raise DatasetExistsError(exists)
                self._manifest = read_index(self._fs, self.path)
                _check_same_preset(self.path, self._manifest, chosen)
                stale = STALE_TEMP_SECONDS if self._unlocked else None
                self.removed_temps += remove_unlisted_segments(
                    self._fs, self.path, self._manifest, claims_older_than=stale
                )
        self.preset = self._dataset_preset() if chosen is None else chosen
        self._closed = False

    def _create(self, manifest: dict[str, Any]) -> bool:
        """Write a new dataset's manifest; ``False`` if another writer created one first
        (object stores: a conditional create; locally the lock keeps others out)."""
        self._episodes_dir()
        with _naming_dataset(self.path, "cannot create the dataset"):
            if not self._unlocked:
                _write_manifest(self._fs, self.path, manifest)
            else:
                data = dumps_json(manifest, indent=1).encode("utf-8")
                try:
                    self._fs.write_new(join(self.path, MANIFEST), data)
                except FileExistsError:
                    return False
        self._manifest = manifest
        return True

    def _dataset_preset(self) -> Preset:
        name = self._manifest["preset"]
        config = self._manifest.get("preset_config")
        try:  # a recorded codec plan (knonik convert) makes the recorded preset win
            if not (isinstance(config, dict) and "codec_plan" in config):
                return get_preset(name)
        except KeyError:
            pass
        try:
            if not isinstance(config, dict):
                raise TypeError(f"expected an object, got {show_value(config)}")
            return Preset.from_json(config)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            if isinstance(exc, KnonikError):
                raise
            raise manifest_error(
                join(self.path, MANIFEST),
                "",
                f"preset {name!r} is not registered and field 'preset_config' does not "
                f"describe a preset ({exc}); register the preset or pass preset=",
            ) from None

    def _episodes_dir(self) -> None:
        """Create ``episodes/`` and check that it is inside the dataset (the lock is held)."""
        self._fs.makedirs(join(self.path, EPISODES_DIR))
        root = _real_root(self._fs, self.path)
        target = _resolved(self._fs, join(self.path, EPISODES_DIR))
        if root is not None and target is not None and _outside(root, target):
            raise CorruptEpisodeError(
                f"{join(self.path, EPISODES_DIR)}: resolves outside the dataset directory "
                f"{root} (to {target}, through a symbolic link); episode files are written "
                "only inside it: replace the link with a directory"
            )

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._closed = True

    def __len__(self) -> int:
        if self._manifest["format_version"] == LEGACY_FORMAT_VERSION:
            return len(self._manifest["episodes"])
        return int(self._manifest["num_episodes"])

    def add_episode(
        self, arrays: Mapping[str, np.ndarray], *, metadata: Mapping[str, Any] | None = None
    ) -> int:
        """Encode with the writer's preset and commit; returns the new episode's index.

        Raises:
            InvalidEpisodeError: empty or ragged arrays, unsupported dtype, bad metadata,
                or a key layout the storage cannot return unchanged (a key that is also a
                prefix of another, a reserved name, a too long key; see
                :func:`~knonik_torchrl.format.encode.check_key_layout`).
            SchemaMismatchError: keys, dtypes or step shapes differ from the dataset's.
        """
        checked = validate_arrays(arrays)
        check_key_layout(checked, where=self.path)
        check_metadata(metadata)
        self._check_schema_of({k: ArraySpec.of(v) for k, v in checked.items()}, where="episode")
        return self.add_encoded(encode_episode(checked, preset=self.preset, metadata=metadata))

    def add_encoded(
        self, encoded: EncodedEpisode, *, metadata: Mapping[str, Any] | None = None
    ) -> int:
        """Commit an episode made by :func:`encode_episode`; returns its index.

        ``metadata`` is merged over the metadata the episode was encoded with.

        Raises:
            SchemaMismatchError: ``encoded`` was encoded with a preset of another name
                than the writer's (a codec plan of the same preset is fine).
            CommitConflictError: (object stores) other writers kept the manifest from
                being committed for :data:`COMMIT_WAIT_SECONDS`; nothing was added.
        """
        if self._closed:
            raise ValueError(f"{self.path}: DatasetWriter is closed")
        if encoded.preset != self.preset.name:
            raise SchemaMismatchError(
                f"{self.path}: the episode was encoded with preset {encoded.preset!r} but "
                f"the dataset is written with preset {self.preset.name!r}; encode it with "
                "encode_episode(arrays, preset=writer.preset), or add it to a dataset of "
                f"preset {encoded.preset!r}"
            )
        check_key_layout(encoded.arrays, where=self.path)
        meta = {**encoded.metadata, **check_metadata(metadata)}
        self._check_schema_of({k: a.spec for k, a in encoded.arrays.items()}, where="episode")
        if self._unlocked:
            return self._add_unlocked(encoded, meta)
        with _manifest_lock(self._fs, self.path):
            index = writable_index(self._fs, self.path)
            self._manifest = index
            self._check_schema_of({k: a.spec for k, a in encoded.arrays.items()}, where="episode")
            n = index["num_episodes"]
            rel = f"{EPISODES_DIR}/episode_{n:06d}.knk"
            data, checksum = encoded.to_bytes(meta)
            self._episodes_dir()
            what = f"cannot commit episode {n} (the dataset keeps its {n} episodes)"
            with _naming_dataset(self.path, what):
                self._fs.write_atomic(join(self.path, rel), data)
            try:
                with _naming_dataset(self.path, what):
                    self._manifest = commit(
                        self._fs,
                        self.path,
                        index,
                        [_episode_record(n, rel, encoded, data, checksum, meta)],
                        count=1,
                        schema=_schema_for(index, encoded),
                    )
            except BaseException as exc:
                if not outcome_unknown(exc):  # the manifest does not list it: remove it
                    with contextlib.suppress(OSError):
                        self._fs.remove(join(self.path, rel))
                raise
        return n

    def _add_unlocked(self, encoded: EncodedEpisode, meta: dict[str, Any]) -> int:
        """:meth:`add_encoded` on an object store: one PUT of the episode under a name only
        this writer uses, then claims of the next manifest generation until one wins."""
        data, checksum = encoded.to_bytes(meta)
        written: list[str] = []
        committed = False

        def attempt(index: dict[str, Any]) -> int:
            nonlocal committed
            self._manifest = index
            self._check_schema_of({k: a.spec for k, a in encoded.arrays.items()}, where="episode")
            n = index["num_episodes"]
            if not written:  # the number is the index first tried; the name stays unique
                written.append(f"{EPISODES_DIR}/episode_{n:06d}-{self._writer_id}.knk")
                self._fs.write_atomic(join(self.path, written[0]), data)
            record = _episode_record(n, written[0], encoded, data, checksum, meta)
            self._manifest = commit(
                self._fs, self.path, index, [record], count=1,
                schema=_schema_for(index, encoded), exclusive=True,
            )  # fmt: skip
            committed = True
            return n

        try:
            return _commit_unlocked(
                self._fs, self.path, attempt, "cannot commit an episode (none was added)"
            )
        except BaseException as exc:
            if written and not committed and not outcome_unknown(exc):
                with contextlib.suppress(OSError):
                    self._fs.remove(join(self.path, written[0]))
            raise

    def _check_schema_of(self, specs: Mapping[str, ArraySpec], *, where: str) -> None:
        schema = self._manifest["schema"]
        if not schema:
            return
        expected = set(schema)
        actual = set(specs)
        if expected != actual:
            raise SchemaMismatchError(
                f"{self.path}: {where} keys do not match the dataset schema: missing "
                f"{sorted(expected - actual)}, unexpected {sorted(actual - expected)}"
            )
        for key, spec in specs.items():
            want = ArraySpec.from_json(schema[key])
            got = ArraySpec(spec.dtype, tuple(spec.shape[1:]))
            if spec.dtype != want.dtype or got.shape != want.shape:
                raise SchemaMismatchError(
                    f"{self.path}: key {key!r}: expected dtype {want.dtype} with step shape "
                    f"{want.shape}, got dtype {got.dtype} with step shape {got.shape}"
                )
