"""A dataset directory: ``manifest.json`` + ``episodes/episode_XXXXXX.knk``.

The manifest holds the format version, the preset, the schema (dtype and per-step
shape per key), one entry per episode (file, length, checksum, bytes, codec chains,
metadata) and the quarantine list. It is rewritten atomically (temporary file, fsync,
rename) under a lock file, after the episode file itself is in place, so a crash never
leaves a half-written episode visible.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import threading
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from knonik_torchrl.errors import (
    CorruptEpisodeError,
    DatasetExistsError,
    EpisodeNotFoundError,
    SchemaMismatchError,
    UnsupportedFormatVersionError,
)
from knonik_torchrl.format.encode import check_metadata, encode_episode
from knonik_torchrl.format.episode import (
    FORMAT_VERSION,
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
from knonik_torchrl.format.io import FileSystem, get_filesystem, join
from knonik_torchrl.format.presets import Preset, get_preset
from knonik_torchrl.format.spec import ArraySpec, validate_arrays

__all__ = [
    "Dataset",
    "DatasetWriter",
    "EpisodeInfo",
    "MANIFEST",
    "read_episode_file",
    "verify_episode_bytes",
]

MANIFEST = "manifest.json"
_HEADER_CACHE = 4096


@dataclass(frozen=True)
class EpisodeInfo:
    """One manifest entry."""

    index: int
    file: str  # relative to the dataset directory
    length: int
    checksum: str
    nbytes: int
    raw_nbytes: int
    key_nbytes: Mapping[str, int]
    codecs: Mapping[str, list[str]]
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "length": self.length,
            "checksum": self.checksum,
            "nbytes": self.nbytes,
            "raw_nbytes": self.raw_nbytes,
            "key_nbytes": dict(self.key_nbytes),
            "codecs": {k: list(v) for k, v in self.codecs.items()},
            "metadata": dict(self.metadata),
        }

    @classmethod
    def from_json(cls, index: int, obj: Mapping[str, Any]) -> EpisodeInfo:
        return cls(
            index=index,
            file=str(obj["file"]),
            length=int(obj["length"]),
            checksum=str(obj["checksum"]),
            nbytes=int(obj["nbytes"]),
            raw_nbytes=int(obj["raw_nbytes"]),
            key_nbytes={k: int(v) for k, v in obj.get("key_nbytes", {}).items()},
            codecs=dict(obj.get("codecs", {})),
            metadata=dict(obj.get("metadata", {})),
        )


def _empty_manifest(preset: Preset) -> dict[str, Any]:
    return {
        "format": "knonik-dataset",
        "format_version": FORMAT_VERSION,
        "preset": preset.name,
        "preset_config": preset.to_json(),
        "schema": {},
        "episodes": [],
        "quarantine": [],
    }


def _read_manifest(fs: FileSystem, path: str) -> dict[str, Any]:
    file = join(path, MANIFEST)
    if not fs.exists(file):
        raise EpisodeNotFoundError(
            f"{path}: no {MANIFEST}; expected a Knonik dataset directory (create one with DatasetWriter)"  # noqa: E501
        )
    try:
        obj = json.loads(fs.read_bytes(file).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptEpisodeError(f"{file}: corrupt manifest JSON: {exc}") from None
    if not isinstance(obj, dict) or obj.get("format") != "knonik-dataset":
        raise CorruptEpisodeError(
            f'{file}: not a Knonik manifest (expected "format": "knonik-dataset")'
        )
    if obj.get("format_version") != FORMAT_VERSION:
        raise UnsupportedFormatVersionError(
            f"{file}: dataset format version {obj.get('format_version')} is not supported; this "
            f"library reads version {FORMAT_VERSION}. Upgrade knonik-torchrl or re-convert."
        )
    return obj


@contextlib.contextmanager
def _manifest_lock(fs: FileSystem, path: str) -> Iterator[None]:
    """Serialise read-modify-write of the manifest across processes (local disks)."""
    local = fs.local_path(path)
    if local is None:
        yield
        return
    os.makedirs(local, exist_ok=True)
    with open(os.path.join(local, ".manifest.lock"), "a+b") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _write_manifest(fs: FileSystem, path: str, manifest: Mapping[str, Any]) -> None:
    fs.write_atomic(join(path, MANIFEST), dumps_json(manifest, indent=1).encode("utf-8"))


def verify_episode_bytes(file: str, data: bytes, *, deep: bool = False) -> EpisodeHeader:
    """Check a whole ``.knk`` file held in ``data``: preamble, header, padding, checksums.

    ``deep`` also decodes every blob. Returns the parsed header.
    """
    header = parse_header(file, data, len(data))
    check_padding(header, data)
    view = memoryview(data)
    for key, entry in header.arrays.items():
        start = header.data_start + int(entry["offset"])
        blob = view[start : start + int(entry["nbytes"])]
        if deep:
            decode_blob(header, key, blob, verify=True)
        elif blob_checksum(blob) != entry["checksum"]:
            raise CorruptEpisodeError(
                f"{file}: key {key!r}: checksum mismatch: blob hashes to {blob_checksum(blob)}, "
                f"header expects {entry['checksum']}"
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
    view = memoryview(data)
    out = {}
    for key in header.arrays if keys is None else keys:
        if key not in header.arrays:
            raise KeyError(f"{file}: no key {key!r}; the episode has {sorted(header.arrays)}")
        entry = header.arrays[key]
        start = header.data_start + int(entry["offset"])
        out[key] = decode_blob(header, key, view[start : start + int(entry["nbytes"])])
    return header, out


class Dataset:
    """Read a Knonik dataset directory.

    Args:
        path: the dataset directory (local path or ``file://`` URL).

    Keyword Args:
        verify: check each blob's checksum when reading (cheap; on by default).

    Raises:
        EpisodeNotFoundError: no manifest at ``path``.
        CorruptEpisodeError: the manifest is not valid.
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
        self._set_manifest(state["manifest"])

    def refresh(self) -> None:
        """Re-read the manifest (to see episodes appended since opening)."""
        self._set_manifest(_read_manifest(self._fs, self.path))

    def _set_manifest(self, manifest: dict[str, Any]) -> None:
        self._manifest = manifest
        self._episodes = [EpisodeInfo.from_json(i, e) for i, e in enumerate(manifest["episodes"])]
        self._lengths = np.array([e.length for e in self._episodes], dtype=np.int64)
        self._schema = {k: ArraySpec.from_json(v) for k, v in manifest["schema"].items()}
        self._quarantine = frozenset(int(i) for i in manifest.get("quarantine", []))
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
        """Full path of episode ``i``'s file."""
        return join(self.path, self.episode(i).file)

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
        """Merge metadata into several episodes with one atomic manifest rewrite.

        Args:
            updates: ``{episode index: metadata to merge}``. Every entry is validated
                before the manifest is touched, so a bad one changes nothing.
        """
        checked = {self._index(i): check_metadata(meta) for i, meta in updates.items()}
        if not checked:
            return
        with _manifest_lock(self._fs, self.path):
            manifest = _read_manifest(self._fs, self.path)
            for j, meta in checked.items():
                manifest["episodes"][j]["metadata"].update(meta)
            _write_manifest(self._fs, self.path, manifest)
        self._set_manifest(manifest)

    def set_quarantine(self, episodes: Iterable[int]) -> None:
        """Replace the quarantine list with ``episodes`` (manifest rewritten atomically)."""
        ids = sorted({self._index(i) for i in episodes})
        with _manifest_lock(self._fs, self.path):
            manifest = _read_manifest(self._fs, self.path)
            manifest["quarantine"] = ids
            _write_manifest(self._fs, self.path, manifest)
        self._set_manifest(manifest)

    # -- reading ---------------------------------------------------------------------
    def _check_header(self, j: int, header: EpisodeHeader) -> EpisodeHeader:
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
        checked; with a subset only those blobs are read.

        Raises:
            IndexError: ``i`` out of range.
            KeyError: a key not in the episode.
            EpisodeNotFoundError: the episode file is missing.
            CorruptEpisodeError: truncated, corrupt or foreign file (names file and key).
        """
        j = self._index(i)
        file = self.file(j)
        if keys is None:
            data = self._fs.read_bytes(file)
            header = self._check_header(j, parse_header(file, data, len(data)))
            check_padding(header, data)
            view = memoryview(data)
            out = {}
            for key, entry in header.arrays.items():
                start = header.data_start + int(entry["offset"])
                out[key] = decode_blob(
                    header, key, view[start : start + int(entry["nbytes"])], verify=self.verify
                )
            return out
        header = self.read_header(j)
        result: dict[str, np.ndarray] = {}
        for key in keys:
            if key not in header.arrays:
                raise KeyError(f"{file}: no key {key!r}; the episode has {sorted(header.arrays)}")
            entry = header.arrays[key]
            blob = self._fs.read_bytes(
                file, header.data_start + int(entry["offset"]), int(entry["nbytes"])
            )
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

    Args:
        path: dataset directory; created if missing.

    Keyword Args:
        preset: preset name or :class:`~knonik_torchrl.format.Preset` for new episodes
            (when appending, ``None`` keeps the dataset's own preset).
        append: open an existing dataset and add episodes after its last one.

    Raises:
        DatasetExistsError: ``path`` already holds a dataset and ``append`` is false.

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
        manifest_file = join(self.path, MANIFEST)
        if self._fs.exists(manifest_file):
            if not append:
                raise DatasetExistsError(
                    f"{self.path}: already holds a Knonik dataset ({MANIFEST} exists); pass "
                    "append=True to add episodes, or choose a new directory"
                )
            self._manifest = _read_manifest(self._fs, self.path)
            if preset is None:
                name = self._manifest["preset"]
                try:
                    preset = get_preset(name)
                except KeyError:
                    preset = Preset.from_json(self._manifest["preset_config"])
        else:
            preset = "lossless" if preset is None else preset
            self._manifest = _empty_manifest(get_preset(preset))
            self._fs.makedirs(join(self.path, "episodes"))
            with _manifest_lock(self._fs, self.path):
                _write_manifest(self._fs, self.path, self._manifest)
        self.preset = get_preset(preset)
        self._closed = False

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._closed = True

    def __len__(self) -> int:
        return len(self._manifest["episodes"])

    def add_episode(
        self, arrays: Mapping[str, np.ndarray], *, metadata: Mapping[str, Any] | None = None
    ) -> int:
        """Encode with the writer's preset and commit; returns the new episode's index.

        Raises:
            InvalidEpisodeError: empty or ragged arrays, unsupported dtype, bad metadata.
            SchemaMismatchError: keys, dtypes or step shapes differ from the dataset's.
        """
        checked = validate_arrays(arrays)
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
        meta = {**encoded.metadata, **check_metadata(metadata)}
        self._check_schema_of({k: a.spec for k, a in encoded.arrays.items()}, where="episode")
        with _manifest_lock(self._fs, self.path):
            manifest = _read_manifest(self._fs, self.path)
            self._manifest = manifest
            self._check_schema_of({k: a.spec for k, a in encoded.arrays.items()}, where="episode")
            index = len(manifest["episodes"])
            rel = f"episodes/episode_{index:06d}.knk"
            data, checksum = encoded.to_bytes(meta)
            self._fs.makedirs(join(self.path, "episodes"))
            self._fs.write_atomic(join(self.path, rel), data)
            if not manifest["schema"]:
                manifest["schema"] = {
                    k: ArraySpec(a.spec.dtype, a.spec.shape[1:]).to_json()
                    for k, a in encoded.arrays.items()
                }
            manifest["episodes"].append(
                EpisodeInfo(
                    index=index,
                    file=rel,
                    length=encoded.length,
                    checksum=checksum,
                    nbytes=len(data),
                    raw_nbytes=encoded.raw_nbytes,
                    key_nbytes={k: len(a.data) for k, a in encoded.arrays.items()},
                    codecs={k: [c.name for c in a.chain] for k, a in encoded.arrays.items()},
                    metadata=meta,
                ).to_json()
            )
            _write_manifest(self._fs, self.path, manifest)
        return index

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
