"""The one interface through which the library touches files.

Everything that reads or writes datasets goes through a :class:`FileSystem`, so that
datasets on object stores (an fsspec URL such as ``s3://bucket/ds``) need only a new
implementation here, not a redesign of the format, storage or converter.

Local paths use :class:`LocalFileSystem`. Writes are atomic: data goes to a temporary
file in the same directory, is fsynced, then renamed over the target, so a crash never
leaves a half-written file visible under its final name.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Protocol, runtime_checkable

from knonik_torchrl.errors import EpisodeNotFoundError

__all__ = ["FileSystem", "LocalFileSystem", "get_filesystem", "join"]


@runtime_checkable
class FileSystem(Protocol):
    """What the library needs from a storage backend."""

    def read_bytes(self, path: str, offset: int = 0, length: int | None = None) -> bytes:
        """Read ``length`` bytes from ``offset`` (all of the rest when ``None``)."""

    def write_atomic(self, path: str, data: bytes) -> None:
        """Write ``data`` so that ``path`` holds either its old content or all of ``data``."""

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


class LocalFileSystem:
    """:class:`FileSystem` over the local disk."""

    def read_bytes(self, path: str, offset: int = 0, length: int | None = None) -> bytes:
        try:
            with open(path, "rb") as f:
                f.seek(offset)
                return f.read() if length is None else f.read(length)
        except FileNotFoundError:
            raise EpisodeNotFoundError(f"{path}: no such file") from None

    def write_atomic(self, path: str, data: bytes) -> None:
        with self.open_atomic(path) as f:
            f.write(data)

    @contextmanager
    def open_atomic(self, path: str) -> Iterator[IO[bytes]]:
        """Open a temporary file that replaces ``path`` only when the block exits cleanly."""
        directory = os.path.dirname(os.path.abspath(path))
        os.makedirs(directory, exist_ok=True)
        prefix = f".{os.path.basename(path)}."
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=directory)
        try:
            with os.fdopen(fd, "wb") as f:
                yield f
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        # make the rename itself durable
        dir_fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)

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


def get_filesystem(path: str | os.PathLike[str]) -> tuple[FileSystem, str]:
    """Pick the filesystem for ``path`` and return it with the normalised path.

    Args:
        path: a local path, or a URL with a scheme (``file://``, ``s3://``, ...).

    Returns:
        ``(filesystem, path)``.

    Raises:
        NotImplementedError: for a URL scheme other than ``file://``; remote stores are
            planned through fsspec and need an implementation of :class:`FileSystem`.

    Examples:
        >>> fs, p = get_filesystem("/tmp/ds")
        >>> type(fs).__name__, p
        ('LocalFileSystem', '/tmp/ds')
    """
    text = os.fspath(path)
    if "://" in text:
        scheme, rest = text.split("://", 1)
        if scheme == "file":
            return LocalFileSystem(), str(Path(rest))
        raise NotImplementedError(
            f"{text}: the '{scheme}://' scheme is not supported yet; only local paths and "
            "file:// URLs are. Copy the dataset to a local directory first."
        )
    return LocalFileSystem(), str(Path(text))
