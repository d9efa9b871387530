"""Datasets on object stores: any fsspec URL behind the ``FileSystem`` interface.

:func:`~knonik_torchrl.format.io.get_filesystem` hands every URL but ``file://`` to
:class:`FsspecFileSystem`, which builds its client as
``fsspec.filesystem(protocol, **storage_options)`` (the pandas/zarr/datasets
convention), so ``s3://`` (s3fs), ``gs://`` (gcsfs), ``az://`` / ``abfs://`` (adlfs),
``memory://`` and every other protocol fsspec knows work with the options their
client documents, e.g. ``{"endpoint_url": ..., "key": ..., "secret": ...}`` for an
S3-compatible server. No request is hand-written.

What an object store changes, and how the library copes:

* Every call is a request with a round trip, so readers ask for few, large ranges:
  :meth:`FsspecFileSystem.read_ranges` sends many ranges at once (concurrently on
  async clients such as s3fs), and :mod:`knonik_torchrl.format.fetch` reads an
  episode's header, then its wanted blobs coalesced into as few ranges as possible.
* Objects are written whole, in one PUT (:meth:`FsspecFileSystem.write_atomic`): a
  reader sees the old object or the new one. There is no rename and no append, which
  the manifest's log of immutable segments does not need
  (:mod:`knonik_torchrl.format.manifest_log`).
* There are no file locks. Two writers are kept apart by a conditional write instead:
  :meth:`FsspecFileSystem.write_new` creates an object only if it does not exist
  (S3's ``If-None-Match: *``, through s3fs's ``pipe_file(..., mode="create")``), and
  the commit of manifest generation ``g`` first creates the segment of generation
  ``g`` that way, so exactly one writer wins each generation; the other re-reads the
  index and tries the next one (:mod:`knonik_torchrl.format.dataset`).

The client is built on first use in each process (a forked child builds its own: an
async client's event loop does not survive ``fork``) and the object pickles as its
protocol and options, so a :class:`~knonik_torchrl.format.Dataset` over ``s3://``
travels to DataLoader workers (``fork`` or ``spawn``) and Ray tasks.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping, Sequence
from typing import Any

from knonik_torchrl.errors import DependencyUnavailableError, EpisodeNotFoundError, StorageURLError
from knonik_torchrl.format.io import Range

__all__ = ["CLIENTS", "FsspecFileSystem"]

#: ``protocol -> (extra of knonik-torchrl, client package)`` for the stores we document.
CLIENTS: dict[str, tuple[str, str]] = {
    "s3": ("s3", "s3fs"),
    "s3a": ("s3", "s3fs"),
    "gs": ("gcs", "gcsfs"),
    "gcs": ("gcs", "gcsfs"),
    "az": ("azure", "adlfs"),
    "abfs": ("azure", "adlfs"),
    "abfss": ("azure", "adlfs"),
    "adl": ("azure", "adlfs"),
}


def _client(protocol: str, options: Mapping[str, Any], url: str) -> Any:
    """``fsspec.filesystem(protocol, **options)``, its failures as library errors."""
    import fsspec

    try:
        cls = fsspec.get_filesystem_class(protocol)
    except ValueError:
        known = ", ".join(f"{p}://" for p in ("s3", "gs", "az", "abfs", "memory", "file"))
        raise StorageURLError(
            f"{url}: fsspec knows no protocol {protocol!r}; datasets live at local paths or "
            f"fsspec URLs such as {known}: check the URL's scheme"
        ) from None
    except ImportError as exc:
        extra, package = CLIENTS.get(protocol, ("", ""))
        how = (
            f"pip install 'knonik-torchrl[{extra}]' (or pip install {package})"
            if extra
            else "install the fsspec implementation of that protocol"
        )
        raise DependencyUnavailableError(
            f"{url}: reading {protocol}:// URLs needs a client package that is not "
            f"installed ({exc}); {how}"
        ) from None
    try:
        return fsspec.filesystem(protocol, **options)
    except TypeError as exc:
        raise StorageURLError(
            f"{url}: storage options {sorted(options)} are not accepted by "
            f"{cls.__name__} ({exc}); pass the options its documentation lists"
        ) from None


class FsspecFileSystem:
    """:class:`~knonik_torchrl.format.io.FileSystem` over an fsspec filesystem.

    Paths are whole URLs (``s3://bucket/ds/manifest.json``). Listings and existence
    checks bypass the client's listing cache, so another writer's objects are seen.

    Args:
        protocol: the URL scheme (``"s3"``, ``"memory"``...).
        storage_options: keyword arguments of ``fsspec.filesystem(protocol, ...)``.

    Examples:
        >>> fs, root = FsspecFileSystem.for_url("memory://knonik-doc/ds", None)
        >>> fs.write_atomic(root + "/a.bin", b"0123456789")
        >>> fs.read_ranges([(root + "/a.bin", 2, 3), (root + "/a.bin", 8, None)])
        [b'234', b'89']
        >>> fs.write_new(root + "/a.bin", b"x")
        Traceback (most recent call last):
        ...
        FileExistsError: memory://knonik-doc/ds/a.bin: exists already (a conditional create)
    """

    def __init__(self, protocol: str, storage_options: Mapping[str, Any] | None = None) -> None:
        self.protocol = protocol
        self.storage_options = dict(storage_options or {})
        self._fs: Any = None
        self._pid = os.getpid()  # the process whose client _fs is
        self._lock = threading.Lock()

    @classmethod
    def for_url(
        cls, url: str, storage_options: Mapping[str, Any] | None
    ) -> tuple[FsspecFileSystem, str]:
        """The filesystem of ``url`` (its client built now, so bad URLs fail at once) and
        the URL without a trailing ``/``.

        Raises:
            StorageURLError: an unknown protocol, a URL naming no location, options the
                client refuses.
            DependencyUnavailableError: the client package is missing (names the extra).
        """
        scheme, rest = url.split("://", 1)
        protocol = scheme.lower()
        rest = rest.rstrip("/")
        if not rest:
            raise StorageURLError(
                f"{url}: the URL names no bucket or directory; give the dataset's location, "
                f"e.g. {protocol}://bucket/datasets/libero_object"
            )
        fs = cls(protocol, storage_options)
        fs._fs = _client(protocol, fs.storage_options, url)
        return fs, f"{protocol}://{rest}"

    @property
    def fs(self) -> Any:
        """The fsspec client (built on first use in this process)."""
        client = self._fs
        if client is None or self._pid != os.getpid():
            with self._lock:
                if self._fs is None or self._pid != os.getpid():
                    self._fs = _client(self.protocol, self.storage_options, f"{self.protocol}://")
                    self._pid = os.getpid()
                client = self._fs
        return client

    # -- pickling: protocol and options only; each process builds its own client ----------
    def __getstate__(self) -> dict[str, Any]:
        return {"protocol": self.protocol, "storage_options": self.storage_options}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["protocol"], state["storage_options"])  # type: ignore[misc]

    def __repr__(self) -> str:
        return f"FsspecFileSystem({self.protocol!r}, options={sorted(self.storage_options)})"

    # -- reads --------------------------------------------------------------------------
    def read_bytes(self, path: str, offset: int = 0, length: int | None = None) -> bytes:
        """One GET (s3fs's ``cat_file`` of a whole object would add a HEAD request)."""
        return self.read_ranges([(path, offset, length)])[0]

    def read_ranges(self, ranges: Sequence[Range]) -> list[bytes]:
        if not ranges:
            return []
        paths = [r[0] for r in ranges]
        starts = [r[1] for r in ranges]
        ends = [None if r[2] is None else r[1] + r[2] for r in ranges]
        out = self.fs.cat_ranges(paths, starts, ends, on_error="return")
        for path, got in zip(paths, out, strict=True):
            if isinstance(got, FileNotFoundError):
                raise EpisodeNotFoundError(f"{path}: no such object") from None
            if isinstance(got, BaseException):
                raise got
        return [bytes(b) for b in out]

    def exists(self, path: str) -> bool:
        self.fs.invalidate_cache(path)
        return bool(self.fs.exists(path))

    def size(self, path: str) -> int:
        self.fs.invalidate_cache(path)
        try:
            return int(self.fs.size(path))
        except FileNotFoundError:
            raise EpisodeNotFoundError(f"{path}: no such object") from None

    def modified(self, path: str) -> float | None:
        try:
            return float(self.fs.modified(path).timestamp())
        except FileNotFoundError:
            raise EpisodeNotFoundError(f"{path}: no such object") from None
        except (NotImplementedError, AttributeError, TypeError):
            return None

    def listdir(self, path: str) -> list[str]:
        self.fs.invalidate_cache(path)
        try:
            names = self.fs.ls(path, detail=False)
        except FileNotFoundError:
            raise EpisodeNotFoundError(f"{path}: no such directory") from None
        return sorted(str(n).rstrip("/").rsplit("/", 1)[-1] for n in names)

    def local_path(self, path: str) -> str | None:
        return None

    # -- writes ---------------------------------------------------------------------------
    def write_atomic(self, path: str, data: bytes) -> None:
        """One PUT: readers see the old object or all of ``data`` (no temporary object)."""
        self.fs.pipe_file(path, data)

    def write_new(self, path: str, data: bytes) -> None:
        """Create ``path`` only if no object is there (S3: ``If-None-Match: *``).

        A client without conditional creation gets a check before the PUT, which
        narrows the race to the time between the two requests but cannot close it.

        Raises:
            FileExistsError: the object exists (a concurrent writer created it first).
        """
        try:
            try:
                self.fs.pipe_file(path, data, mode="create")
            except (TypeError, NotImplementedError):
                if self.exists(path):
                    raise FileExistsError(path) from None
                self.fs.pipe_file(path, data)
        except FileExistsError:
            raise FileExistsError(f"{path}: exists already (a conditional create)") from None

    def makedirs(self, path: str) -> None:
        """Object stores have no directories; clients that do (``memory://``) make them."""
        self.fs.makedirs(path, exist_ok=True)

    def remove(self, path: str) -> None:
        try:
            self.fs.rm_file(path)
        except FileNotFoundError:
            pass
