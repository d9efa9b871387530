"""The one interface through which the library touches files.

Everything that reads or writes datasets goes through a :class:`FileSystem`, so that
datasets on object stores are one more implementation, not a redesign of the format,
storage or converter: :func:`get_filesystem` gives local paths (and ``file://`` URLs)
:class:`LocalFileSystem` and every other fsspec URL (``s3://``, ``gs://``, ``az://``,
``memory://``...) a :class:`~knonik_torchrl.format.remote.FsspecFileSystem` built from
``storage_options``.

Local paths use :class:`LocalFileSystem`. Writes are atomic: data goes to a temporary
file in the same directory, is fsynced, then renamed over the target, so a crash never
leaves a half-written file visible under its final name. :func:`open_atomic` and
:func:`write_atomic` are that one mechanism for every file the package writes whole
(manifests, episodes, checkpoints, study JSON). Temporary files are named
``.<target>.<pid>.<random>.tmp`` (:data:`TEMP_NAME`) so that a later writer can tell a
crashed writer's leftovers (:func:`remove_stale_temps`), and are created with mode
``0o666`` filtered by the process umask, like any file ``open()`` creates.
"""

from __future__ import annotations

import errno
import os
import re
import reprlib
import secrets
import stat
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any, Protocol, runtime_checkable

from knonik_torchrl.errors import DiskFullError, EpisodeNotFoundError, StorageURLError

__all__ = [
    "DISK_FULL_ERRNOS",
    "TEMP_NAME",
    "FileSystem",
    "LocalFileSystem",
    "Range",
    "check_storage_options",
    "create_temp",
    "get_filesystem",
    "is_url",
    "join",
    "open_atomic",
    "remove_stale_temps",
    "write_atomic",
]

#: ``errno`` values meaning the disk, or the user's quota on it, is full.
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})

#: Names of the temporary files :func:`create_temp` makes: ``.<target>.<pid>.<hex>.tmp``;
#: older versions made ``.<target>.<8 characters>.tmp`` (``tempfile.mkstemp``), no pid.
TEMP_NAME = re.compile(
    r"^\.(?P<target>.+)\.(?:(?P<pid>[0-9]{1,10})\.[0-9a-f]{12}|[a-z0-9_]{8})\.tmp$"
)

_MODE = 0o666  # filtered by the umask (and default ACLs) in the kernel, as open() does

#: One read request: ``(path, offset, length)``; ``length=None`` reads to the end.
Range = tuple[str, int, int | None]


@runtime_checkable
class FileSystem(Protocol):
    """What the library needs from a storage backend."""

    def read_bytes(self, path: str, offset: int = 0, length: int | None = None) -> bytes:
        """Read ``length`` bytes from ``offset`` (all of the rest when ``None``)."""

    def read_ranges(self, ranges: Sequence[Range]) -> list[bytes]:
        """Read several ``(path, offset, length)`` ranges (concurrently where remote)."""

    def write_atomic(self, path: str, data: bytes) -> None:
        """Write ``data`` so that ``path`` holds either its old content or all of ``data``."""

    def write_new(self, path: str, data: bytes) -> None:
        """Create ``path`` holding ``data``, all at once; ``FileExistsError`` if it exists."""

    def modified(self, path: str) -> float | None:
        """Last modification time (seconds since the epoch), ``None`` if unknown."""

    def exists(self, path: str) -> bool: ...

    def size(self, path: str) -> int: ...

    def listdir(self, path: str) -> list[str]: ...

    def makedirs(self, path: str) -> None: ...

    def remove(self, path: str) -> None: ...

    def local_path(self, path: str) -> str | None:
        """A path on the local disk that can be memory-mapped, or ``None``."""


def join(base: str, *parts: str) -> str:
    """Join path components with ``/`` (works for local paths and URLs alike)."""
    out = base.rstrip("/")
    for part in parts:
        out = f"{out}/{part.strip('/')}"
    return out


def create_temp(directory: str, target: str) -> tuple[int, str]:
    """Create a new, empty temporary file for ``target`` in ``directory``.

    Unlike :func:`tempfile.mkstemp` (always ``0o600``) the file gets ``0o666`` less the
    process umask, so a dataset or cache written under umask 022 is readable by every
    user; the umask is applied by the kernel, so nothing reads or changes it (which
    would race with other threads). The name embeds the pid (:data:`TEMP_NAME`).

    Returns:
        ``(file descriptor open for writing, path)``.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> fd, path = create_temp(d, "manifest.json")
        >>> os.close(fd)
        >>> match = TEMP_NAME.match(os.path.basename(path))
        >>> match["target"], int(match["pid"]) == os.getpid()
        ('manifest.json', True)
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC | os.O_NOFOLLOW
    for _ in range(100):
        path = os.path.join(directory, f".{target}.{os.getpid()}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(path, flags, _MODE), path
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, f"{directory}: no free temporary name for {target!r}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # someone else's process (or not a pid at all: treat as alive)
    return True


def remove_stale_temps(
    directory: str, targets: Callable[[str], bool], *, grace_s: float
) -> list[str]:
    """Remove crashed writers' temporary files in ``directory``; returns what was removed.

    Only regular files whose name matches :data:`TEMP_NAME` with a target accepted by
    ``targets`` are considered, and of those only the stale ones: written by a process
    that no longer exists, or (pid reused, pid of another host or namespace, older
    unnamed files) last modified more than ``grace_s`` seconds ago. A live writer's
    file is younger than the grace period, and this process's own files are kept.
    The caller should hold the lock under which the temporary files are written.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> open(os.path.join(d, ".manifest.json.999999999.0123456789ab.tmp"), "wb").close()
        >>> remove_stale_temps(d, lambda target: target == "manifest.json", grace_s=600)
        ['.manifest.json.999999999.0123456789ab.tmp']
    """
    try:
        names = sorted(os.listdir(directory))
    except FileNotFoundError:
        return []
    now = time.time()
    removed = []
    for name in names:
        match = TEMP_NAME.match(name)
        if match is None or not targets(match["target"]):
            continue
        path = os.path.join(directory, name)
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            continue
        if not stat.S_ISREG(st.st_mode):
            continue
        old = now - st.st_mtime > grace_s
        pid = None if match["pid"] is None else int(match["pid"])
        if pid == os.getpid():
            continue
        if old or (pid is not None and not _pid_alive(pid)):
            try:
                os.unlink(path)
            except FileNotFoundError:
                continue
            removed.append(name)
    return removed


def _free_bytes(directory: str) -> int | None:
    try:
        st = os.statvfs(directory)
    except OSError:
        return None
    return int(st.f_bavail) * int(st.f_frsize)


def _disk_full(exc: OSError, path: str, needed: int) -> DiskFullError:
    """``exc`` (ENOSPC/EDQUOT) again, with a message naming the file and the bytes."""
    free = _free_bytes(os.path.dirname(os.path.abspath(path)))
    have = "" if free is None else f", {free} bytes are free on its filesystem"
    what = "no space left on device" if exc.errno == errno.ENOSPC else "disk quota exceeded"
    return DiskFullError(
        exc.errno,
        f"{path}: {what} ({exc.strerror}): writing it needs {needed} bytes{have}; nothing "
        "was replaced (the old content, if any, is intact). Free space or raise the quota, "
        "or write to another disk.",
    )


@contextmanager
def open_atomic(
    path: str | os.PathLike[str], *, size_hint: int | None = None
) -> Iterator[IO[bytes]]:
    """Open a temporary file that replaces ``path`` only when the block exits cleanly.

    The temporary file comes from :func:`create_temp` (next to ``path``, ``0o666`` less
    the umask); on a clean exit it is flushed, fsynced and renamed over ``path``, then
    the directory is fsynced so the rename is durable. On any error the temporary file
    is removed and ``path`` keeps its old content (or stays absent). Missing parent
    directories are created. A full disk or quota (:data:`DISK_FULL_ERRNOS`) raises
    :class:`~knonik_torchrl.errors.DiskFullError` (an :class:`OSError` with the same
    ``errno``) naming ``path`` and the bytes needed (``size_hint``, or what was written).

    Examples:
        >>> import tempfile
        >>> target = os.path.join(tempfile.mkdtemp(), "run", "metrics.json")
        >>> with open_atomic(target) as f:
        ...     _ = f.write(b'{"steps": 1}')
        >>> open(target, "rb").read(), os.listdir(os.path.dirname(target))
        (b'{"steps": 1}', ['metrics.json'])
    """
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = create_temp(directory, os.path.basename(path))
    written = 0
    try:
        with os.fdopen(fd, "wb") as f:
            try:
                yield f
            finally:
                with suppress(OSError, ValueError):
                    written = f.tell()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
            needed = written if size_hint is None else size_hint
            raise _disk_full(exc, os.fspath(path), needed) from exc
        raise
    # make the rename itself durable
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` so that ``path`` holds either its old content or all of ``data``.

    :func:`open_atomic` with the whole content at hand (same guarantees and errors).

    Examples:
        >>> import tempfile
        >>> target = os.path.join(tempfile.mkdtemp(), "a.json")
        >>> write_atomic(target, b"{}")
        >>> open(target, "rb").read()
        b'{}'
    """
    with open_atomic(path, size_hint=len(data)) as f:
        f.write(data)


class LocalFileSystem:
    """:class:`FileSystem` over the local disk."""

    def read_bytes(self, path: str, offset: int = 0, length: int | None = None) -> bytes:
        try:
            with open(path, "rb") as f:
                f.seek(offset)
                return f.read() if length is None else f.read(length)
        except FileNotFoundError:
            raise EpisodeNotFoundError(f"{path}: no such file") from None

    def read_ranges(self, ranges: Sequence[Range]) -> list[bytes]:
        return [self.read_bytes(path, offset, length) for path, offset, length in ranges]

    def write_atomic(self, path: str, data: bytes) -> None:
        write_atomic(path, data)

    def write_new(self, path: str, data: bytes) -> None:
        """:func:`write_atomic`, but a hard link instead of a rename: never replaces ``path``."""
        directory = os.path.dirname(os.path.abspath(path))
        os.makedirs(directory, exist_ok=True)
        fd, tmp = create_temp(directory, os.path.basename(path))
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.link(tmp, path)  # EEXIST if path exists: the exclusive part
        except OSError as exc:
            if exc.errno in DISK_FULL_ERRNOS:
                raise _disk_full(exc, path, len(data)) from exc
            raise
        finally:
            with suppress(FileNotFoundError):
                os.unlink(tmp)

    def modified(self, path: str) -> float | None:
        try:
            return os.stat(path).st_mtime
        except FileNotFoundError:
            raise EpisodeNotFoundError(f"{path}: no such file") from None

    def exists(self, path: str) -> bool:
        return os.path.exists(path)

    def size(self, path: str) -> int:
        try:
            return os.path.getsize(path)
        except FileNotFoundError:
            raise EpisodeNotFoundError(f"{path}: no such file") from None

    def listdir(self, path: str) -> list[str]:
        try:
            return sorted(os.listdir(path))
        except FileNotFoundError:
            raise EpisodeNotFoundError(f"{path}: no such directory") from None

    def makedirs(self, path: str) -> None:
        os.makedirs(path, exist_ok=True)

    def remove(self, path: str) -> None:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass

    def local_path(self, path: str) -> str | None:
        return path

    def __reduce__(self) -> tuple[type, tuple[()]]:
        return (LocalFileSystem, ())


def is_url(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a URL with a scheme (``s3://...``, ``file://...``), not a local path.

    Examples:
        >>> is_url("s3://bucket/ds"), is_url("/data/ds"), is_url("relative/ds")
        (True, False, False)
    """
    text = os.fspath(path)
    scheme, sep, _ = text.partition("://")
    return bool(sep) and re.fullmatch(r"[A-Za-z][A-Za-z0-9+.\-]*", scheme) is not None


def check_storage_options(options: object, where: str) -> dict[str, Any]:
    """``options`` as a plain dict of fsspec storage options (``None``: ``{}``).

    Raises:
        StorageURLError: not a mapping with string keys (names ``where``).

    Examples:
        >>> check_storage_options({"anon": True}, "s3://b/ds"), check_storage_options(None, "x")
        ({'anon': True}, {})
    """
    if options is None:
        return {}
    if not isinstance(options, Mapping) or not all(isinstance(k, str) for k in options):
        shown = reprlib.repr(options)
        raise StorageURLError(
            f"{where}: storage options must be a mapping of option names to values, such "
            f'as {{"endpoint_url": "http://127.0.0.1:9000", "key": ..., "secret": ...}}, '
            f"got {shown} ({type(options).__name__})"
        )
    return dict(options)


def get_filesystem(
    path: str | os.PathLike[str], storage_options: Mapping[str, Any] | None = None
) -> tuple[FileSystem, str]:
    """Pick the filesystem for ``path`` and return it with the normalised path.

    Local paths and ``file://`` URLs get :class:`LocalFileSystem` (the local code path:
    file locks, memory maps, atomic renames); any other URL an
    :class:`~knonik_torchrl.format.remote.FsspecFileSystem` built as
    ``fsspec.filesystem(protocol, **storage_options)`` (the pandas/zarr convention:
    ``{"endpoint_url": ..., "key": ..., "secret": ...}`` for S3).

    Args:
        path: a local path, or a URL with a scheme (``file://``, ``s3://``, ...).
        storage_options: options of the URL's fsspec filesystem (``None``: none, or
            what fsspec's own configuration gives, e.g. ``FSSPEC_S3`` in the environment).

    Returns:
        ``(filesystem, path)``: URLs stay URLs (``s3://bucket/ds``, no trailing ``/``).

    Raises:
        StorageURLError: an unknown URL protocol, or storage options given with a
            local path (they apply to URLs only) or that are not a mapping.
        DependencyUnavailableError: the protocol's client package (s3fs, gcsfs,
            adlfs...) is not installed; the message names the extra to install.

    Examples:
        >>> fs, p = get_filesystem("/tmp/ds")
        >>> type(fs).__name__, p
        ('LocalFileSystem', '/tmp/ds')
        >>> fs, p = get_filesystem("memory://bucket/ds/")
        >>> type(fs).__name__, p
        ('FsspecFileSystem', 'memory://bucket/ds')
    """
    text = os.fspath(path)
    options = check_storage_options(storage_options, text)
    if is_url(text):
        scheme, rest = text.split("://", 1)
        if scheme.lower() != "file":
            from knonik_torchrl.format.remote import FsspecFileSystem

            return FsspecFileSystem.for_url(text, options)
        text = rest
    if options:
        raise StorageURLError(
            f"{os.fspath(path)}: storage options {sorted(options)} were given for a "
            "local path; they configure the fsspec filesystem of a URL (s3://, gs://, ...) "
            "only: drop them, or give the dataset's URL"
        )
    return LocalFileSystem(), str(Path(text))
