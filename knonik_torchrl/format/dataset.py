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
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import threading
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from knonik_torchrl.errors import (
    CorruptEpisodeError,
    DatasetExistsError,
    DiskFullError,
    KnonikError,
    SchemaMismatchError,
)
from knonik_torchrl.format.encode import check_key_layout, check_metadata, encode_episode
from knonik_torchrl.format.episode import (
    PREAMBLE_SIZE,
    EncodedEpisode,
    EpisodeHeader,
    blob_checksum,
    check_padding,
    decode_blob,
    dumps_json,
    parse_header,
    parse_preamble,
)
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
    commit,
    load_document,
    read_index,
    remove_unlisted_segments,
    upgrade,
    writable_index,
)
from knonik_torchrl.format.manifest_log import check_regular as _check_regular
from knonik_torchrl.format.manifest_log import outside as _outside
from knonik_torchrl.format.manifest_log import real_root as _real_root
from knonik_torchrl.format.presets import Preset, get_preset
from knonik_torchrl.format.spec import ArraySpec, validate_arrays

__all__ = [
    "Dataset",
    "DatasetWriter",
    "EpisodeInfo",
    "MANIFEST",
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
    os.makedirs(local, exist_ok=True)
    lock = os.path.join(local, LOCK_FILE)
    try:
        # 0o666 less the umask; never follow a link planted under the lock's name
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o666)
    except OSError:
        if os.path.islink(lock):
            raise CorruptEpisodeError(
                f"{lock}: is a symbolic link; the manifest lock must be a regular file inside "
                f"the dataset directory {local}: remove the link"
            ) from None
        raise
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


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
    for key, entry in header.blobs.items():
        blob = header.blob(data, key)
        if deep:
            decode_blob(header, key, blob, verify=True)
        elif blob_checksum(blob) != entry.checksum:
            raise CorruptEpisodeError(
                f"{file}: key {key!r}: checksum mismatch: blob hashes to {blob_checksum(blob)}, "
                f"header expects {entry.checksum}"
            )
    return header


def read_episode_file(
    path: str | os.PathLike[str], keys: Sequence[str] | None = None
) -> tuple[EpisodeHeader, dict[str, np.ndarray]]:
    """Read one ``.knk`` file without its dataset: ``(header, {key: array})``.

    Every byte is checked (there is no manifest to compare the header against).
    """
    fs, file = get_filesystem(path)
    data = fs.read_bytes(file)
    header = parse_header(file, data, len(data))
    check_padding(header, data)
    out = {}
    for key in header.blobs if keys is None else keys:
        _require_key(header, key)
        out[key] = decode_blob(header, key, header.blob(data, key))
    return header, out


def _require_key(header: EpisodeHeader, key: str) -> None:
    if key not in header.blobs:
        raise KeyError(f"{header.file}: no key {key!r}; the episode has {sorted(header.blobs)}")


def is_dataset(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a Knonik dataset directory: one holding a :data:`MANIFEST` file.

    The one probe for "a Knonik dataset, or something else (LIBERO HDF5)". Only the
    file's presence is checked, so a damaged manifest still counts: opening the dataset
    (:class:`Dataset`) reports what is wrong with it. A missing path, a plain file or a
    directory without a manifest is not a dataset; ``file://`` URLs are read as
    :class:`Dataset` reads them, other URL schemes (not supported yet) are not datasets.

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
    try:
        fs, root = get_filesystem(path)
    except NotImplementedError:
        return False
    manifest = join(root, MANIFEST)
    local = fs.local_path(manifest)
    return os.path.isfile(local) if local is not None else fs.exists(manifest)


def upgrade_dataset(path: str | os.PathLike[str]) -> bool:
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
    fs, root = get_filesystem(path)
    with _manifest_lock(fs, root):
        index = read_index(fs, root)
        if index["format_version"] != LEGACY_FORMAT_VERSION:
            return False
        with _naming_dataset(root, "cannot upgrade the manifest (it is unchanged)"):
            upgrade(fs, root, index)
    return True


class Dataset:
    """Read a Knonik dataset directory.

    Args:
        path: the dataset directory (local path or ``file://`` URL).

    Keyword Args:
        verify: check each blob's checksum when reading (cheap; on by default).

    Raises:
        EpisodeNotFoundError: no manifest at ``path``.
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

    def __init__(self, path: str | os.PathLike[str], *, verify: bool = True) -> None:
        self._fs, self.path = get_filesystem(path)
        self.verify = verify
        self._lock = threading.Lock()
        self._headers: OrderedDict[int, EpisodeHeader] = OrderedDict()
        self._segments: dict[str, Any] = {}  # parsed manifest segments (immutable files)
        self.refresh()

    # -- pickling: reopen in workers ------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "fs": self._fs,
            "verify": self.verify,
            "manifest": self._manifest,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._fs, self.path, self.verify = state["fs"], state["path"], state["verify"]
        self._lock = threading.Lock()
        self._headers = OrderedDict()
        self._segments = {}
        self._set_manifest(state["manifest"])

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
        chosen = list(e.codecs) if keys is None else list(keys)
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
        n = len(self._episodes)
        j = int(i)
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

    def update_metadata_many(self, updates: Mapping[int, Mapping[str, Any]]) -> None:
        """Merge metadata into several episodes with one commit (one manifest segment).

        Args:
            updates: ``{episode index: metadata to merge}``. Every entry is validated
                before the manifest is touched, so a bad one changes nothing.
        """
        checked = {self._index(i): check_metadata(meta) for i, meta in updates.items()}
        if not checked:
            return
        records = [{"update": j, "metadata": meta} for j, meta in checked.items()]
        self._commit(records, "cannot update metadata (the manifest is unchanged)")

    def set_quarantine(self, episodes: Iterable[int]) -> None:
        """Replace the quarantine list with ``episodes`` (one commit, one manifest segment)."""
        ids = sorted({self._index(i) for i in episodes})
        self._commit([{"quarantine": ids}], "cannot set the quarantine (the manifest is unchanged)")

    def _commit(self, records: list[dict[str, Any]], what: str) -> None:
        """Commit records that add no episode under the lock, then refresh the view."""
        with _manifest_lock(self._fs, self.path):
            index = writable_index(self._fs, self.path)
            with _naming_dataset(self.path, what):
                commit(self._fs, self.path, index, records, count=0)
        self.refresh()

    # -- reading ---------------------------------------------------------------------
    def _check_header(self, j: int, header: EpisodeHeader) -> EpisodeHeader:
        """Cross-check a parsed header with its manifest entry and the schema.

        The manifest's dtypes and shapes size the storage's buffers, so any difference
        is corruption: data is never cast to what the manifest claims.
        """
        info = self._episodes[j]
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
        keys, schema = set(header.blobs), self._schema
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

    def read_header(self, i: int) -> EpisodeHeader:
        """The parsed and checked header of episode ``i`` (cached)."""
        j = self._index(i)
        with self._lock:
            header = self._headers.get(j)
            if header is not None:
                self._headers.move_to_end(j)
                return header
        file = self.file(j)
        size = self._fs.size(file)
        head = self._fs.read_bytes(file, 0, 4096)
        header_len, _, _ = parse_preamble(file, head, size)
        if PREAMBLE_SIZE + header_len > len(head):
            head = self._fs.read_bytes(file, 0, PREAMBLE_SIZE + header_len)
        header = self._check_header(j, parse_header(file, head, size))
        with self._lock:
            self._headers[j] = header
            while len(self._headers) > _HEADER_CACHE:
                self._headers.popitem(last=False)
        return header

    def read_episode(self, i: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Decode episode ``i``: key -> array of shape ``(length, *step_shape)``.

        With ``keys=None`` the whole file is read in one request and every byte of it is
        checked; with a subset only those blobs are read. Either way the header must
        agree with the manifest (length, checksum, bytes, every key's dtype and shape).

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
            header = self._check_header(j, parse_header(file, data, len(data)))
            check_padding(header, data)
            return {
                key: decode_blob(header, key, header.blob(data, key), verify=self.verify)
                for key in header.blobs
            }
        header = self.read_header(j)
        result: dict[str, np.ndarray] = {}
        for key in keys:
            _require_key(header, key)
            entry = header.blobs[key]
            blob = self._fs.read_bytes(file, entry.start(header.data_start), entry.nbytes)
            result[key] = decode_blob(header, key, blob, verify=self.verify)
        return result

    def verify_episode(self, i: int, *, deep: bool = False) -> None:
        """Check every byte of episode ``i``'s file; ``deep`` also decodes every blob.

        Raises:
            CorruptEpisodeError, EpisodeNotFoundError, UnsupportedFormatVersionError,
            UnknownCodecError.
        """
        j = self._index(i)
        file = self.file(j)
        data = self._fs.read_bytes(file)
        self._check_header(j, verify_episode_bytes(file, data, deep=deep))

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

    Args:
        path: dataset directory; created if missing.

    Keyword Args:
        preset: preset name or :class:`~knonik_torchrl.format.Preset` for new episodes
            (when appending, ``None`` keeps the dataset's own preset).
        append: open an existing dataset and add episodes after its last one.

    Raises:
        DatasetExistsError: ``path`` already holds a dataset and ``append`` is false.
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
        preset: str | Preset | None = "lossless",
        append: bool = False,
    ) -> None:
        self._fs, self.path = get_filesystem(path)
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
            if self._fs.exists(join(self.path, MANIFEST)):  # again, under the lock
                if not append:
                    raise DatasetExistsError(exists)
                self._manifest = read_index(self._fs, self.path)
                self.removed_temps += remove_unlisted_segments(self._fs, self.path, self._manifest)
                if chosen is None:
                    chosen = self._dataset_preset()
            else:
                chosen = get_preset("lossless") if chosen is None else chosen
                manifest = empty_manifest(chosen)
                self._episodes_dir()
                with _naming_dataset(self.path, "cannot create the dataset"):
                    _write_manifest(self._fs, self.path, manifest)
                self._manifest = manifest
        self.preset = chosen
        self._closed = False

    def _dataset_preset(self) -> Preset:
        name = self._manifest["preset"]
        try:
            return get_preset(name)
        except KeyError:
            pass
        config = self._manifest.get("preset_config")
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
        """
        if self._closed:
            raise ValueError(f"{self.path}: DatasetWriter is closed")
        check_key_layout(encoded.arrays, where=self.path)
        meta = {**encoded.metadata, **check_metadata(metadata)}
        self._check_schema_of({k: a.spec for k, a in encoded.arrays.items()}, where="episode")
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
            schema = index["schema"] or {
                k: ArraySpec(a.spec.dtype, a.spec.shape[1:]).to_json()
                for k, a in encoded.arrays.items()
            }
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
            try:
                with _naming_dataset(self.path, what):
                    self._manifest = commit(
                        self._fs,
                        self.path,
                        index,
                        [{"episode": n, **entry}],
                        count=1,
                        schema=schema,
                    )
            except BaseException:
                self._drop_unlisted(rel, n)
                raise
        return n

    def _drop_unlisted(self, rel: str, n: int) -> None:
        """After a failed commit, remove the episode file the manifest would have listed."""
        try:
            listed = read_index(self._fs, self.path)["num_episodes"]
        except (KnonikError, OSError, KeyError):
            return  # unsure what the manifest says: keep the file (it is overwritten later)
        if listed <= n:
            with contextlib.suppress(OSError):
                self._fs.remove(join(self.path, rel))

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
