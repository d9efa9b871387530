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

Object stores have no locks. There every commit claims its generation instead: the
first segment it writes (``segment_<generation>``) is created with a conditional write
that fails if the object exists (``exclusive=True``: ``FileSystem.write_new``, S3's
``If-None-Match: *``), and a writer that loses raises :class:`CommitConflict`, re-reads
the index and tries the next generation (:mod:`knonik_torchrl.format.dataset` drives
the retries). Only the claim's winner writes the index of that generation, so two
appenders never lose each other's episodes; the segments a compaction writes after a
won claim are the winner's alone and are written plainly.

Lock convention: the functions that write expect the dataset's lock held
(:mod:`knonik_torchrl.format.dataset` takes it), or, on a store without locks,
``exclusive=True``.
"""

from __future__ import annotations

import contextlib
import os
import posixpath
import re
import stat
import time
from collections.abc import Mapping, Sequence
from typing import Any

from knonik_torchrl.errors import CorruptEpisodeError, EpisodeNotFoundError
from knonik_torchrl.format.episode import blob_checksum, dumps_json, loads_json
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
    "CommitConflict",
    "commit",
    "document_at",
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


class CommitConflict(Exception):
    """Another writer created the segment that claims this commit's generation first."""

    def __init__(self, file: str, generation: int) -> None:
        super().__init__(file)
        self.file = file  # relative to the dataset
        self.generation = generation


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
    missing = (
        f"{path}: no {MANIFEST}; expected a Knonik dataset directory (create one with DatasetWriter)"  # noqa: E501
    )
    if fs.local_path(file) is not None and not fs.exists(file):
        raise EpisodeNotFoundError(missing)
    check_file_inside(fs, real_root(fs, path), file, file)
    try:  # on an object store: one GET, no existence check first
        raw = fs.read_bytes(file)
    except FileNotFoundError:
        raise EpisodeNotFoundError(missing) from None
    try:
        obj = loads_json(raw.decode("utf-8"))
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
    fetched: Mapping[str, bytes] | None = None,
) -> list[Any]:
    """The records of segment ``seg``, validated against the index's schema and range."""
    records = _segment_records(fs, path, seg, cache, fetched)
    validate_segment(
        join(path, seg["file"]),
        records,
        schema=index["schema"],
        first=seg["first"],
        count=seg["count"],
        seen=seen,
    )
    return records


def _segment_key(seg: Mapping[str, Any]) -> str:
    return f"{seg['file']}\0{seg['checksum']}"


def _prefetch_segments(
    fs: FileSystem, path: str, index: Mapping[str, Any], cache: dict[str, Any] | None
) -> dict[str, bytes]:
    """The bytes of the listed segments not in ``cache``, read at once (object stores:
    concurrent requests instead of one round trip each); ``{}`` on local disks, or if
    one vanished meanwhile (the reads one by one then report it)."""
    todo = [s for s in index["segments"] if cache is None or _segment_key(s) not in cache]
    if len(todo) < 2 or fs.local_path(path) is not None:
        return {}
    try:
        data = fs.read_ranges([(join(path, s["file"]), 0, s["nbytes"] + 1) for s in todo])
    except FileNotFoundError:
        return {}
    return {_segment_key(s): d for s, d in zip(todo, data, strict=True)}


def _segment_records(
    fs: FileSystem,
    path: str,
    seg: Mapping[str, Any],
    cache: dict[str, Any] | None,
    fetched: Mapping[str, bytes] | None = None,
) -> list[Any]:
    file = join(path, seg["file"])
    key = _segment_key(seg)
    if cache is not None and key in cache:
        return cache[key]
    check_file_inside(fs, real_root(fs, path), file, f"{join(path, MANIFEST)}: segment {file}")
    try:
        if fetched and key in fetched:
            data = fetched[key]
        else:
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
        records: list[Any] = loads_json(b"[" + b",".join(lines) + b"]")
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
            records.append(loads_json(line.decode("utf-8")))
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
    fetched = _prefetch_segments(fs, path, index, cache)
    for seg in index["segments"]:
        records = _checked_records(fs, path, index, seg, cache, seen, fetched)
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


def _missing_segment(path: str, gone: _Vanished) -> CorruptEpisodeError:
    return CorruptEpisodeError(
        f"{join(path, MANIFEST)}: lists the manifest segment {gone}, which does not exist; "
        "restore it from a backup or re-convert the dataset"
    )


def _keep_listed(cache: dict[str, Any] | None, index: Mapping[str, Any]) -> None:
    """Drop from a segment cache the segments ``index`` no longer lists."""
    if cache is not None:
        listed = {_segment_key(s) for s in index["segments"]}
        for key in [k for k in cache if k not in listed]:
            del cache[key]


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
                raise _missing_segment(path, gone) from None
            index = again
            continue
        _keep_listed(cache, index)
        return doc
    raise CorruptEpisodeError(
        f"{join(path, MANIFEST)}: changed {_RETRIES} times while it was read; retry"
    )


def document_at(
    fs: FileSystem, path: str, index: Mapping[str, Any], cache: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The document of exactly ``index``: what a commit on ``index`` changes.

    For a read-modify-write (a quarantine list computed from the current one): read
    with the lock held, or, without a lock, once per claim attempt on the index that
    attempt commits on, so the records are computed from the state they replace.

    Raises:
        CommitConflict: a listed segment vanished: another writer compacted it, so the
            index has moved on and the attempt must be retried on the new one.
        CorruptEpisodeError: a listed segment is missing while the index stands.
    """
    try:
        doc = _assemble(fs, path, index, cache)
    except _Vanished as gone:
        generation = int(index["generation"])
        if read_index(fs, path).get("generation") == generation:
            raise _missing_segment(path, gone) from None
        raise CommitConflict(segment_file(generation + 1), generation + 1) from None
    _keep_listed(cache, index)
    return doc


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
    exclusive: bool = False,
) -> dict[str, Any]:
    """Write one segment; ``exclusive``: create it only if absent (the commit's claim),
    raising :class:`CommitConflict` when another writer holds the generation."""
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
    if exclusive:
        try:
            fs.write_new(join(path, rel), data)
        except FileExistsError:
            raise CommitConflict(rel, generation) from None
    else:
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


def _index_is(fs: FileSystem, path: str, new: Mapping[str, Any]) -> bool | None:
    """Whether the index now on the store is ``new`` (``None``: it cannot be read)."""
    try:
        current = read_index(fs, path)
    except Exception:  # noqa: BLE001 - any failure to read back: the outcome is unknown
        return None
    return current.get("generation") == new["generation"] and (
        current.get("segments") == new["segments"])


def _mark_unknown(exc: BaseException, path: str, landed: bool | None) -> None:
    """Mark ``exc`` as raised with the commit's files kept (see :func:`outcome_unknown`)."""
    exc.knonik_commit_unknown = True  # type: ignore[attr-defined]
    if landed:
        exc.add_note(f"{path}: the commit landed before the interruption")
        return
    exc.add_note(
        f"{path}: the manifest index write failed and the index cannot be read back, so "
        "whether this commit landed is unknown; nothing it wrote was removed. Reopen the "
        "dataset to see (files it does not list are removed by later writers)"
    )


def outcome_unknown(exc: BaseException) -> bool:
    """Whether ``exc`` (raised by :func:`commit`, or an error raised from it) left the
    commit's outcome unknown: its files were kept, since the index may list them."""
    cause: BaseException | None = exc
    while cause is not None:
        if getattr(cause, "knonik_commit_unknown", False):
            return True
        cause = cause.__cause__
    return False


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
    exclusive: bool = False,
) -> dict[str, Any]:
    """Commit ``records`` (``count`` new episodes first) as one segment; returns the new index.

    Writes the segment, folds segments if a level is full, then replaces the index;
    segments no longer listed are removed afterwards (a failure to remove one leaves
    it for the next writer: the commit stands). On any error before the index is
    replaced, the segments written are removed and the dataset is as it was.

    Keyword Args:
        exclusive: claim the generation with a conditional create of its segment (no
            lock held, object stores); raises :class:`CommitConflict` if another writer
            claimed it, having written nothing.
    """
    first = index["num_episodes"]
    generation = index["generation"] + 1
    written: list[str] = []
    try:
        seg = _write_segment(
            fs, path, generation, records, first, count, level, exclusive=exclusive
        )
        written.append(seg["file"])
        new = {
            **index,
            "schema": dict(schema) if schema else index["schema"],
            "generation": generation,
            "num_episodes": first + count,
            "segments": [*index["segments"], seg],
        }
        try:
            new, obsolete = _compact(fs, path, new, fanout, written)
        except _Vanished:
            if not exclusive:
                raise
            # another writer folded (and removed) these segments after this one read the
            # index, freeing the claim it had made: the claim is lost, read again
            raise CommitConflict(seg["file"], generation) from None
        try:
            fs.write_atomic(join(path, MANIFEST), dumps_json(new).encode("utf-8"))
        except BaseException as exc:
            landed = _index_is(fs, path, new)
            if landed is False:
                raise
            written.clear()  # listed now, or maybe: nothing is removed
            if landed is None or not isinstance(exc, Exception):  # unknown, or Ctrl-C
                _mark_unknown(exc, path, landed)
                raise
            # it landed although the client reported an error: the commit stands
    except BaseException:
        for rel in written:
            fs.remove(join(path, rel))
        raise
    for rel in obsolete:
        with contextlib.suppress(Exception):  # committed already; the next writer removes it
            fs.remove(join(path, rel))
    return new


def upgrade(
    fs: FileSystem, path: str, doc: Mapping[str, Any], *, exclusive: bool = False
) -> dict[str, Any]:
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
    return commit(
        fs, path, index, records, count=len(doc["episodes"]), level=level, exclusive=exclusive
    )


def writable_index(fs: FileSystem, path: str, *, exclusive: bool = False) -> dict[str, Any]:
    """The current index for a commit, upgrading a version-1 manifest in place first.

    ``exclusive`` (no lock, object stores): the upgrade claims its generation like any
    commit; if another writer upgraded meanwhile, its index is returned.
    """
    index = read_index(fs, path)
    if index["format_version"] == LEGACY_FORMAT_VERSION:
        try:
            return upgrade(fs, path, index, exclusive=exclusive)
        except CommitConflict:
            return read_index(fs, path)  # a concurrent writer's upgrade won
    return index


def segment_generation(name: str) -> int:
    """The generation in a segment's file name (``segment_000000000012.jsonl`` -> 12)."""
    return int(name.split("_", 1)[1].split(".", 1)[0])


def remove_unlisted_segments(
    fs: FileSystem, path: str, index: Mapping[str, Any], *, claims_older_than: float | None = None
) -> list[str]:
    """Remove segment files a crashed writer left unlisted; returns their relative paths.

    ``claims_older_than`` (seconds; object stores, where no lock keeps other writers
    out): a segment of a generation after the index's may be a live writer's claim,
    about to be listed, so it is removed only once it is older than that.
    """
    directory = join(path, SEGMENTS_DIR)
    if index.get("format_version") != DATASET_FORMAT_VERSION or not fs.exists(directory):
        return []
    listed = {posixpath.normpath(s["file"]) for s in index["segments"]}
    removed = []
    for name in fs.listdir(directory):
        rel = f"{SEGMENTS_DIR}/{name}"
        if not SEGMENT_NAME.fullmatch(name) or rel in listed:
            continue
        if claims_older_than is not None and segment_generation(name) > index["generation"]:
            if not claim_is_stale(fs, join(path, rel), claims_older_than):
                continue
        fs.remove(join(path, rel))
        removed.append(rel)
    return removed


def claim_is_stale(fs: FileSystem, file: str, older_than: float) -> bool:
    """Whether the segment ``file`` was last modified more than ``older_than`` seconds ago
    (unknown times count as stale; a vanished file too: nothing is left to wait for)."""
    try:
        when = fs.modified(file)
    except FileNotFoundError:
        return True
    return when is None or time.time() - when > older_than
