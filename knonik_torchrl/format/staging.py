"""Staged steps of unfinished trajectories: bounded in RAM, durable on disk.

A TorchRL collector hands out batches that rarely end on an episode boundary, so the
steps of a trajectory still running are *staged* until its last step arrives. Every
staged chunk is appended to the trajectory's own staging file in the dataset directory
(``staging/traj-<writer>-<uuid>.knks``) and fsynced before :meth:`StagingArea.stage`
returns, so a crash loses nothing a caller was told is stored. Each writer holds an
exclusive lock on its own ``staging/writer-<writer>.lock`` while it lives, so a writer
that starts beside a running one recovers only the files of writers that are gone (it
takes their locks: two new writers never adopt the same files). RAM holds copies of staged chunks
only up to ``ram_bytes`` (the largest trajectories are dropped from RAM first and read
back from their file when they end), so staged bytes in RAM stay bounded however long
the trajectories run.

A staging file is a sequence of records::

    b"KNKS" | u32 header length | u32 CRC-32 of the header | JSON header | payload

The header names the trajectory (``traj``), its ``uuid``, whether this chunk ends it
(``end``), and per key its dtype, shape, byte length and CRC-32 (payload order). A torn
last record (a crash during the write that never returned) is cut off on recovery; any
other damage is an error naming the file and the record.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import stat
import struct
import time
import uuid as uuidlib
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from knonik_torchrl.errors import CorruptEpisodeError, SchemaMismatchError
from knonik_torchrl.format.episode import loads_json
from knonik_torchrl.format.spec import SUPPORTED_DTYPES, as_index

__all__ = [
    "STAGING_DIR",
    "StagedTrajectory",
    "StagingArea",
    "check_staging_dir",
    "read_records",
    "staged_summary",
    "staging_problems",
]

#: Directory (inside the dataset) holding the staging files.
STAGING_DIR = "staging"
_MAGIC = b"KNKS"
_PREFIX = struct.Struct("<4sII")
_MAX_HEADER = 1 << 20
_SUFFIX = ".knks"
_LOCK_SUFFIX = ".lock"


def _writer_of(name: str) -> str | None:
    """The writer id in a staging file name ``traj-<writer>-<uuid>.knks`` (``None`` for
    the ``traj-<uuid>.knks`` files of writers that held no lock)."""
    parts = name[len("traj-") : -len(_SUFFIX)].split("-")
    return parts[0] if len(parts) == 2 else None


@dataclass
class StagedTrajectory:
    """One unfinished trajectory: its steps so far (in RAM, or only in its file)."""

    key: Any  # the caller's trajectory identity (JSON-able: int, str or list)
    uuid: str
    file: str
    steps: int = 0
    chunks: list[dict[str, np.ndarray]] | None = field(default_factory=list)
    nbytes: int = 0  # bytes of ``chunks`` (0 once spilled)
    ended: bool = False

    @property
    def in_ram(self) -> bool:
        return self.chunks is not None


def _record(traj: StagedTrajectory, arrays: Mapping[str, np.ndarray], end: bool) -> bytes:
    entries = []
    payload = []
    for key, value in arrays.items():
        data = np.ascontiguousarray(value).tobytes()
        entries.append(
            {"key": key, "dtype": value.dtype.name, "shape": list(value.shape),
             "nbytes": len(data), "crc32": zlib.crc32(data)}
        )  # fmt: skip
        payload.append(data)
    header = json.dumps(
        {"traj": traj.key, "uuid": traj.uuid, "end": bool(end), "arrays": entries},
        separators=(",", ":"),
    ).encode()
    return _PREFIX.pack(_MAGIC, len(header), zlib.crc32(header)) + header + b"".join(payload)


def _traj_key(value: Any) -> Any:
    """A staged trajectory key as the writer used it: an int, a str, or (JSON lists) a
    tuple of those, nested."""
    if isinstance(value, list):
        return tuple(_traj_key(v) for v in value)
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise TypeError(f"trajectory key {value!r} is not an int, a str or a list of them")
    return value


def _count(value: Any, what: str) -> int:
    """A JSON integer field (bools and floats refused)."""
    try:
        return as_index(value)
    except TypeError:
        raise TypeError(f"{what} {value!r} is not an integer") from None


def _check_entry(entry: Any) -> None:
    if not isinstance(entry, dict):
        raise TypeError(f"array entry {entry!r} is not an object")
    key, dtype = entry["key"], entry["dtype"]
    if not isinstance(key, str):
        raise TypeError(f"key {key!r} is not a string")
    if not isinstance(dtype, str) or dtype not in SUPPORTED_DTYPES:
        raise ValueError(f"key {key!r}: dtype {dtype!r} is not supported")
    if not isinstance(entry["shape"], list):
        raise TypeError(f"key {key!r}: shape {entry['shape']!r} is not a list")
    shape = [_count(v, f"key {key!r}: shape entry") for v in entry["shape"]]
    if any(v < 0 for v in shape) or not shape:
        raise ValueError(f"key {key!r}: shape {shape} is not a (steps, ...) shape")
    want = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if _count(entry["nbytes"], f"key {key!r}: nbytes") != want:
        raise ValueError(f"key {key!r}: {entry['nbytes']} bytes for {shape}")
    _count(entry["crc32"], f"key {key!r}: crc32")


def _parse_header(file: str, raw: bytes, n: int) -> dict[str, Any]:
    try:
        header = loads_json(raw)
        if not isinstance(header, dict):
            raise TypeError("the header is not an object")
        arrays = header["arrays"]
        if not isinstance(arrays, list) or not isinstance(header["end"], bool):
            raise TypeError("'arrays' must be a list and 'end' a boolean")
        header["traj"] = _traj_key(header["traj"])
        if not isinstance(header["uuid"], str):
            raise TypeError(f"uuid {header['uuid']!r} is not a string")
        for entry in arrays:
            _check_entry(entry)
        if len({e["key"] for e in arrays}) != len(arrays):
            raise ValueError("a key is listed twice")
    except (ValueError, TypeError, KeyError, RecursionError) as exc:
        what = f"{type(exc).__name__}: {exc}" if isinstance(exc, KeyError) else str(exc)
        raise CorruptEpisodeError(
            f"{file}: staging record {n}: bad header ({what}); the file is damaged: move it "
            "out of the staging directory to open the dataset without it."
        ) from None
    return header


def _open_regular(file: str, flags: int = os.O_RDONLY) -> int:
    """A descriptor of ``file``, a regular file that is no symbolic link (a FIFO or a
    device would block or never end; a link may point outside the dataset)."""
    try:
        fd = os.open(file, flags | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        kind = "a symbolic link" if os.path.islink(file) else f"unreadable ({exc})"
        raise CorruptEpisodeError(
            f"{file}: the staging file is {kind}; staging files are regular files inside "
            "the dataset: move it out of the staging directory."
        ) from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise CorruptEpisodeError(
            f"{file}: the staging file is not a regular file (mode {stat.filemode(mode)}); "
            "move it out of the staging directory."
        )
    return fd


def _free(path: str) -> bool:
    """Whether nobody holds the flock on the (regular) file ``path``; the lock is taken
    and released at once, so a live writer keeps its own."""
    try:
        fd = _open_regular(path)
    except CorruptEpisodeError:  # a link or no regular file: not a lock to take
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    finally:
        os.close(fd)
    return True


def check_staging_dir(root: str) -> str:
    """``root/staging``, refused when it is a symbolic link or not a directory (its files
    would be read, truncated and written outside the dataset)."""
    folder = os.path.join(root, STAGING_DIR)
    if os.path.islink(folder) or (os.path.lexists(folder) and not os.path.isdir(folder)):
        raise CorruptEpisodeError(
            f"{folder}: the staging directory is "
            f"{'a symbolic link' if os.path.islink(folder) else 'not a directory'}; it must "
            "be a directory inside the dataset: replace it with one."
        )
    return folder


def read_records(file: str) -> Iterator[tuple[dict[str, Any], dict[str, np.ndarray], int]]:
    """The records of a staging file as ``(header, arrays, end offset)``.

    Stops at a torn last record (fewer bytes than its header promises); a damaged
    record anywhere else raises :class:`CorruptEpisodeError`.
    """
    with os.fdopen(_open_regular(file), "rb") as f:
        data = f.read()
    pos = n = 0
    while pos < len(data):
        if len(data) - pos < _PREFIX.size:
            return
        magic, hlen, hcrc = _PREFIX.unpack_from(data, pos)
        if magic != _MAGIC or hlen > _MAX_HEADER:
            raise CorruptEpisodeError(
                f"{file}: staging record {n} at byte {pos}: bad magic or header length "
                f"{hlen}; move the file out of the staging directory."
            )
        start = pos + _PREFIX.size
        if len(data) < start + hlen:
            return
        raw = data[start : start + hlen]
        if zlib.crc32(raw) != hcrc:
            if len(data) == start + hlen:
                return  # torn while writing the header
            raise CorruptEpisodeError(f"{file}: staging record {n}: header CRC-32 mismatch.")
        header = _parse_header(file, raw, n)
        pos = start + hlen
        total = sum(int(e["nbytes"]) for e in header["arrays"])
        if len(data) < pos + total:
            return
        arrays = {}
        for entry in header["arrays"]:
            chunk = data[pos : pos + int(entry["nbytes"])]
            if zlib.crc32(chunk) != int(entry["crc32"]):
                raise CorruptEpisodeError(
                    f"{file}: staging record {n}, key {entry['key']!r}: CRC-32 mismatch."
                )
            arrays[entry["key"]] = (
                np.frombuffer(chunk, dtype=entry["dtype"]).reshape(entry["shape"]).copy()
            )
            pos += int(entry["nbytes"])
        yield header, arrays, pos
        n += 1


def _staging_files(root: str) -> list[str]:
    """The staging files of the dataset ``root`` (none without a staging directory).

    Raises:
        CorruptEpisodeError: ``staging/`` is a symbolic link or not a directory.
    """
    folder = check_staging_dir(root)
    if not os.path.isdir(folder):
        return []
    return [os.path.join(folder, n) for n in sorted(os.listdir(folder))
            if n.startswith("traj-") and n.endswith(_SUFFIX)]  # fmt: skip


def _summarise_file(file: str, out: dict[str, Any]) -> None:
    with os.fdopen(_open_regular(file), "rb") as f:
        out["trajectories"] += 1
        out["nbytes"] += os.fstat(f.fileno()).st_size
        n = 0
        while len(prefix := f.read(_PREFIX.size)) == _PREFIX.size:
            magic, hlen, _ = _PREFIX.unpack(prefix)
            if magic != _MAGIC or hlen > _MAX_HEADER:
                break
            raw = f.read(hlen)
            if len(raw) < hlen:
                break
            header = _parse_header(file, raw, n)
            f.seek(sum(int(e["nbytes"]) for e in header["arrays"]), os.SEEK_CUR)
            arrays = header["arrays"]
            out["steps"] += int(arrays[0]["shape"][0]) if arrays else 0
            n += 1


def staged_summary(root: str) -> dict[str, Any]:
    """Staging files of the dataset ``root``: trajectories, steps and file bytes (from the
    record headers; payloads are skipped, not checked), and ``damaged``: the errors of
    the files (or the directory) that cannot be read, each naming its file."""
    out: dict[str, Any] = {"trajectories": 0, "steps": 0, "nbytes": 0, "damaged": []}
    try:
        files = _staging_files(root)
    except CorruptEpisodeError as exc:
        out["damaged"].append(str(exc))
        return out
    for file in files:
        try:
            _summarise_file(file, out)
        except CorruptEpisodeError as exc:
            out["damaged"].append(str(exc))
    return out


def staging_problems(root: str) -> list[str]:
    """Every record of every staging file of ``root`` read and checked (payload CRC-32s
    included; a torn last record is a crash's, not damage): the errors, naming files."""
    try:
        files = _staging_files(root)
    except CorruptEpisodeError as exc:
        return [str(exc)]
    problems = []
    for file in files:
        try:
            for _ in read_records(file):
                pass
        except CorruptEpisodeError as exc:
            problems.append(str(exc))
    return problems


class StagingArea:
    """The staged steps of a writable dataset's unfinished trajectories.

    Args:
        root: the dataset directory (staging files go to ``root/staging``).

    Keyword Args:
        ram_bytes: at most this many staged bytes are kept in RAM; beyond it the
            largest trajectories are read back from their files when they end.
        durable: fsync each staging file (and the directory when a file is created)
            before :meth:`stage` returns.
    """

    def __init__(self, root: str, *, ram_bytes: int = 256 << 20, durable: bool = True) -> None:
        if ram_bytes < 0:
            raise ValueError(f"staging ram_bytes must be >= 0, got {ram_bytes}")
        self.root = root
        self.dir = os.path.join(root, STAGING_DIR)
        self.ram_bytes = int(ram_bytes)
        self.durable = durable
        self.open: dict[Any, StagedTrajectory] = {}
        self._schema: dict[str, tuple[str, tuple[int, ...]]] | None = None
        self.writer = uuidlib.uuid4().hex
        self._locks: dict[str, int] = {}  # writer id -> descriptor holding its lock
        #: open trajectories :meth:`recover` found continued by a newer file (same key)
        self.superseded: list[StagedTrajectory] = []

    # ---------------------------------------------------------------- writer locks
    def _lock_file(self, writer: str) -> str:
        return os.path.join(self.dir, f"writer-{writer}{_LOCK_SUFFIX}")

    def _hold(self, writer: str) -> bool:
        """Take ``writer``'s lock (this area's own, or a gone writer's); False while
        another live writer holds it."""
        if writer in self._locks:
            return True
        check_staging_dir(self.root)
        os.makedirs(self.dir, exist_ok=True)
        if writer == self.writer:  # created locked, then renamed: nobody sees it unlocked
            tmp = self._lock_file(writer) + ".tmp"
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
            fcntl.flock(fd, fcntl.LOCK_EX)
            os.replace(tmp, self._lock_file(writer))
        else:
            try:  # a missing lock (files copied without it): the first to create it owns it
                fd = os.open(self._lock_file(writer),
                             os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o666)
            except OSError:
                return False
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                return False
        self._locks[writer] = fd
        return True

    def close(self) -> None:
        """Release the writer locks this area holds (its own and adopted ones); a lock
        whose writer has no staging file left is removed."""
        names = os.listdir(self.dir) if os.path.isdir(self.dir) else []
        left = {_writer_of(n) for n in names if n.startswith("traj-") and n.endswith(_SUFFIX)}
        for writer, fd in self._locks.items():
            if writer not in left:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(self._lock_file(writer))
            os.close(fd)  # releases the lock
        self._locks.clear()

    # ---------------------------------------------------------------- state
    @property
    def nbytes(self) -> int:
        """Staged bytes held in RAM (at most ``ram_bytes``)."""
        return sum(t.nbytes for t in self.open.values())

    @property
    def steps(self) -> int:
        """Steps of the open trajectories (in RAM or only on disk)."""
        return sum(t.steps for t in self.open.values())

    def set_schema(self, schema: Mapping[str, tuple[str, tuple[int, ...]]] | None) -> None:
        """The dataset's ``{key: (dtype, step shape)}``; staged chunks must match it."""
        self._schema = None if schema is None else dict(schema)

    def check(self, arrays: Mapping[str, np.ndarray], *, where: str) -> None:
        """Refuse a chunk whose keys, dtypes or step shapes differ from the schema (the
        first chunk staged or committed fixes it)."""
        got = {k: (v.dtype.name, tuple(v.shape[1:])) for k, v in arrays.items()}
        if self._schema is None:
            self._schema = got
            return
        if set(got) != set(self._schema):
            raise SchemaMismatchError(
                f"{where}: extend() got keys that differ from the dataset's: missing "
                f"{sorted(set(self._schema) - set(got))}, unexpected "
                f"{sorted(set(got) - set(self._schema))}; nothing of this batch was stored."
            )
        for key, spec in got.items():
            if spec != self._schema[key]:
                raise SchemaMismatchError(
                    f"{where}: key {key!r}: expected dtype {self._schema[key][0]} with step "
                    f"shape {self._schema[key][1]}, got dtype {spec[0]} with step shape "
                    f"{spec[1]}; nothing of this batch was stored."
                )

    # ---------------------------------------------------------------- writes
    def _new(self, key: Any) -> StagedTrajectory:
        self._hold(self.writer)
        uid = uuidlib.uuid4().hex
        name = f"traj-{self.writer}-{uid}{_SUFFIX}"
        traj = StagedTrajectory(key, uid, os.path.join(self.dir, name))
        self.open[key] = traj
        return traj

    def stage(
        self, items: Iterable[tuple[Any, dict[str, np.ndarray], bool]]
    ) -> list[StagedTrajectory]:
        """Append chunks ``(trajectory key, arrays, ends it)`` in order; returns the
        trajectories that ended (no longer open), in the order they ended.

        Every chunk is on disk (fsynced when ``durable``) before this returns.
        """
        ended: list[StagedTrajectory] = []
        touched: dict[str, int] = {}
        created = False
        try:
            for key, arrays, end in items:
                traj = self.open.get(key)
                if traj is None:
                    traj = self._new(key)
                    created = True
                fd = touched.get(traj.file)
                if fd is None:
                    fd = touched[traj.file] = os.open(
                        traj.file, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_NOFOLLOW, 0o666
                    )
                os.write(fd, _record(traj, arrays, end))
                traj.steps += len(next(iter(arrays.values())))
                if traj.chunks is not None:  # copies: the caller may reuse its buffers
                    traj.chunks.append({k: np.array(a, copy=True) for k, a in arrays.items()})
                    traj.nbytes += sum(int(a.nbytes) for a in arrays.values())
                if end:
                    traj.ended = True
                    del self.open[key]
                    ended.append(traj)
            if self.durable:
                for fd in touched.values():
                    os.fsync(fd)
        finally:
            for fd in touched.values():
                os.close(fd)
        if created and self.durable:
            self._fsync_dir()
        self._spill()
        return ended

    def _fsync_dir(self) -> None:
        fd = os.open(self.dir, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _spill(self) -> None:
        """Drop the largest trajectories' RAM copies until RAM holds <= ``ram_bytes``."""
        total = self.nbytes
        for traj in sorted(self.open.values(), key=lambda t: -t.nbytes):
            if total <= self.ram_bytes:
                break
            total -= traj.nbytes
            traj.chunks, traj.nbytes = None, 0

    # ---------------------------------------------------------------- reads
    @staticmethod
    def arrays_of(traj: StagedTrajectory) -> dict[str, np.ndarray]:
        """The trajectory's steps, concatenated (from RAM, or read back from its file)."""
        if traj.chunks is not None:
            chunks = traj.chunks
        else:
            chunks = [arrays for _, arrays, _ in read_records(traj.file)]
        if not chunks:
            return {}
        if len(chunks) == 1:
            return dict(chunks[0])
        return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}

    def discard(self, traj: StagedTrajectory) -> None:
        """Remove a trajectory's staging file (after its episode is committed)."""
        with contextlib.suppress(FileNotFoundError):
            os.remove(traj.file)

    def close_open(self) -> list[StagedTrajectory]:
        """Hand out every open trajectory (to commit as truncated) and forget them."""
        out = list(self.open.values())
        self.open.clear()
        return out

    # -------------------------------------------------------------- recovery
    def recover(self) -> list[StagedTrajectory]:
        """Load the staging files that writers which are gone left (a running writer's
        files, whose lock it holds, are its own; this area takes the others' locks).

        Torn last records are cut off (the file is truncated to its last whole record).
        Open trajectories become :attr:`open` again (later chunks with the same key
        continue them); the ended ones are returned, oldest file first, for the caller
        to commit (or discard, if their episode was committed before the crash).

        Keys are unique within one writer only, so files of writers that are gone may
        hold open trajectories of the same key: the newest file's continues, and the
        older ones go to :attr:`superseded` (the caller ends them, as truncated). Lock
        files of writers that are gone and left no staging file are removed.
        """
        self.superseded = []
        if not os.path.isdir(check_staging_dir(self.root)):
            return []
        ended: list[StagedTrajectory] = []
        names = sorted(
            (n for n in os.listdir(self.dir) if n.startswith("traj-") and n.endswith(_SUFFIX)),
            key=lambda n: os.lstat(os.path.join(self.dir, n)).st_mtime_ns,
        )
        for name in names:
            writer = _writer_of(name)
            if writer is not None and not self._hold(writer):
                continue  # a live writer's trajectory
            if not os.path.lexists(os.path.join(self.dir, name)):
                continue  # committed and removed by its writer meanwhile
            traj = self._load(os.path.join(self.dir, name))
            if traj is None:
                continue
            if traj.ended:
                ended.append(traj)
            else:
                older = self.open.get(traj.key)
                if older is not None:  # files sorted oldest first: this one continues
                    self.superseded.append(older)
                self.open[traj.key] = traj
        self._reap_locks({_writer_of(n) for n in names})
        self._spill()
        return ended

    def _reap_locks(self, staging: set[str | None]) -> None:
        """Remove the lock files of gone writers (their lock is free) that left no
        staging file, and their ``.tmp`` files older than a minute (a writer killed
        between creating its lock and renaming it into place)."""
        for name in os.listdir(self.dir):
            if not name.startswith("writer-"):
                continue
            path = os.path.join(self.dir, name)
            if name.endswith(_LOCK_SUFFIX + ".tmp"):
                with contextlib.suppress(OSError):
                    if os.lstat(path).st_mtime < time.time() - 60 and _free(path):
                        os.remove(path)
                continue
            writer = name[len("writer-") : -len(_LOCK_SUFFIX)]
            if not name.endswith(_LOCK_SUFFIX) or writer in staging or writer in self._locks:
                continue
            with contextlib.suppress(OSError):
                if _free(path):
                    os.remove(path)

    def _load(self, file: str) -> StagedTrajectory | None:
        traj = None
        good = 0
        for header, arrays, end in read_records(file):
            if traj is None:
                traj = StagedTrajectory(header["traj"], header["uuid"], file)
            self.check(arrays, where=file)
            assert traj.chunks is not None
            traj.chunks.append(arrays)
            traj.nbytes += sum(int(a.nbytes) for a in arrays.values())
            traj.steps += len(next(iter(arrays.values())))
            traj.ended = bool(header["end"])
            good = end
        fd = _open_regular(file, os.O_RDWR)
        try:
            if os.fstat(fd).st_size != good:
                os.ftruncate(fd, good)  # cut the torn record the crashed writer left
        finally:
            os.close(fd)
        if traj is None:
            os.remove(file)
        return traj
