"""Exceptions raised by knonik-torchrl.

Every exception derives from :class:`KnonikError` and from the built-in exception a
caller would already catch for that kind of failure, so ``except ValueError`` keeps
working for code that does not know this library.
"""

from __future__ import annotations

__all__ = [
    "KnonikError",
    "CorruptEpisodeError",
    "EpisodeNotFoundError",
    "UnknownCodecError",
    "UnsupportedFormatVersionError",
    "SchemaMismatchError",
    "InvalidEpisodeError",
    "CodecError",
    "ReadOnlyDatasetError",
    "SimulatorUnavailableError",
    "DatasetExistsError",
    "VisionLanguageUnavailableError",
    "DiskFullError",
    "DependencyUnavailableError",
    "StorageURLError",
    "CommitConflictError",
    "ObjectStoreError",
    "ObjectStoreAccessError",
    "ObjectStoreConnectionError",
    "InvalidArgumentError",
]


class KnonikError(Exception):
    """Base class of every error raised by knonik-torchrl."""


class CorruptEpisodeError(KnonikError, ValueError):
    """A file is truncated, fails its checksum, or is not a Knonik file at all."""


class EpisodeNotFoundError(KnonikError, FileNotFoundError):
    """An episode file, dataset directory or manifest is missing."""


class UnknownCodecError(KnonikError, KeyError):
    """A codec name is not in the registry (or a preset name is unknown)."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable.
        return str(self.args[0]) if self.args else ""


class UnsupportedFormatVersionError(KnonikError, ValueError):
    """A file was written by a format version this library cannot read."""


class SchemaMismatchError(KnonikError, ValueError):
    """An episode's keys, dtypes or per-step shapes differ from the dataset schema."""


class InvalidEpisodeError(KnonikError, ValueError):
    """Arrays handed to a writer cannot form an episode (empty, ragged, bad dtype)."""


class CodecError(KnonikError, RuntimeError):
    """A codec failed to encode or decode, or a lossless codec did not round-trip."""


class ReadOnlyDatasetError(KnonikError, PermissionError):
    """A write was attempted on a dataset or storage opened read-only."""


class SimulatorUnavailableError(KnonikError, ImportError):
    """The LIBERO simulator or offscreen rendering is not available on this machine."""


class DatasetExistsError(KnonikError, FileExistsError):
    """A writer was asked to create a dataset where one already exists."""


class VisionLanguageUnavailableError(KnonikError, ImportError):
    """A vision-language backend was asked for but cannot be loaded here."""


class DependencyUnavailableError(KnonikError, ImportError):
    """An optional dependency (one of the package's extras, e.g. Ray) is not installed."""


class DiskFullError(KnonikError, OSError):
    """A write ran out of space or quota (``errno`` is ENOSPC or EDQUOT); nothing was replaced.

    Raised as ``DiskFullError(errno, message)``, so ``exc.errno`` and ``except OSError``
    work as for the original error.
    """


class StorageURLError(KnonikError, ValueError):
    """A dataset URL names a protocol fsspec does not know, or its storage options are bad."""


class CommitConflictError(KnonikError, RuntimeError):
    """Writers on an object store raced for one manifest commit and this one gave up."""


class ObjectStoreError(KnonikError, OSError):
    """A request to an object store failed; the message names the URL, endpoint and fix."""


class ObjectStoreAccessError(ObjectStoreError, PermissionError):
    """An object store refused the credentials, or the access they grant, for a URL."""


class ObjectStoreConnectionError(ObjectStoreError, ConnectionError):
    """An object store's endpoint could not be reached (down, wrong address, network)."""


class ClusterUnavailableError(KnonikError, ConnectionError):
    """A compute cluster (``--ray-address``) could not be reached or joined."""


class InvalidArgumentError(KnonikError, ValueError):
    """An argument is out of its range (a size below 1, a cache limit of the other cache
    mode): raised before anything is opened or written."""
