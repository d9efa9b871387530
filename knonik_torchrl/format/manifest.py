"""The dataset manifest (``manifest.json`` + ``segments/``): its entries and their validation.

The manifest holds the format version, the preset, the schema (dtype and per-step
shape per key), one entry per episode (:class:`EpisodeInfo`: file, length, checksum,
bytes, codec chains, metadata) and the quarantine list. Since format version 2 the
top-level ``manifest.json`` is a small index (header fields and the list of segment
files, :func:`validate_index`) and the entries live in immutable JSON-lines segments
(:func:`validate_segment`; written and compacted by
:mod:`knonik_torchrl.format.manifest_log`); version 1 kept everything in the one
document and is still read. Nothing read from it is
trusted: :func:`validate_manifest` checks every field the library reads (types,
ranges, sizes that agree with the schema, paths that stay inside the dataset
directory) and raises :class:`~knonik_torchrl.errors.CorruptEpisodeError` naming the
manifest, the entry, the field, what was expected and what was found. Reading,
writing and locking the manifest live in :mod:`knonik_torchrl.format.dataset`.

Examples:
    >>> validate_manifest("ds/manifest.json", {"format": "knonik-dataset",
    ...     "format_version": 1, "preset": "lossless", "schema": {}, "episodes": [],
    ...     "quarantine": [0]})
    Traceback (most recent call last):
    ...
    knonik_torchrl.errors.CorruptEpisodeError: ds/manifest.json: field 'quarantine': expected episode indices in [0, 0), got 0 (int); restore the manifest from a backup or re-convert the dataset
"""  # noqa: E501

from __future__ import annotations

import os
import posixpath
import re
import reprlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from knonik_torchrl.errors import CorruptEpisodeError, UnsupportedFormatVersionError
from knonik_torchrl.format.episode import PREAMBLE_SIZE
from knonik_torchrl.format.presets import Preset
from knonik_torchrl.format.spec import ArraySpec

__all__ = [
    "DATASET_FORMAT_VERSION",
    "LEGACY_FORMAT_VERSION",
    "MANIFEST",
    "MAX_SEGMENT_NBYTES",
    "SEGMENTS_DIR",
    "EpisodeInfo",
    "empty_manifest",
    "manifest_error",
    "show_value",
    "validate_index",
    "validate_manifest",
    "validate_segment",
]

#: The manifest's file name inside a dataset directory (the top-level index).
MANIFEST = "manifest.json"
#: The dataset layout written now: a small index plus immutable manifest segments.
DATASET_FORMAT_VERSION = 2
#: The single-document layout (every entry inside ``manifest.json``): still read.
LEGACY_FORMAT_VERSION = 1
_CHECKSUM = re.compile(r"[0-9a-f]{32}")
_MAX_INT = 2**62
_ABSENT = object()
_KIND_NAMES: dict[type, str] = {dict: "an object", list: "a list", str: "a string"}
_EPISODE_EXAMPLE = "episodes/episode_000000.knk"
#: The folder of the manifest segments inside a dataset directory.
SEGMENTS_DIR = "segments"
_SEGMENT_EXAMPLE = f"{SEGMENTS_DIR}/segment_000000000001.jsonl"
#: Largest manifest segment read (a hostile ``nbytes`` must not size an allocation).
MAX_SEGMENT_NBYTES = 2**31
_MAX_LEVEL = 64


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
        """Build from a manifest entry (validate the manifest first: ``Dataset`` does)."""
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


def empty_manifest(preset: Preset) -> dict[str, Any]:
    """The index of a new dataset written with ``preset``: no schema, no segments."""
    return {
        "format": "knonik-dataset",
        "format_version": DATASET_FORMAT_VERSION,
        "preset": preset.name,
        "preset_config": preset.to_json(),
        "schema": {},
        "generation": 0,
        "num_episodes": 0,
        "segments": [],
    }


# -- validation --------------------------------------------------------------------------
_REPR = reprlib.Repr()
_REPR.maxstring = 200  # whole paths; a hostile 60 MB string is cut
_REPR.maxother = 60
_REPR.maxlist = _REPR.maxdict = 4


def show_value(value: Any) -> str:
    """A bounded ``repr`` and the type of a value read from the manifest."""
    return f"{_REPR.repr(value)} ({type(value).__name__})"


def manifest_error(file: str, where: str, problem: str) -> CorruptEpisodeError:
    """The error for a bad manifest field: ``file``, then ``where`` + ``problem``, then the fix."""
    return CorruptEpisodeError(
        f"{file}: {where}{problem}; restore the manifest from a backup or re-convert the dataset"
    )


def _field(file: str, where: str, obj: Mapping[str, Any], name: str, required: bool) -> Any:
    if name in obj:
        return obj[name]
    if required:
        raise manifest_error(file, where, f"missing field {name!r}")
    return _ABSENT


def _checksum_field(file: str, where: str, obj: Mapping[str, Any]) -> str:
    """``obj["checksum"]``: 32 lowercase hex digits (a BLAKE2b-128 digest)."""
    checksum = _field(file, where, obj, "checksum", True)
    if not isinstance(checksum, str) or not _CHECKSUM.fullmatch(checksum):
        raise manifest_error(
            file,
            where,
            f"field 'checksum': expected 32 lowercase hex digits (BLAKE2b-128), got "
            f"{show_value(checksum)}",
        )
    return checksum


def _int_field(
    file: str,
    where: str,
    obj: Mapping[str, Any],
    name: str,
    *,
    lo: int = 0,
    hi: int = _MAX_INT,
) -> int:
    value = _field(file, where, obj, name, True)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise manifest_error(
            file,
            where,
            f"field {name!r}: expected an integer in [{lo}, {hi}], got {show_value(value)}",
        )
    return value


def _typed_field(
    file: str, where: str, obj: Mapping[str, Any], name: str, kind: type, *, required: bool
) -> Any:
    value = _field(file, where, obj, name, required)
    if value is not _ABSENT and not isinstance(value, kind):
        expected = _KIND_NAMES[kind]
        raise manifest_error(
            file, where, f"field {name!r}: expected {expected}, got {show_value(value)}"
        )
    return value


def _relative_file(
    file: str, index: int, rel: Any, *, what: str = "episode", example: str = _EPISODE_EXAMPLE
) -> str:
    """``rel`` normalised, if it is a relative path that stays inside the dataset directory."""
    where = f"{what} {index}: "
    if not isinstance(rel, str) or not rel or "\0" in rel:
        raise manifest_error(
            file,
            where,
            f"field 'file': expected a path relative to the dataset directory such as "
            f"{example!r}, got {show_value(rel)}",
        )
    if rel.startswith("/") or os.path.isabs(rel):
        raise manifest_error(
            file,
            where,
            f"file {_REPR.repr(rel)} is an absolute path; entries must name files inside the "
            f"dataset directory, such as {example!r}",
        )
    norm = posixpath.normpath(rel)
    if norm in (".", "..") or norm.startswith("../"):
        raise manifest_error(
            file,
            where,
            f"file {_REPR.repr(rel)} resolves outside the dataset directory "
            f"{_dataset_dir(file)}; entries must name files inside it, such as {example!r}",
        )
    return norm


def _dataset_dir(file: str) -> str:
    """The dataset directory of the manifest or segment ``file`` (for messages)."""
    parent = posixpath.dirname(file)
    return posixpath.dirname(parent) if posixpath.basename(parent) == SEGMENTS_DIR else parent


def _validate_schema(file: str, schema: dict[str, Any]) -> int:
    """Check every schema entry; returns the bytes of one decoded step over all keys."""
    step_bytes = 0
    for key, spec in schema.items():
        if not key:
            raise manifest_error(file, "schema: ", "expected non-empty keys, got ''")
        step_bytes += ArraySpec.from_json(spec, where=f"{file}: schema key {key!r}").nbytes
    return step_bytes


def _validate_episode(
    file: str, i: int, entry: Any, schema: dict[str, Any], step_bytes: int, seen: dict[str, int]
) -> None:
    where = f"episode {i}: "
    if not isinstance(entry, dict):
        raise manifest_error(file, where, f"expected an object, got {show_value(entry)}")
    norm = _relative_file(file, i, _field(file, where, entry, "file", True))
    if norm in seen:
        raise manifest_error(
            file, where, f"file {_REPR.repr(entry['file'])} is also listed by episode {seen[norm]}"
        )
    seen[norm] = i
    length = _int_field(file, where, entry, "length", lo=1)
    _checksum_field(file, where, entry)
    nbytes = _int_field(file, where, entry, "nbytes", lo=PREAMBLE_SIZE)
    raw = _int_field(file, where, entry, "raw_nbytes")
    if raw != length * step_bytes:
        raise manifest_error(
            file,
            where,
            f"field 'raw_nbytes': expected {length} steps x {step_bytes} bytes per step (the "
            f"schema) = {length * step_bytes}, got {raw}",
        )
    key_nbytes = _typed_field(file, where, entry, "key_nbytes", dict, required=False)
    if key_nbytes is not _ABSENT:
        for key in key_nbytes:
            if key not in schema:
                raise manifest_error(
                    file, where, f"field 'key_nbytes': key {key!r} is not in the schema"
                )
            _int_field(file, f"{where}key_nbytes ", key_nbytes, key, hi=nbytes)
    codecs = _typed_field(file, where, entry, "codecs", dict, required=False)
    if codecs is not _ABSENT:
        if set(codecs) != set(schema):
            raise manifest_error(
                file,
                where,
                f"field 'codecs': keys {sorted(codecs)} do not match the schema's {sorted(schema)}",
            )
        for key, chain in codecs.items():
            if not isinstance(chain, list) or not all(isinstance(c, str) for c in chain):
                raise manifest_error(
                    file,
                    where,
                    f"field 'codecs': key {key!r}: expected a list of codec names, got "
                    f"{show_value(chain)}",
                )
    _typed_field(file, where, entry, "metadata", dict, required=False)


def _check_version(file: str, obj: Any) -> int:
    if not isinstance(obj, dict) or obj.get("format") != "knonik-dataset":
        raise CorruptEpisodeError(
            f'{file}: not a Knonik manifest (expected "format": "knonik-dataset")'
        )
    version = _field(file, "", obj, "format_version", True)
    if isinstance(version, bool) or not isinstance(version, int):
        raise manifest_error(
            file, "", f"field 'format_version': expected an integer, got {show_value(version)}"
        )
    if version not in (LEGACY_FORMAT_VERSION, DATASET_FORMAT_VERSION):
        raise UnsupportedFormatVersionError(
            f"{file}: dataset format version {version} is not supported; this library reads "
            f"versions {LEGACY_FORMAT_VERSION} and {DATASET_FORMAT_VERSION}. Upgrade "
            "knonik-torchrl or re-convert."
        )
    return version


def _check_quarantine(file: str, where: str, quarantine: Any, n: int) -> None:
    for q in quarantine:
        if isinstance(q, bool) or not isinstance(q, int) or not 0 <= q < n:
            raise manifest_error(
                file,
                where,
                f"field 'quarantine': expected episode indices in [0, {n}), got {show_value(q)}",
            )


def validate_manifest(file: str, obj: Any) -> int:
    """Check types and ranges of every field the library reads; returns the format version.

    ``file`` names the manifest in messages; ``obj`` is its parsed JSON: a version-2
    index (checked by :func:`validate_index`; its segments by :func:`validate_segment`)
    or a version-1 single document holding every entry. Nothing from a manifest is
    trusted before this passed: :class:`~knonik_torchrl.format.Dataset` calls it on
    every read of the manifest.

    Raises:
        CorruptEpisodeError: names the manifest, the entry and field, expected and actual.
        UnsupportedFormatVersionError: a well-formed manifest of another version.
    """
    version = _check_version(file, obj)
    if version == DATASET_FORMAT_VERSION:
        validate_index(file, obj)
        return version
    _typed_field(file, "", obj, "preset", str, required=True)
    _typed_field(file, "", obj, "preset_config", dict, required=False)
    schema = _typed_field(file, "", obj, "schema", dict, required=True)
    episodes = _typed_field(file, "", obj, "episodes", list, required=True)
    step_bytes = _validate_schema(file, schema)
    if episodes and not schema:
        raise manifest_error(
            file, "", f"field 'schema' is empty but the manifest lists {len(episodes)} episodes"
        )
    seen: dict[str, int] = {}
    for i, entry in enumerate(episodes):
        _validate_episode(file, i, entry, schema, step_bytes, seen)
    quarantine = _typed_field(file, "", obj, "quarantine", list, required=False)
    if quarantine is not _ABSENT:
        _check_quarantine(file, "", quarantine, len(episodes))
    return version


def validate_index(file: str, obj: Any) -> None:
    """Check a version-2 index: header fields and the list of segments.

    Segments are contiguous (each starts where the previous one ended), their files are
    distinct paths inside the dataset, and their episode counts add up to
    ``num_episodes``.

    Examples:
        >>> validate_index("ds/manifest.json", {"format": "knonik-dataset",
        ...     "format_version": 2, "preset": "lossless", "schema": {}, "generation": 1,
        ...     "num_episodes": 1, "segments": []})
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.CorruptEpisodeError: ds/manifest.json: field 'num_episodes': the segments list 0 episodes, the index claims 1; restore the manifest from a backup or re-convert the dataset
    """  # noqa: E501
    _check_version(file, obj)
    _typed_field(file, "", obj, "preset", str, required=True)
    _typed_field(file, "", obj, "preset_config", dict, required=False)
    schema = _typed_field(file, "", obj, "schema", dict, required=True)
    _validate_schema(file, schema)
    _int_field(file, "", obj, "generation")
    n = _int_field(file, "", obj, "num_episodes")
    segments = _typed_field(file, "", obj, "segments", list, required=True)
    seen: set[str] = set()
    first = 0
    for k, seg in enumerate(segments):
        where = f"segment {k}: "
        if not isinstance(seg, dict):
            raise manifest_error(file, where, f"expected an object, got {show_value(seg)}")
        rel = _field(file, where, seg, "file", True)
        norm = _relative_file(file, k, rel, what="segment", example=_SEGMENT_EXAMPLE)
        if norm in seen:
            raise manifest_error(file, where, f"file {_REPR.repr(rel)} is listed twice")
        seen.add(norm)
        _int_field(file, where, seg, "first", lo=first, hi=first)
        first += _int_field(file, where, seg, "count")
        _int_field(file, where, seg, "level", hi=_MAX_LEVEL)
        _int_field(file, where, seg, "nbytes", hi=MAX_SEGMENT_NBYTES)
        _checksum_field(file, where, seg)
    if first != n:
        raise manifest_error(
            file,
            "",
            f"field 'num_episodes': the segments list {first} episodes, the index claims {n}",
        )
    if n and not schema:
        raise manifest_error(
            file, "", f"field 'schema' is empty but the manifest lists {n} episodes"
        )


def validate_segment(
    file: str,
    records: list[Any],
    *,
    schema: dict[str, Any],
    first: int,
    count: int,
    seen: dict[str, int],
) -> None:
    """Check the records of one manifest segment (``schema`` comes from a checked index).

    A segment holds, in order, episode records (``{"episode": i, "file": ..., ...}``,
    numbered ``first``, ``first + 1``, ... up to ``count`` of them), metadata updates
    (``{"update": i, "metadata": {...}}``, merged into an earlier episode) and quarantine
    records (``{"quarantine": [i, ...]}``, replacing the list). ``seen`` maps episode
    files already listed to their episode (filled in).

    Raises:
        CorruptEpisodeError: names the segment, the record and field, expected and actual.
    """
    step_bytes = _validate_schema(file, schema)
    listed = first
    for line, record in enumerate(records, 1):
        where = f"line {line}: "
        if not isinstance(record, dict):
            raise manifest_error(file, where, f"expected an object, got {show_value(record)}")
        kinds = [k for k in ("episode", "update", "quarantine") if k in record]
        if len(kinds) != 1:
            raise manifest_error(
                file,
                where,
                f"expected exactly one of the fields 'episode', 'update', 'quarantine', got "
                f"{show_value(sorted(record))}",
            )
        if kinds[0] == "episode":
            if listed >= first + count:
                raise manifest_error(
                    file, where, f"more than the {count} episodes the index lists for it"
                )
            _int_field(file, where, record, "episode", lo=listed, hi=listed)
            _validate_episode(file, listed, record, schema, step_bytes, seen)
            listed += 1
        elif kinds[0] == "update":
            if listed == 0:
                raise manifest_error(file, where, "a metadata update before any episode")
            _int_field(file, where, record, "update", hi=listed - 1)
            _typed_field(file, where, record, "metadata", dict, required=True)
        else:
            quarantine = _typed_field(file, where, record, "quarantine", list, required=True)
            _check_quarantine(file, where, quarantine, listed)
    if listed != first + count:
        raise manifest_error(
            file, "", f"holds {listed - first} episodes, the index lists {count} for it"
        )
