"""Decoded-cache entry files (``.knkc``): names, permissions, writing and checked reading.

An entry holds one decoded array of one episode: a preamble (magic ``KNKCACHE``, format
version, header length), a JSON header recording the episode's cache token, the exact
key, the variant (the cache's file-name suffix), the dtype, the shape, the byte length
and a CRC-32 of the data, then the data, 64-byte aligned. :func:`write_entry` writes one
atomically (temporary file + rename) with the umask's permissions; :func:`open_entry`
maps one read-only after checking every header field against what the caller expects,
and its data against the CRC unless the file is one already verified. Pure file
functions: the caching policy lives in :mod:`knonik_torchrl.storages.backends`.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import mmap
import os
import re
import struct
import tempfile
import threading
import zlib
from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = [
    "CACHE_FORMAT_VERSION",
    "ENTRY_EXTENSION",
    "FULL_DISK_ERRNOS",
    "BadEntry",
    "Identity",
    "drop_entry",
    "entry_file",
    "entry_name",
    "entry_size",
    "check_suffix",
    "open_entry",
    "write_entry",
]

Identity = tuple[int, int, int, int]  # device, inode, size, mtime_ns

# ------------------------------------------------------------------ file names
_NAME_SAFE = frozenset(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")
_NAME_KEEP = 64  # encoded characters kept before the digest of a long name
_NAME_MAX = 96  # longest encoded name kept whole
_SUFFIX_RE = re.compile(r"(\.[A-Za-z0-9_-]+)*")
ENTRY_EXTENSION = ".knkc"


def check_suffix(suffix: str) -> str:
    """``suffix`` if it keeps entry names injective: ``""`` or dot-led ``[A-Za-z0-9_-]`` parts.

    Raises:
        ValueError: any other suffix.
    """
    if not _SUFFIX_RE.fullmatch(suffix):
        raise ValueError(
            f"suffix={suffix!r} cannot name cache files: use '' or dot-led parts of "
            "letters, digits, '_' and '-' (e.g. '.float32')."
        )
    return suffix


def entry_name(name: str) -> str:
    """A short file name for a cache token or key, distinct for distinct names.

    Bytes outside ``[A-Za-z0-9_-]`` (UTF-8) are percent-encoded, ``%`` and ``.`` included,
    so no two names meet and an encoded key never holds a ``.`` (the entry's suffix and
    extension start at its first ``.``). A name longer than 96 characters once encoded
    keeps its first 64 and ends in ``~`` plus a BLAKE2b-128 digest of the exact name
    (``~`` is otherwise always encoded); the entry's header records the exact key, so
    even a digest collision is caught on reading. The empty name is ``%``.

    Examples:
        >>> entry_name("obs/pos"), entry_name("obs_pos"), entry_name("obs%2Fpos")
        ('obs%2Fpos', 'obs_pos', 'obs%252Fpos')
        >>> long = entry_name("k" * 300)
        >>> len(long), long[64], long == entry_name("k" * 299)
        (97, '~', False)
    """
    raw = name.encode("utf-8")
    encoded = "".join(chr(b) if b in _NAME_SAFE else f"%{b:02X}" for b in raw) or "%"
    if len(encoded) > _NAME_MAX:
        digest = hashlib.blake2b(raw, digest_size=16).hexdigest()
        encoded = f"{encoded[:_NAME_KEEP]}~{digest}"
    return encoded


def entry_file(key: str, suffix: str = "") -> str:
    """The file name of ``key``'s entry: ``entry_name(key) + suffix + ".knkc"``.

    Examples:
        >>> entry_file("obs/agentview_rgb", ".float32")
        'obs%2Fagentview_rgb.float32.knkc'
    """
    return f"{entry_name(key)}{suffix}{ENTRY_EXTENSION}"


# ------------------------------------------------------------------ permissions
_UMASK: int | None = None
_UMASK_LOCK = threading.Lock()


def _read_umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux ``/proc``)."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    # Elsewhere os.umask is the only reader and it also sets the mask: set the strict
    # 077 for the instant it takes, so a file another thread creates meanwhile is
    # private, never more open than asked.
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def _file_mode() -> int:
    """Permissions of new cache files: ``0o666 & ~umask`` (umask read once, thread-safely).

    ``tempfile.mkstemp`` creates ``0o600`` files whatever the umask; cache entries are
    ``chmod``-ed to this before they appear, so other users can read them as the umask
    allows.
    """
    global _UMASK
    with _UMASK_LOCK:
        if _UMASK is None:
            _UMASK = _read_umask()
        return 0o666 & ~_UMASK



# ---------------------------------------------------------------- cache entries
CACHE_FORMAT_VERSION = 1
_MAGIC = b"KNKCACHE"
_PREAMBLE = struct.Struct("<8sHI")  # magic, format version, header length
_ALIGN = 64  # data offset alignment
_MAX_HEADER = 1 << 16
_DTYPE_KINDS = frozenset("biufc")
FULL_DISK_ERRNOS = frozenset({errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)})  # a full disk
_HEADER_FIELDS = {
    "token": str, "key": str, "variant": str, "dtype": str, "shape": list, "nbytes": int,
    "crc32": int,
}


class BadEntry(Exception):
    """A cache entry that is not what its name says (``reason`` says why)."""

    def __init__(self, reason: str, ident: Identity | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.ident = ident


def _data_offset(header_length: int) -> int:
    return -(-(_PREAMBLE.size + header_length) // _ALIGN) * _ALIGN


def _identity(st: os.stat_result) -> Identity:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def _header_json(token: str, key: str, variant: str, array: np.ndarray, crc: int) -> bytes:
    return json.dumps(
        {
            "token": token,
            "key": key,
            "variant": variant,
            "dtype": array.dtype.str,
            "shape": [int(n) for n in array.shape],
            "nbytes": int(array.nbytes),
            "crc32": crc,
        },
        separators=(",", ":"),
    ).encode()


def _entry_bytes(token: str, key: str, variant: str, array: np.ndarray) -> bytes:
    """Preamble + JSON header + padding of ``array``'s entry (its data follows)."""
    header = _header_json(token, key, variant, array, zlib.crc32(_raw(array)))
    head = _PREAMBLE.pack(_MAGIC, CACHE_FORMAT_VERSION, len(header)) + header
    return head + bytes(_data_offset(len(header)) - len(head))


def entry_size(token: str, key: str, variant: str, array: np.ndarray) -> int:
    """Bytes of ``array``'s entry file, at most (its CRC-32 counted at its widest).

    Examples:
        >>> entry_size("tok", "a", "", np.zeros((4, 3)))
        224
    """
    return _data_offset(len(_header_json(token, key, variant, array, 0xFFFFFFFF))) + array.nbytes


def _raw(array: np.ndarray) -> memoryview:
    """The bytes of a C-contiguous array, any dtype, as a flat byte view."""
    return array.reshape(-1).view(np.uint8).data


def _write_chunks(f: Any, chunks: Iterable[bytes | memoryview]) -> None:
    for chunk in chunks:
        f.write(chunk)


def write_entry(
    path: str, *, token: str, key: str, variant: str, array: np.ndarray
) -> Identity:
    """Write ``array``'s entry to ``path`` atomically, with :func:`_file_mode` permissions.

    Returns the file's identity (device, inode, size, mtime). On any failure (``ENOSPC``
    included) the temporary file is removed and the error raised; ``path`` is untouched.
    """
    array = np.ascontiguousarray(array)
    head = _entry_bytes(token, key, variant, array)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ENTRY_EXTENSION, dir=os.path.dirname(path))
    try:
        with os.fdopen(fd, "wb") as f:
            _write_chunks(f, (head, _raw(array)))
            f.flush()
            os.chmod(tmp, _file_mode())
            ident = _identity(os.fstat(f.fileno()))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    return ident


def drop_entry(path: str, ident: Identity | None) -> None:
    """Remove a bad entry, unless another process replaced it since it was read."""
    with contextlib.suppress(OSError):
        if ident is None or _identity(os.stat(path))[:2] == ident[:2]:
            os.remove(path)


def _header(raw: bytes) -> dict[str, Any]:
    try:
        meta = json.loads(raw)
    except (UnicodeDecodeError, ValueError) as exc:
        raise BadEntry(f"its header is not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise BadEntry(f"its header is a JSON {type(meta).__name__}, expected an object")
    for name, kind in _HEADER_FIELDS.items():
        value = meta.get(name)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise BadEntry(
                f"its header field {name!r} is {value!r}, expected a {kind.__name__}"
            )
    return meta


def _dtype_shape(meta: dict[str, Any]) -> tuple[np.dtype, tuple[int, ...]]:
    dtype: np.dtype | None
    try:
        dtype = np.dtype(meta["dtype"])
    except (TypeError, ValueError, SyntaxError):
        dtype = None
    if (
        dtype is None
        or dtype.str != meta["dtype"]
        or dtype.kind not in _DTYPE_KINDS
        or not dtype.isnative
        or dtype.fields is not None
        or dtype.subdtype is not None
    ):
        raise BadEntry(f"its dtype {meta['dtype']!r} is not a native numeric dtype")
    shape = meta["shape"]
    if len(shape) > 32 or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0
                                  for n in shape):
        raise BadEntry(f"its shape {shape!r} is not a list of at most 32 sizes >= 0")
    nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if meta["nbytes"] != nbytes:
        raise BadEntry(
            f"its header records {meta['nbytes']} bytes for dtype {dtype} and shape "
            f"{tuple(shape)}, which hold {nbytes}"
        )
    return dtype, tuple(shape)


def _check_header(
    f: Any,
    size: int,
    *,
    token: str,
    key: str,
    variant: str,
    expect: tuple[np.dtype, tuple[int, ...]] | None,
) -> tuple[dict[str, Any], np.dtype, tuple[int, ...], int]:
    """Read and check an entry's preamble and header: ``(meta, dtype, shape, offset)``."""
    preamble = f.read(_PREAMBLE.size)
    if not preamble:
        raise BadEntry("the file is empty (0 bytes)")
    if len(preamble) < _PREAMBLE.size:
        raise BadEntry(
            f"the file is truncated: {size} bytes, shorter than the {_PREAMBLE.size}-byte "
            "preamble"
        )
    magic, version, length = _PREAMBLE.unpack(preamble)
    if magic != _MAGIC:
        raise BadEntry(f"it does not start with {_MAGIC!r} (got {magic!r}): not a cache entry")
    if version != CACHE_FORMAT_VERSION:
        raise BadEntry(
            f"it is cache format version {version}, this library reads version "
            f"{CACHE_FORMAT_VERSION}"
        )
    if length > _MAX_HEADER or _PREAMBLE.size + length > size:
        raise BadEntry(
            f"its header of {length} bytes does not fit in the file's {size} bytes "
            f"(at most {_MAX_HEADER})"
        )
    meta = _header(f.read(length))
    if (meta["token"], meta["key"], meta["variant"]) != (token, key, variant):
        raise BadEntry(
            f"it holds key {meta['key']!r} of episode token {meta['token']!r} (variant "
            f"{meta['variant']!r}), expected key {key!r} of token {token!r} (variant "
            f"{variant!r})"
        )
    dtype, shape = _dtype_shape(meta)
    if expect is not None:
        want = (np.dtype(expect[0]), tuple(int(n) for n in expect[1]))
        if (dtype, shape) != want:
            raise BadEntry(
                f"it holds dtype {dtype} shape {shape}, expected dtype {want[0]} shape "
                f"{want[1]}"
            )
    offset = _data_offset(length)
    if size != offset + meta["nbytes"]:
        raise BadEntry(
            f"the file is {size} bytes long, expected {offset + meta['nbytes']} ({offset} "
            f"header bytes + {meta['nbytes']} data bytes)"
        )
    return meta, dtype, shape, offset


def open_entry(
    path: str,
    *,
    token: str,
    key: str,
    variant: str,
    expect: tuple[np.dtype, tuple[int, ...]] | None,
    known: Identity | None,
) -> tuple[np.ndarray, Identity]:
    """Map ``path``'s entry read-only after checking it is ``key`` of ``token``.

    Every field of the header is checked against the file's name and size (and
    ``expect``); the CRC-32 of the data is checked unless the file's identity is
    ``known`` (verified before by this cache). ``MAP_POPULATE`` takes the page faults
    here (in the decode thread that prefetches) instead of in the batch copy; the pages
    are the page cache's, shared by every process.

    Returns:
        ``(array, identity)``.

    Raises:
        FileNotFoundError: there is no entry.
        BadEntry: the entry is unreadable or not what it claims (the reason says why).
    """
    ident = None
    try:
        with open(path, "rb") as f:
            ident = _identity(os.fstat(f.fileno()))
            meta, dtype, shape, offset = _check_header(
                f, ident[2], token=token, key=key, variant=variant, expect=expect
            )
            if meta["nbytes"] == 0:
                array = np.zeros(shape, dtype)
                array.flags.writeable = False
                return array, ident
            flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
            buffer = mmap.mmap(f.fileno(), ident[2], flags=flags, prot=mmap.PROT_READ)
    except BadEntry as bad:
        bad.ident = ident
        raise
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise BadEntry(f"it cannot be read ({exc})", ident) from None
    if ident != known:
        with memoryview(buffer) as whole, whole[offset:] as data:
            crc = zlib.crc32(data)
        if crc != meta["crc32"]:
            buffer.close()
            raise BadEntry(
                f"its data's CRC-32 is {crc:08x}, the header records {meta['crc32']:08x} "
                "(changed bytes)",
                ident,
            )
    count = int(np.prod(shape, dtype=np.int64))
    return np.frombuffer(buffer, dtype=dtype, count=count, offset=offset).reshape(shape), ident
