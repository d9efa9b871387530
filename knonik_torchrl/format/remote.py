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

import contextlib
import os
import threading
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

from knonik_torchrl.errors import (
    DependencyUnavailableError,
    EpisodeNotFoundError,
    KnonikError,
    ObjectStoreAccessError,
    ObjectStoreConnectionError,
    ObjectStoreError,
    StorageURLError,
)
from knonik_torchrl.format.io import Range

__all__ = ["BUCKET_PROTOCOLS", "CLIENTS", "FsspecFileSystem", "store_error"]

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


#: Protocols whose URLs start with a bucket (container) that only its owner creates: a
#: writer checks it exists and never creates it (s3fs's ``makedirs`` would).
BUCKET_PROTOCOLS = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss"})

#: Exception class names (anywhere in the MRO) of clients' "cannot reach the endpoint"
#: errors that are not a built-in ``ConnectionError`` (botocore's ``ConnectionError``
#: family, aiohttp's, google-auth's ``TransportError``).
_CONNECTION_ERRORS = frozenset({
    "ConnectionError", "EndpointConnectionError", "ConnectTimeoutError", "ReadTimeoutError",
    "ConnectionClosedError", "HTTPClientError", "ClientConnectorError", "ClientOSError",
    "ServerDisconnectedError", "ServerTimeoutError", "TransportError",
})  # fmt: skip


def _endpoint(options: Mapping[str, Any]) -> str | None:
    """The ``endpoint_url`` the storage options set (top level or ``client_kwargs``)."""
    client_kwargs = options.get("client_kwargs")
    nested = client_kwargs.get("endpoint_url") if isinstance(client_kwargs, Mapping) else None
    found = options.get("endpoint_url") or nested
    return None if found is None else str(found)


def store_error(exc: BaseException, url: str, options: Mapping[str, Any]) -> KnonikError | None:
    """``exc`` (a client's failure on ``url``) as a library error naming the URL, the
    endpoint and the fix; ``None`` for errors callers handle as they are (missing or
    existing objects, library errors, programming errors).

    Examples:
        >>> err = store_error(PermissionError("Forbidden"), "s3://b/ds/manifest.json",
        ...                   {"endpoint_url": "http://127.0.0.1:9000"})
        >>> isinstance(err, PermissionError), type(err).__name__
        (True, 'ObjectStoreAccessError')
        >>> print(str(err).split(" at ")[1][:34])
        endpoint_url http://127.0.0.1:9000
        >>> store_error(FileNotFoundError("gone"), "s3://b/x", {}) is None
        True
    """
    if isinstance(exc, KnonikError | FileNotFoundError | FileExistsError):
        return None
    endpoint = _endpoint(options)
    at = f" at endpoint_url {endpoint}" if endpoint else ""
    what = f"{type(exc).__name__}: {exc}"
    names = {cls.__name__ for cls in type(exc).__mro__}
    if isinstance(exc, PermissionError):
        return ObjectStoreAccessError(
            f"{url}: the store refused access ({what}){at}; check the credentials "
            "(storage_options key/secret or token, else the environment's, e.g. "
            "AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY), that they may read and write this "
            "bucket, and the endpoint_url"
        )
    if isinstance(exc, ConnectionError | TimeoutError) or names & _CONNECTION_ERRORS:
        where = f"endpoint_url {endpoint}" if endpoint else "the store's default endpoint"
        return ObjectStoreConnectionError(
            f"{url}: cannot reach {where} ({what}); check endpoint_url in storage_options "
            "and that the server is running and reachable from this machine"
        )
    if isinstance(exc, OSError):
        return ObjectStoreError(
            f"{url}: the store failed the request ({what}){at}; check the URL, the "
            "credentials and the endpoint_url, then retry"
        )
    if isinstance(exc, TypeError) and "unexpected keyword argument" in str(exc):
        # a client that builds its session at the first request (s3fs) refuses an
        # option only then
        return StorageURLError(
            f"{url}: storage options {sorted(options)} are not accepted by the store's "
            f"client ({what}); pass the options its documentation lists"
        )
    return None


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

    Client failures become library errors that also are the matching built-in
    (:func:`store_error`): refused credentials :class:`ObjectStoreAccessError`
    (``PermissionError``), an unreachable endpoint :class:`ObjectStoreConnectionError`
    (``ConnectionError``), other client ``OSError`` s :class:`ObjectStoreError`; a
    missing object stays a ``FileNotFoundError`` (:class:`EpisodeNotFoundError` where
    documented), unless its bucket is missing (:class:`StorageURLError`). Buckets are
    never created (:meth:`makedirs` checks that the bucket exists).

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
        self._buckets: set[str] = set()  # buckets seen to exist (BUCKET_PROTOCOLS)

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

    # -- errors: named, typed, buckets checked ---------------------------------------------
    @contextlib.contextmanager
    def _errors(self, path: str) -> Iterator[None]:
        """Re-raise a client failure on ``path`` as :func:`store_error` words it."""
        try:
            yield
        except Exception as exc:
            error = store_error(exc, path, self.storage_options)
            if error is None:
                raise
            raise error from exc

    def _bucket(self, path: str) -> str | None:
        """The bucket (container) ``path`` lies in, on :data:`BUCKET_PROTOCOLS`."""
        if self.protocol not in BUCKET_PROTOCOLS:
            return None
        bucket = path.split("://", 1)[-1].lstrip("/").split("/", 1)[0]
        return bucket or None

    def check_bucket(self, path: str) -> None:
        """Refuse ``path`` if its bucket does not exist (one request per bucket and process).

        Raises:
            StorageURLError: the bucket does not exist (names it, the URL and the fix).
            ObjectStoreAccessError: the credentials may not see the bucket.
        """
        bucket = self._bucket(path)
        if bucket is None or bucket in self._buckets:
            return
        with self._errors(path):
            self.fs.invalidate_cache(bucket)
            try:
                self.fs.info(bucket)
            except FileNotFoundError:
                endpoint = _endpoint(self.storage_options)
                at = f" at endpoint_url {endpoint}" if endpoint else ""
                raise StorageURLError(
                    f"{path}: bucket {bucket!r} does not exist{at}; Knonik never creates "
                    f"buckets: create the bucket first (e.g. `aws s3 mb s3://{bucket}`, "
                    "`gcloud storage buckets create`, `az storage container create`), or "
                    "fix the bucket name in the URL"
                ) from None
        self._buckets.add(bucket)

    def _not_found(self, path: str, what: str) -> EpisodeNotFoundError:
        """The error for a missing ``path``; a missing bucket raises its own first."""
        self.check_bucket(path)
        return EpisodeNotFoundError(f"{path}: no such {what}")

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
        with self._errors(paths[0]):
            out = self.fs.cat_ranges(paths, starts, ends, on_error="return")
        for path, got in zip(paths, out, strict=True):
            if isinstance(got, FileNotFoundError):
                raise self._not_found(path, "object") from None
            if isinstance(got, BaseException):
                with self._errors(path):
                    raise got
        return [bytes(b) for b in out]

    def exists(self, path: str) -> bool:
        with self._errors(path):
            self.fs.invalidate_cache(path)
            return bool(self.fs.exists(path))

    def size(self, path: str) -> int:
        with self._errors(path):
            self.fs.invalidate_cache(path)
            try:
                return int(self.fs.size(path))
            except FileNotFoundError:
                pass
        raise self._not_found(path, "object")

    def modified(self, path: str) -> float | None:
        with self._errors(path):
            try:
                return float(self.fs.modified(path).timestamp())
            except FileNotFoundError:
                pass
            except (NotImplementedError, AttributeError, TypeError):
                return None
        raise self._not_found(path, "object")

    def listdir(self, path: str) -> list[str]:
        with self._errors(path):
            self.fs.invalidate_cache(path)
            try:
                names = self.fs.ls(path, detail=False)
            except FileNotFoundError:
                names = None
        if names is None:
            raise self._not_found(path, "directory")
        return sorted(str(n).rstrip("/").rsplit("/", 1)[-1] for n in names)

    def local_path(self, path: str) -> str | None:
        return None

    # -- writes ---------------------------------------------------------------------------
    def write_atomic(self, path: str, data: bytes) -> None:
        """One PUT: readers see the old object or all of ``data`` (no temporary object)."""
        with self._errors(path):
            self.fs.pipe_file(path, data)

    def write_new(self, path: str, data: bytes) -> None:
        """Create ``path`` only if no object is there (S3: ``If-None-Match: *``).

        A client without conditional creation gets a check before the PUT, which
        narrows the race to the time between the two requests but cannot close it.

        Raises:
            FileExistsError: the object exists (a concurrent writer created it first).
        """
        try:
            with self._errors(path):
                try:
                    self.fs.pipe_file(path, data, mode="create")
                except (TypeError, NotImplementedError):
                    if self.exists(path):
                        raise FileExistsError(path) from None
                    self.fs.pipe_file(path, data)
        except FileExistsError:
            raise FileExistsError(f"{path}: exists already (a conditional create)") from None

    def makedirs(self, path: str) -> None:
        """Object stores have no directories; clients that do (``memory://``) make them.

        On :data:`BUCKET_PROTOCOLS` nothing is created: the bucket must exist
        (:meth:`check_bucket`), as s3fs's ``makedirs`` would create a missing one.
        """
        if self.protocol in BUCKET_PROTOCOLS:
            self.check_bucket(path)
            return
        with self._errors(path):
            self.fs.makedirs(path, exist_ok=True)

    def remove(self, path: str) -> None:
        with self._errors(path):
            try:
                self.fs.rm_file(path)
            except FileNotFoundError:
                pass
