"""The manifest as a commit log: a small index plus immutable manifest segments.

Layout (dataset format version 2)::

    manifest.json                       the index: format version, preset, schema,
                                        generation, num_episodes, segments [{file, first,
                                        count, level, nbytes, checksum}]
    segments/segment_000000000001.jsonl one commit's records, JSON lines, never rewritten
    episodes/episode_000000.knk         the episode files

A segment holds records of three kinds, applied in order: an episode entry
(``{"episode": i, "file": ..., "length": ..., ...}``), a metadata update merged into
an earlier episode (``{"update": i, "metadata": {...}}``) and a quarantine list that
replaces the previous one (``{"quarantine": [i, ...]}``). Every commit (an episode,
``update_metadata``, ``set_quarantine``) writes one new segment, then replaces the
index, which lists it: **an episode is visible exactly when the index lists its
segment**, and the episode file is written before its segment, the segment before the
index. A reader reads the index (one whole object), then the segments it lists, each
checked against the index's size and checksum; a segment that vanished meanwhile (a
compaction removed it) makes the reader start over from the new index.

Compaction keeps the index small and the commit cost flat, as a log-structured merge
tree does: segments carry a level; when the last :data:`FANOUT` segments share a level
``L`` they are folded into one segment of level ``L + 1`` (updates applied to the
episodes they name, the last quarantine list kept). Each entry is thus rewritten once
per level, ``log_FANOUT(N)`` times in all, and the index lists at most
``(FANOUT - 1)`` segments per level. Only whole-object writes (``FileSystem.write_atomic``:
a rename locally, one PUT on an object store) and deletes of unlisted segments are
used: no append, no rename of a listed file.

Lock convention: the functions that write expect the dataset's lock held
(:mod:`knonik_torchrl.format.dataset` takes it).
"""

from __future__ import annotations

import json
import os
import posixpath
import re
import stat
from collections.abc import Mapping, Sequence
from typing import Any

from knonik_torchrl.errors import CorruptEpisodeError, EpisodeNotFoundError
from knonik_torchrl.format.episode import blob_checksum, dumps_json
from knonik_torchrl.format.io import FileSystem, join
from knonik_torchrl.format.manifest import (
    DATASET_FORMAT_VERSION,
    LEGACY_FORMAT_VERSION,
    MANIFEST,
    SEGMENTS_DIR,
    validate_manifest,
    validate_segment,
)

__all__ = [
    "FANOUT",
    "SEGMENT_NAME",
    "commit",
    "load_document",
    "read_index",
    "remove_unlisted_segments",
    "upgrade",
    "writable_index",
]

#: Segments of one level folded into one of the next level.
FANOUT = 16
#: File names of segments inside :data:`~knonik_torchrl.format.manifest.SEGMENTS_DIR`.
SEGMENT_NAME = re.compile(r"segment_[0-9]{12,}\.jsonl")
_RETRIES = 8


# -- paths inside the dataset directory ---------------------------------------------------
def real_root(fs: FileSystem, path: str) -> str | None:
    """The dataset directory on the local disk, links resolved (``None`` off it)."""
    local = fs.local_path(path)
    return None if local is None else os.path.realpath(local)


def outside(root: str, target: str) -> bool:
    return not (target == root or target.startswith(root.rstrip("/") + "/"))


def check_regular(target: str, what: str) -> None:
    """Refuse directories, FIFOs (a read would block forever) and devices; absent is fine."""
    try:
        mode = os.stat(target).st_mode
    except OSError:
        return  # missing (or unreadable): the read itself reports it
    if not stat.S_ISREG(mode):
        raise CorruptEpisodeError(
            f"{what} is not a regular file (mode {stat.filemode(mode)}); restore the file"
        )


def check_file_inside(fs: FileSystem, root: str | None, file: str, what: str) -> None:
    """Refuse ``file`` if it leads (symbolic links followed) outside ``root``."""
    local = None if root is None else fs.local_path(file)
    if root is None or local is None:
        return
    target = os.path.realpath(local)
    if outside(root, target):
        raise CorruptEpisodeError(
            f"{what}: resolves outside the dataset directory {root} (to {target}, through "
            "a symbolic link); it must be a file inside it: replace the link"
        )
    check_regular(target, what)


# -- reading --------------------------------------------------------------------------------
def read_index(fs: FileSystem, path: str) -> dict[str, Any]:
    """The validated ``manifest.json``: a version-2 index or a version-1 whole document."""
    file = join(path, MANIFEST)
    if not fs.exists(file):
        raise EpisodeNotFoundError(
            f"{path}: no {MANIFEST}; expected a Knonik dataset directory (create one with DatasetWriter)"  # noqa: E501
        )
    check_file_inside(fs, real_root(fs, path), file, file)
    try:
        obj = json.loads(fs.read_bytes(file).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError, integers too long
        raise CorruptEpisodeError(f"{file}: corrupt manifest JSON: {exc}") from None
    except RecursionError:
        raise CorruptEpisodeError(f"{file}: corrupt manifest JSON: nested too deeply") from None
    validate_manifest(file, obj)
    return obj


class _Vanished(Exception):
    """A listed segment is gone (a concurrent compaction removed it)."""


def _checked_records(
    fs: FileSystem,
    path: str,
    index: Mapping[str, Any],
    seg: Mapping[str, Any],
    cache: dict[str, Any] | None,
    seen: dict[str, int],
) -> list[Any]:
    """The records of segment ``seg``, validated against the index's schema and range."""
    records = _segment_records(fs, path, seg, cache)
    validate_segment(
        join(path, seg["file"]),
        records,
        schema=index["schema"],
        first=seg["first"],
        count=seg["count"],
        seen=seen,
    )
    return records


def _segment_records(
    fs: FileSystem, path: str, seg: Mapping[str, Any], cache: dict[str, Any] | None
) -> list[Any]:
    file = join(path, seg["file"])
    key = f"{seg['file']}\0{seg['checksum']}"
    if cache is not None and key in cache:
        return cache[key]
    check_file_inside(fs, real_root(fs, path), file, f"{join(path, MANIFEST)}: segment {file}")
    try:
        data = fs.read_bytes(file, 0, seg["nbytes"] + 1)
    except FileNotFoundError:
        raise _Vanished(file) from None
    if len(data) != seg["nbytes"] or blob_checksum(data) != seg["checksum"]:
        raise CorruptEpisodeError(
            f"{file}: manifest segment of {len(data)} bytes hashing to {blob_checksum(data)}, "
            f"the index {join(path, MANIFEST)} expects {seg['nbytes']} bytes hashing to "
            f"{seg['checksum']}; the segment is damaged or was replaced: restore it from a "
            "backup or re-convert the dataset"
        )
    lines = data.split(b"\n")
    if not lines[-1]:
        lines.pop()  # the last record's newline (or an empty segment)
    try:  # one parse of the whole segment; line by line only to name a bad line
        records: list[Any] = json.loads(b"[" + b",".join(lines) + b"]")
    except (UnicodeDecodeError, ValueError, RecursionError):
        records = []
    else:
        if len(records) == len(lines):  # else a line holds two values: named below
            if cache is not None:
                cache[key] = records
            return records
        records = []
    for n, line in enumerate(lines, 1):
        try:
            records.append(json.loads(line.decode("utf-8")))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise CorruptEpisodeError(
                f"{file}: line {n}: corrupt manifest segment JSON: {exc}"
            ) from None
    if cache is not None:
        cache[key] = records
    return records


def _assemble(
    fs: FileSystem, path: str, index: Mapping[str, Any], cache: dict[str, Any] | None
) -> dict[str, Any]:
    episodes: list[dict[str, Any]] = []
    quarantine: list[int] = []
    seen: dict[str, int] = {}
    for seg in index["segments"]:
        records = _checked_records(fs, path, index, seg, cache, seen)
        for r in records:
            if "episode" in r:
                episodes.append(dict(r))
            elif "update" in r:
                entry = episodes[r["update"]]
                entry["metadata"] = {**entry.get("metadata", {}), **r["metadata"]}
            else:
                quarantine = list(r["quarantine"])
    doc = {k: v for k, v in index.items() if k != "segments"}
    return {**doc, "episodes": episodes, "quarantine": sorted(set(quarantine))}


def load_document(fs: FileSystem, path: str, cache: dict[str, Any] | None = None) -> dict[str, Any]:
    """The whole manifest as one validated document: index fields, ``episodes``, ``quarantine``.

    ``cache`` (``{}`` kept by the caller) keeps parsed segments between calls: segments
    are immutable, so a refresh reads only the new ones. A version-1 manifest is
    returned as it is.

    Raises:
        EpisodeNotFoundError: no manifest.
        CorruptEpisodeError: a damaged index or segment (names the file, record, field).
        UnsupportedFormatVersionError: written by another format version.
    """
    index = read_index(fs, path)
    for _ in range(_RETRIES):
        if index["format_version"] == LEGACY_FORMAT_VERSION:
            return {**index, "quarantine": sorted(set(index.get("quarantine", [])))}
        try:
            doc = _assemble(fs, path, index, cache)
        except _Vanished as gone:
            again = read_index(fs, path)
            if again.get("generation") == index["generation"]:
                raise CorruptEpisodeError(
                    f"{join(path, MANIFEST)}: lists the manifest segment {gone}, which does not "
                    "exist; restore it from a backup or re-convert the dataset"
                ) from None
            index = again
            continue
        if cache is not None:
            listed = {f"{s['file']}\0{s['checksum']}" for s in index["segments"]}
            for key in [k for k in cache if k not in listed]:
                del cache[key]
        return doc
    raise CorruptEpisodeError(
        f"{join(path, MANIFEST)}: changed {_RETRIES} times while it was read; retry"
    )


# -- writing (the lock is held) ---------------------------------------------------------------
def segment_file(generation: int) -> str:
    """The relative path of the segment a commit of ``generation`` writes."""
    return f"{SEGMENTS_DIR}/segment_{generation:012d}.jsonl"


def _write_segment(
    fs: FileSystem,
    path: str,
    generation: int,
    records: Sequence[Any],
    first: int,
    count: int,
    level: int,
) -> dict[str, Any]:
    data = "".join(dumps_json(r) + "\n" for r in records).encode("utf-8")
    rel = segment_file(generation)
    directory = join(path, SEGMENTS_DIR)
    fs.makedirs(directory)
    root, local = real_root(fs, path), fs.local_path(directory)
    if root is not None and local is not None and outside(root, os.path.realpath(local)):
        raise CorruptEpisodeError(
            f"{directory}: resolves outside the dataset directory {root} (to "
            f"{os.path.realpath(local)}, through a symbolic link); manifest segments are "
            "written only inside it: replace the link with a directory"
        )
    fs.write_atomic(join(path, rel), data)
    return {
        "file": rel,
        "first": first,
        "count": count,
        "level": level,
        "nbytes": len(data),
        "checksum": blob_checksum(data),
    }


def _fold(records: Sequence[Any]) -> list[Any]:
    """One segment's records equivalent to ``records`` in order (updates applied)."""
    episodes: dict[int, dict[str, Any]] = {}
    updates: dict[int, dict[str, Any]] = {}
    quarantine = None
    for r in records:
        if "episode" in r:
            episodes[r["episode"]] = dict(r)
        elif "update" in r:
            j = r["update"]
            if j in episodes:
                entry = episodes[j]
                entry["metadata"] = {**entry.get("metadata", {}), **r["metadata"]}
            else:
                updates[j] = {**updates.get(j, {}), **r["metadata"]}
        else:
            quarantine = r
    out: list[Any] = list(episodes.values())
    out += [{"update": j, "metadata": m} for j, m in updates.items()]
    return out if quarantine is None else [*out, quarantine]


def _compact(
    fs: FileSystem, path: str, index: dict[str, Any], fanout: int, written: list[str]
) -> tuple[dict[str, Any], list[str]]:
    """Fold trailing runs of ``fanout`` same-level segments; returns (index, obsolete files)."""
    segments = list(index["segments"])
    generation = index["generation"]
    obsolete: list[str] = []
    while len(segments) >= fanout:
        run = segments[-fanout:]
        level = run[-1]["level"]
        if any(s["level"] != level for s in run):
            break
        records: list[Any] = []
        for seg in run:
            records += _checked_records(fs, path, index, seg, None, {})
        generation += 1
        count = sum(s["count"] for s in run)
        merged = _write_segment(
            fs, path, generation, _fold(records), run[0]["first"], count, level + 1
        )
        written.append(merged["file"])
        obsolete += [s["file"] for s in run]
        segments = [*segments[:-fanout], merged]
    return {**index, "generation": generation, "segments": segments}, obsolete


def commit(
    fs: FileSystem,
    path: str,
    index: Mapping[str, Any],
    records: Sequence[Any],
    *,
    count: int,
    schema: Mapping[str, Any] | None = None,
    level: int = 0,
    fanout: int = FANOUT,
) -> dict[str, Any]:
    """Commit ``records`` (``count`` new episodes first) as one segment; returns the new index.

    Writes the segment, folds segments if a level is full, then replaces the index;
    segments no longer listed are removed afterwards. On any error before the index is
    replaced, the segments written are removed and the dataset is as it was.
    """
    first = index["num_episodes"]
    generation = index["generation"] + 1
    written: list[str] = []
    try:
        seg = _write_segment(fs, path, generation, records, first, count, level)
        written.append(seg["file"])
        new = {
            **index,
            "schema": dict(schema) if schema else index["schema"],
            "generation": generation,
            "num_episodes": first + count,
            "segments": [*index["segments"], seg],
        }
        new, obsolete = _compact(fs, path, new, fanout, written)
        fs.write_atomic(join(path, MANIFEST), dumps_json(new).encode("utf-8"))
    except BaseException:
        for rel in written:
            fs.remove(join(path, rel))
        raise
    for rel in obsolete:
        fs.remove(join(path, rel))
    return new


def upgrade(fs: FileSystem, path: str, doc: Mapping[str, Any]) -> dict[str, Any]:
    """Rewrite a validated version-1 document ``doc`` as an index + one segment.

    The index replaces the old document in one atomic write, so readers see either the
    old layout or the new one. Returns the new index.
    """
    reserved = ("update", "quarantine")
    records: list[Any] = [
        {**{k: v for k, v in e.items() if k not in reserved}, "episode": i}
        for i, e in enumerate(doc["episodes"])
    ]
    if doc.get("quarantine"):
        records.append({"quarantine": sorted(set(doc["quarantine"]))})
    index = {
        "format": "knonik-dataset",
        "format_version": DATASET_FORMAT_VERSION,
        "preset": doc["preset"],
        **({"preset_config": doc["preset_config"]} if "preset_config" in doc else {}),
        "schema": doc["schema"],
        "generation": 0,
        "num_episodes": 0,
        "segments": [],
    }
    n = len(records)
    level = 0
    while FANOUT ** (level + 1) <= n:
        level += 1
    return commit(fs, path, index, records, count=len(doc["episodes"]), level=level)


def writable_index(fs: FileSystem, path: str) -> dict[str, Any]:
    """The current index for a commit, upgrading a version-1 manifest in place first."""
    index = read_index(fs, path)
    if index["format_version"] == LEGACY_FORMAT_VERSION:
        return upgrade(fs, path, index)
    return index


def remove_unlisted_segments(fs: FileSystem, path: str, index: Mapping[str, Any]) -> list[str]:
    """Remove segment files a crashed writer left unlisted; returns their relative paths."""
    directory = join(path, SEGMENTS_DIR)
    if index.get("format_version") != DATASET_FORMAT_VERSION or not fs.exists(directory):
        return []
    listed = {posixpath.normpath(s["file"]) for s in index["segments"]}
    removed = []
    for name in fs.listdir(directory):
        rel = f"{SEGMENTS_DIR}/{name}"
        if SEGMENT_NAME.fullmatch(name) and rel not in listed:
            fs.remove(join(path, rel))
            removed.append(rel)
    return removed
