"""The ``.knk`` episode file: one file per episode, every array a checksummed blob.

Layout (all integers little-endian)::

    offset 0   8 bytes   magic b"\\x89KNK\\r\\n\\x1a\\n"
           8   uint32    format version (1, 2 or 3, see below)
          12   uint32    header length in bytes (as stored: compressed in version 3)
          16   uint32    CRC-32 of the header bytes (as stored)
          20   uint32    reserved, 0
          24   uint64    total file size in bytes
          32   header    UTF-8 JSON (version 3: a zstd frame of it), zero-padded to a
                         multiple of 64
     data_start          blobs, each starting on a 64-byte boundary (zero padding between)

The JSON header holds ``format_version``, ``length`` (steps), ``preset``, ``metadata``
and, per key, ``dtype``, ``shape``, ``codecs`` (the chain), ``offset`` (from
``data_start``), ``nbytes``, ``raw_nbytes`` and ``checksum`` (BLAKE2b-128 of the blob).
Every byte of the file is covered by a check: the preamble by its fields, the header by
its CRC, each blob by its checksum and the padding by being zero.

Format versions: a writer writes the lowest version that can express the file, and a
reader reads all three. Version 1 is the original layout; version 2 adds the column codecs
``alias`` and ``constant`` (:mod:`~knonik_torchrl.format.codecs.lowdim`), which may lead
a key's chain: a column that repeats a column of another key (or of the same key), or
that never changes, is not stored in the key's blob, and its ``codecs`` entry says where
it comes from (so the header's CRC and checksum cover it). Such a key is decoded with
:func:`decode_keys`, which also decodes its source keys' blobs
(:meth:`EpisodeHeader.blob_keys` names them), however the keys are chosen. Version 3
stores the JSON header as one zstd frame that records its size (a converted LIBERO
episode's 4.4 kB header takes 0.97 kB), or as plain JSON where that is not larger (the
writer then writes version 1 or 2; ``to_bytes(compress_header=False)`` asks for that
for older readers); a reader tells
them apart by the zstd magic (JSON starts with ``{``). The preamble's header length,
the CRC-32 and the manifest's header checksum are those of the stored bytes, so a
reader still fetches ``32 + header length`` bytes to parse the header; the frame must
declare at most :data:`MAX_HEADER_NBYTES` and decompress to exactly that
(:func:`header_json`).

A file may come from anyone, so :func:`parse_header` checks every header field before a
reader allocates anything from it: the header is at most :data:`MAX_HEADER_NBYTES`;
dtypes come from :data:`~knonik_torchrl.format.spec.SUPPORTED_DTYPES`; each shape is a
list of non-negative integers, its first entry the episode length, its size at most
:data:`~knonik_torchrl.format.spec.MAX_ARRAY_NBYTES` and equal to ``raw_nbytes``; blobs
are aligned, inside the file and do not overlap; column codecs lead their chain, their
columns are in range, a constant's values have the dtype's size, and an alias points at
a column of the same dtype of a key in the file that is not itself an alias (no chains,
no cycles). Any problem is a
:class:`~knonik_torchrl.errors.CorruptEpisodeError` naming the file, key, field and value.
The codecs then decode at most the sizes the header declares.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zstandard

from knonik_torchrl.errors import (
    CodecError,
    CorruptEpisodeError,
    InvalidEpisodeError,
    UnsupportedFormatVersionError,
)
from knonik_torchrl.format.codecs import CodecChain, chain_from_json, chain_to_json, decode_chain
from knonik_torchrl.format.codecs.lowdim import COLUMN_CODECS, ColumnStage, check_stages
from knonik_torchrl.format.spec import ArraySpec, _is_int, _short, check_key

__all__ = [
    "MAGIC",
    "FORMAT_VERSION",
    "SUPPORTED_FORMAT_VERSIONS",
    "ALIGNMENT",
    "MAX_HEADER_NBYTES",
    "EncodedArray",
    "EncodedEpisode",
    "BlobEntry",
    "EpisodeHeader",
    "blob_checksum",
    "parse_preamble",
    "parse_header",
    "header_json",
    "decode_blob",
    "decode_keys",
    "check_padding",
]

MAGIC = b"\x89KNK\r\n\x1a\n"
#: newest episode format version: 3 (a zstd-compressed header). A file whose header
#: would not shrink is written as version 2 (the column codecs ``alias`` / ``constant``)
#: or 1 (neither), which older readers also read.
FORMAT_VERSION = 3
#: versions this library reads.
SUPPORTED_FORMAT_VERSIONS = (1, 2, 3)
#: zstd level of a version-3 header (a few KiB: a millisecond).
HEADER_ZSTD_LEVEL = 19
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
ALIGNMENT = 64
#: largest JSON header a reader parses (and a writer writes): 16 MiB. Real headers take a
#: few KiB; JSON can take ~25x its size as Python objects, so this also bounds parsing.
MAX_HEADER_NBYTES = 16 << 20
_CHECKSUM = re.compile(r"[0-9a-f]{32}")
_PREAMBLE = struct.Struct("<8sIIIIQ")
PREAMBLE_SIZE = _PREAMBLE.size  # 32


def _align(n: int) -> int:
    return -(-n // ALIGNMENT) * ALIGNMENT


def blob_checksum(data: bytes | memoryview) -> str:
    """BLAKE2b-128 hex digest used for blobs and episode headers."""
    return hashlib.blake2b(data, digest_size=16).hexdigest()


@dataclass(frozen=True)
class EncodedArray:
    """One encoded array: its spec, codec chain and blob."""

    spec: ArraySpec
    chain: CodecChain
    data: bytes

    @property
    def checksum(self) -> str:
        return blob_checksum(self.data)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _non_finite(obj: Any, path: str) -> tuple[str, Any] | None:
    """``(path, value)`` of the first NaN or infinity in ``obj`` (as :func:`dumps_json` sees it)."""
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "fc":
        bad = np.argwhere(~np.isfinite(obj))
        if len(bad):
            index = tuple(int(i) for i in bad[0])
            return path + "".join(f"[{i}]" for i in index), obj[index].item()
        return None
    if isinstance(obj, (np.generic, np.ndarray)):
        obj = obj.item() if isinstance(obj, np.generic) else obj.tolist()
    if isinstance(obj, float):
        return None if math.isfinite(obj) else (path, obj)
    if isinstance(obj, Mapping):
        for key, value in obj.items():
            found = _non_finite(key, path) or _non_finite(value, f"{path}[{key!r}]")
            if found is not None:
                return found
    elif isinstance(obj, (list, tuple, set, frozenset)):
        for i, value in enumerate(obj):
            found = _non_finite(value, f"{path}[{i}]")
            if found is not None:
                return found
    return None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON (no writer stores NaN or infinity)")


def loads_json(data: str | bytes) -> Any:
    """Strict JSON: :func:`json.loads`, refusing the non-JSON tokens ``NaN``,
    ``Infinity`` and ``-Infinity`` (which :func:`dumps_json` never writes) with a
    ``ValueError``, as any other malformed input.

    Examples:
        >>> loads_json('{"score": 0.5}')
        {'score': 0.5}
        >>> loads_json('{"score": NaN}')
        Traceback (most recent call last):
        ...
        ValueError: NaN is not JSON (no writer stores NaN or infinity)
    """
    return json.loads(data, parse_constant=_no_constant)


def dumps_json(obj: Any, *, indent: int | None = None) -> str:
    """Strict JSON with numpy scalars/arrays converted (metadata often holds them).

    NaN and infinities are refused rather than written as the non-JSON tokens ``NaN``
    and ``Infinity`` (which other JSON readers reject) or turned into ``null`` (which
    would change the data silently).

    Raises:
        InvalidEpisodeError: ``obj`` holds a NaN or an infinity (names where).
        TypeError: a value that has no JSON form.

    Examples:
        >>> dumps_json({"score": np.float32(0.5), "ids": np.arange(2)})
        '{"score": 0.5, "ids": [0, 1]}'
        >>> dumps_json({"scores": {"success": float("nan")}})
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.InvalidEpisodeError: cannot write nan at ['scores']['success'] as JSON: JSON has no NaN or infinity; store None or a string such as "nan" instead
    """  # noqa: E501
    try:
        return json.dumps(
            obj, default=_json_default, indent=indent, sort_keys=False, allow_nan=False
        )
    except ValueError:
        found = _non_finite(obj, "")
        if found is None:
            raise
        path, value = found
        raise InvalidEpisodeError(
            f"cannot write {value!r} at {path or 'the top level'} as JSON: JSON has no NaN or "
            'infinity; store None or a string such as "nan" instead'
        ) from None


@dataclass(frozen=True)
class EncodedEpisode:
    """The output of :func:`~knonik_torchrl.format.encode_episode`: pure data, picklable.

    Hand it to :meth:`DatasetWriter.add_encoded` (for example from a worker process).
    """

    length: int
    arrays: Mapping[str, EncodedArray]
    preset: str
    metadata: Mapping[str, Any] = field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        return sum(len(a.data) for a in self.arrays.values())

    @property
    def raw_nbytes(self) -> int:
        return sum(a.spec.nbytes for a in self.arrays.values())

    @property
    def format_version(self) -> int:
        """The lowest format version that expresses the episode (2 with column codecs)."""
        columns = any(c.name in COLUMN_CODECS for a in self.arrays.values() for c in a.chain)
        return 2 if columns else 1

    def header(
        self, metadata: Mapping[str, Any] | None = None, *, version: int | None = None
    ) -> dict[str, Any]:
        """The header as a JSON object (``format_version``: ``version``, else the lowest
        that expresses the arrays, :attr:`format_version`)."""
        offset = 0
        arrays: dict[str, Any] = {}
        for key, enc in self.arrays.items():
            entry = BlobEntry(
                key=key,
                spec=enc.spec,
                codecs=chain_to_json(enc.chain),
                offset=offset,
                nbytes=len(enc.data),
                raw_nbytes=enc.spec.nbytes,
                checksum=enc.checksum,
            )
            arrays[key] = entry.to_json()
            offset = _align(entry.offset + entry.nbytes)
        return {
            "format_version": self.format_version if version is None else version,
            "length": self.length,
            "preset": self.preset,
            "checksum_algorithm": "blake2b-128",
            "metadata": dict(self.metadata if metadata is None else metadata),
            "arrays": arrays,
        }

    def to_bytes(
        self, metadata: Mapping[str, Any] | None = None, *, compress_header: bool = True
    ) -> tuple[bytes, str]:
        """Serialise to a ``.knk`` file; returns ``(file bytes, episode checksum)``.

        The header is stored as a zstd frame (format version 3) where that is smaller
        and ``compress_header`` is true, else as JSON in the lowest version that
        expresses the file (which older readers also read). The checksum is that of the
        stored header bytes.
        """
        version = self.format_version
        header = dumps_json(self.header(metadata)).encode("utf-8")
        if len(header) > MAX_HEADER_NBYTES:
            raise InvalidEpisodeError(
                f"episode header is {len(header)} bytes, more than the {MAX_HEADER_NBYTES} "
                "a reader accepts; store less metadata (or large values as arrays)"
            )
        if compress_header:
            text = dumps_json(self.header(metadata, version=3)).encode("utf-8")
            packed = zstandard.ZstdCompressor(level=HEADER_ZSTD_LEVEL).compress(text)
            if len(packed) < len(header):
                header, version = packed, 3
        data_start = _align(PREAMBLE_SIZE + len(header))
        parts: list[bytes] = [b"", header, b"\0" * (data_start - PREAMBLE_SIZE - len(header))]
        size = data_start
        for enc in self.arrays.values():
            parts.append(enc.data)
            pad = _align(len(enc.data)) - len(enc.data)
            parts.append(b"\0" * pad)
            size += len(enc.data) + pad
        parts[0] = _PREAMBLE.pack(MAGIC, version, len(header), zlib.crc32(header), 0, size)
        return b"".join(parts), blob_checksum(header)


@dataclass(frozen=True)
class BlobEntry:
    """One array of an episode file, as its header's ``arrays[key]`` describes it.

    Built by :func:`parse_header` once every field is checked (and by the writer to
    produce that JSON), so readers use typed, validated fields instead of JSON lookups.

    Attributes:
        key: the array's key.
        spec: dtype and whole shape (the episode length first).
        codecs: the codec chain as JSON (resolved by :meth:`chain` when decoding, so an
            unregistered codec is reported by the read that needs it).
        offset: where the blob starts, counted from the header's ``data_start``.
        nbytes: bytes of the blob; ``raw_nbytes``: of the decoded array.
        checksum: BLAKE2b-128 of the blob (:func:`blob_checksum`).

    Examples:
        >>> e = BlobEntry("actions", ArraySpec("float32", (4, 7)), [{"name": "bytes"}],
        ...               offset=128, nbytes=112, raw_nbytes=112, checksum="0" * 32)
        >>> e.start(data_start=320), e.end(data_start=320)
        (448, 560)
    """

    key: str
    spec: ArraySpec
    codecs: list[dict[str, Any]]
    offset: int
    nbytes: int
    raw_nbytes: int
    checksum: str

    def start(self, data_start: int) -> int:
        """Absolute file offset of the blob's first byte."""
        return data_start + self.offset

    def end(self, data_start: int) -> int:
        """Absolute file offset just past the blob's last byte."""
        return data_start + self.offset + self.nbytes

    def chain(self) -> CodecChain:
        """The codec chain (raises ``UnknownCodecError`` for an unregistered name)."""
        return chain_from_json(self.codecs)

    def to_json(self) -> dict[str, Any]:
        """The header's JSON entry (field order as written)."""
        return {
            **self.spec.to_json(),
            "codecs": self.codecs,
            "offset": self.offset,
            "nbytes": self.nbytes,
            "raw_nbytes": self.raw_nbytes,
            "checksum": self.checksum,
        }


@dataclass(frozen=True)
class EpisodeHeader:
    """A parsed and checked episode header; ``blobs`` in file-header order.

    ``stages`` holds, per key whose chain starts with column codecs, the checked
    ``alias`` / ``constant`` stage; ``version`` is the file's format version.
    """

    file: str
    length: int
    data_start: int
    file_size: int
    header_nbytes: int
    checksum: str
    blobs: Mapping[str, BlobEntry]
    metadata: Mapping[str, Any]
    preset: str
    stages: Mapping[str, ColumnStage] = field(default_factory=dict)
    version: int = 1

    def blob(self, data: bytes | memoryview, key: str) -> memoryview:
        """Key ``key``'s blob inside ``data``, the whole file's bytes (no copy)."""
        entry = self.blobs[key]
        return memoryview(data)[entry.start(self.data_start) : entry.end(self.data_start)]

    def blob_keys(self, keys: Iterable[str]) -> list[str]:
        """The keys whose blobs decoding ``keys`` reads, in file order: ``keys`` and the
        keys their aliases repeat (one level: an alias never points at an alias).

        Raises:
            KeyError: a key not in the episode.
        """
        wanted = set()
        for key in keys:
            if key not in self.blobs:
                raise KeyError(f"{self.file}: no key {key!r}; the episode has {sorted(self.blobs)}")
            wanted.add(key)
            stage = self.stages.get(key)
            if stage is not None and stage.alias is not None:
                wanted.update(stage.alias.source_keys)
        return [key for key in self.blobs if key in wanted]


def parse_preamble(file: str, data: bytes | memoryview, actual_size: int) -> tuple[int, int, int]:
    """Check the 32-byte preamble; returns ``(header_length, header_crc, file_size)``."""
    if len(data) < PREAMBLE_SIZE:
        raise CorruptEpisodeError(
            f"{file}: truncated: {actual_size} bytes, shorter than the {PREAMBLE_SIZE}-byte "
            "preamble of a Knonik episode file"
        )
    magic, version, header_len, header_crc, reserved, size = _PREAMBLE.unpack_from(data)
    if magic != MAGIC:
        raise CorruptEpisodeError(
            f"{file}: not a Knonik episode file: magic {bytes(magic)!r}, expected {MAGIC!r}"
        )
    if version not in SUPPORTED_FORMAT_VERSIONS:
        raise UnsupportedFormatVersionError(
            f"{file}: episode format version {version} is not supported; this library reads "
            f"versions {', '.join(map(str, SUPPORTED_FORMAT_VERSIONS))}. Upgrade knonik-torchrl "
            "or re-convert the dataset."
        )
    if reserved != 0:
        raise CorruptEpisodeError(
            f"{file}: corrupt preamble: reserved field is {reserved}, expected 0"
        )
    if size != actual_size:
        raise CorruptEpisodeError(
            f"{file}: truncated or corrupt: file is {actual_size} bytes, the preamble expects {size}"  # noqa: E501
        )
    if PREAMBLE_SIZE + header_len > size:
        raise CorruptEpisodeError(
            f"{file}: corrupt preamble: header length {header_len} exceeds the file size {size}"
        )
    if header_len > MAX_HEADER_NBYTES:
        raise CorruptEpisodeError(
            f"{file}: corrupt preamble: header length {header_len} exceeds the limit of "
            f"{MAX_HEADER_NBYTES} bytes"
        )
    return header_len, header_crc, size


def _int_field(obj: Mapping[str, Any], name: str, where: str, *, minimum: int = 0) -> int:
    if name not in obj:
        raise CorruptEpisodeError(f"{where}: missing field {name!r}")
    value = obj[name]
    if not _is_int(value) or value < minimum:
        raise CorruptEpisodeError(
            f"{where}: field {name!r} is {_short(value)}, expected an integer >= {minimum}"
        )
    return int(value)


def _check_codecs(codecs: object, where: str) -> None:
    if not isinstance(codecs, list) or not codecs:
        raise CorruptEpisodeError(
            f"{where}: field 'codecs' is {_short(codecs)}, expected a non-empty list of "
            '{"name": ..., "configuration": {...}} objects'
        )
    for item in codecs:
        if (
            not isinstance(item, dict)
            or not isinstance(item.get("name"), str)
            or not isinstance(item.get("configuration", {}), dict)
        ):
            raise CorruptEpisodeError(
                f"{where}: codec {_short(item)} is not a "
                '{"name": str, "configuration": {...}} object'
            )


def _check_entry(file: str, key: object, entry: object, length: int) -> BlobEntry:
    """Check one ``arrays`` entry of a header; returns it typed."""
    try:
        check_key(key)
    except InvalidEpisodeError:
        raise CorruptEpisodeError(
            f"{file}: corrupt header: key {_short(key)} is not a '/'-separated path"
        ) from None
    where = f"{file}: key {key!r}: corrupt header"
    if not isinstance(entry, dict):
        raise CorruptEpisodeError(f"{where}: expected an object, got {_short(entry)}")
    spec = ArraySpec.from_json(entry, where=where)
    if not spec.shape or spec.shape[0] != length:
        raise CorruptEpisodeError(
            f"{where}: shape {list(spec.shape)} does not start with the episode length {length}"
        )
    raw_nbytes = _int_field(entry, "raw_nbytes", where)
    if raw_nbytes != spec.nbytes:
        raise CorruptEpisodeError(
            f"{where}: field 'raw_nbytes' is {raw_nbytes}, expected {spec.nbytes} for "
            f"shape {list(spec.shape)} of {spec.dtype}"
        )
    offset = _int_field(entry, "offset", where)
    if offset % ALIGNMENT:
        raise CorruptEpisodeError(
            f"{where}: field 'offset' is {offset}, expected a multiple of {ALIGNMENT}"
        )
    nbytes = _int_field(entry, "nbytes", where)
    checksum = entry.get("checksum")
    if not isinstance(checksum, str) or not _CHECKSUM.fullmatch(checksum):
        raise CorruptEpisodeError(
            f"{where}: field 'checksum' is {_short(checksum)}, expected 32 lowercase hex digits"
        )
    codecs = entry.get("codecs")
    _check_codecs(codecs, where)
    return BlobEntry(
        key=str(key),
        spec=spec,
        codecs=codecs,  # type: ignore[arg-type]  # checked by _check_codecs
        offset=offset,
        nbytes=nbytes,
        raw_nbytes=raw_nbytes,
        checksum=checksum,
    )


def header_json(file: str, stored: bytes | memoryview, version: int) -> bytes:
    """The JSON bytes of a header as stored after the preamble (``header length`` bytes).

    Version 3 may store a zstd frame of the JSON (:class:`EncodedEpisode.to_bytes`),
    told apart by its magic; it must record its decompressed size, at most
    :data:`MAX_HEADER_NBYTES` (checked before anything is allocated), and decompress
    to exactly that with nothing after it. Other versions, and plain JSON in version 3,
    are returned as they are.

    Raises:
        CorruptEpisodeError: a frame that declares no size or too large a one, or does
            not decompress (truncated, corrupt, trailing bytes); names the file and size.

    Examples:
        >>> import zstandard
        >>> header_json("ep.knk", zstandard.compress(b'{"length": 3}'), 3)
        b'{"length": 3}'
        >>> header_json("ep.knk", zstandard.compress(b"{}")[:-1], 3)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.CorruptEpisodeError: ep.knk: corrupt compressed header: cannot decompress its 10-byte zstd frame (declaring 2 bytes): ...
    """  # noqa: E501
    data = bytes(stored)
    if version < 3 or not data.startswith(_ZSTD_MAGIC):
        return data
    where = f"{file}: corrupt compressed header"
    try:
        declared = zstandard.frame_content_size(data)
    except zstandard.ZstdError as exc:
        raise CorruptEpisodeError(f"{where}: {len(data)}-byte zstd frame: {exc}") from None
    if declared < 0:
        raise CorruptEpisodeError(
            f"{where}: its {len(data)}-byte zstd frame records no decompressed size; a "
            f"header frame must record one of at most {MAX_HEADER_NBYTES} bytes"
        )
    if declared > MAX_HEADER_NBYTES:
        raise CorruptEpisodeError(
            f"{where}: its {len(data)}-byte zstd frame declares {declared} decompressed "
            f"bytes, more than the limit of {MAX_HEADER_NBYTES} bytes"
        )
    try:
        out = zstandard.ZstdDecompressor().decompress(
            data, max_output_size=max(declared, 1), allow_extra_data=False
        )
    except zstandard.ZstdError as exc:
        raise CorruptEpisodeError(
            f"{where}: cannot decompress its {len(data)}-byte zstd frame (declaring "
            f"{declared} bytes): {exc}"
        ) from None
    if len(out) != declared:
        raise CorruptEpisodeError(
            f"{where}: its zstd frame decompressed to {len(out)} bytes, but declares {declared}"
        )
    return out


def parse_header(
    file: str, preamble_and_header: bytes | memoryview, actual_size: int
) -> EpisodeHeader:
    """Parse and check the preamble and JSON header (``preamble_and_header`` starts at 0).

    Every field a reader uses is checked (see the module docstring) before anything is
    allocated from it; codec names and configurations are resolved when a blob is decoded.

    Raises:
        CorruptEpisodeError: truncated, corrupt or malformed (names the file, key, field
            and value).
        UnsupportedFormatVersionError: another format version.
    """
    header_len, header_crc, size = parse_preamble(file, preamble_and_header, actual_size)
    raw = bytes(preamble_and_header[PREAMBLE_SIZE : PREAMBLE_SIZE + header_len])
    if len(raw) != header_len:
        raise CorruptEpisodeError(f"{file}: truncated header: {len(raw)} of {header_len} bytes")
    if zlib.crc32(raw) != header_crc:
        raise CorruptEpisodeError(
            f"{file}: corrupt header: CRC-32 {zlib.crc32(raw):08x}, expected {header_crc:08x}"
        )
    text = header_json(file, raw, int(_PREAMBLE.unpack_from(preamble_and_header)[1]))
    try:
        obj = loads_json(text.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:  # JSONDecodeError, huge ints
        raise CorruptEpisodeError(f"{file}: corrupt header JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise CorruptEpisodeError(
            f"{file}: corrupt header: expected a JSON object, got {_short(obj)}"
        )
    version = int(_PREAMBLE.unpack_from(preamble_and_header)[1])  # checked by parse_preamble
    if obj.get("format_version") != version:
        raise UnsupportedFormatVersionError(
            f"{file}: header format version {_short(obj.get('format_version'))} is not "
            f"supported; expected {version}, the version of the file's preamble"
        )
    where = f"{file}: corrupt header"
    length = _int_field(obj, "length", where, minimum=1)  # writers refuse empty episodes
    arrays = obj.get("arrays")
    if not isinstance(arrays, dict) or not arrays:
        raise CorruptEpisodeError(
            f"{where}: field 'arrays' is {_short(arrays)}, expected a non-empty object"
        )
    metadata = obj.get("metadata", {})
    if not isinstance(metadata, dict):
        raise CorruptEpisodeError(
            f"{where}: field 'metadata' is {_short(metadata)}, expected an object"
        )
    preset = obj.get("preset", "")
    if not isinstance(preset, str):
        raise CorruptEpisodeError(f"{where}: field 'preset' is {_short(preset)}, expected a string")
    data_start = _align(PREAMBLE_SIZE + header_len)
    blobs: dict[str, BlobEntry] = {}
    for key, entry in arrays.items():
        blob = blobs[key] = _check_entry(file, key, entry, length)
        end = blob.end(data_start)
        if end > size:
            raise CorruptEpisodeError(
                f"{file}: key {key!r}: blob ends at byte {end}, past the end of the file ({size})"
            )
    spans = sorted((b.offset, b.offset + b.nbytes, b.key) for b in blobs.values())
    for (_, prev_end, prev_key), (start, _, key) in itertools.pairwise(spans):
        if start < prev_end:
            raise CorruptEpisodeError(
                f"{file}: key {key!r}: corrupt header: blob at offset {start} overlaps the blob "
                f"of key {prev_key!r}, which ends at offset {prev_end}"
            )
    stages = check_stages(
        file,
        {k: b.spec for k, b in blobs.items()},
        {k: b.codecs for k, b in blobs.items()},
        version=version,
    )
    return EpisodeHeader(
        file=file,
        length=length,
        data_start=data_start,
        file_size=size,
        header_nbytes=header_len,
        checksum=blob_checksum(raw),
        blobs=blobs,
        metadata=metadata,
        preset=preset,
        stages=stages,
        version=version,
    )


def decode_blob(
    header: EpisodeHeader, key: str, blob: bytes | memoryview, *, verify: bool = True
) -> np.ndarray:
    """Check a blob against its checksum and decode it.

    A key whose columns repeat other columns (an ``alias`` stage) needs its source keys'
    blobs as well: decode it with :func:`decode_keys`.

    Raises:
        CorruptEpisodeError: the blob is short, fails its checksum or does not decode.
        UnknownCodecError: the chain names a codec that is not registered.
        CodecError: ``key`` has an ``alias`` stage.
    """
    stage = header.stages.get(key)
    if stage is not None and stage.alias is not None:
        raise CodecError(
            f"{header.file}: key {key!r} repeats columns of {list(stage.alias.source_keys)}; "
            "decode it with decode_keys(header, keys, blobs), which reads those blobs too"
        )
    partial = _decode_stored(header, key, blob, verify=verify)
    return partial if stage is None else stage.resolve(partial, {})


def decode_keys(
    header: EpisodeHeader,
    keys: Iterable[str],
    blobs: Mapping[str, bytes | memoryview],
    *,
    verify: bool = True,
) -> dict[str, np.ndarray]:
    """Decode ``keys`` from their blobs, resolving ``alias`` columns: ``{key: array}``.

    ``blobs`` holds (at least) the blobs of :meth:`EpisodeHeader.blob_keys` ``(keys)``:
    each is checked against its checksum (``verify``) and decoded once, then every
    alias column is copied from its source. The arrays do not share memory.

    Raises:
        KeyError: a key not in the episode, or a needed blob missing from ``blobs``.
        CorruptEpisodeError: a blob is short, fails its checksum or does not decode.
        UnknownCodecError: a chain names a codec that is not registered.
    """
    keys = list(keys)
    needed = header.blob_keys(keys)
    missing = [k for k in needed if k not in blobs]
    if missing:
        raise KeyError(
            f"{header.file}: decoding {keys} needs the blobs of {needed}; missing {missing}"
        )
    partials = {k: _decode_stored(header, k, blobs[k], verify=verify) for k in needed}
    out: dict[str, np.ndarray] = {}
    for key in keys:
        stage = header.stages.get(key)
        out[key] = partials[key] if stage is None else stage.resolve(partials[key], partials)
    return out


def _decode_stored(
    header: EpisodeHeader, key: str, blob: bytes | memoryview, *, verify: bool
) -> np.ndarray:
    """Key ``key``'s array, or for a key with a column stage its ``(T, C)`` partial array
    (the alias columns zero)."""
    entry = header.blobs[key]
    if len(blob) != entry.nbytes:
        raise CorruptEpisodeError(
            f"{header.file}: key {key!r}: truncated blob: {len(blob)} of {entry.nbytes} bytes"
        )
    if verify:
        actual = blob_checksum(blob)
        if actual != entry.checksum:
            raise CorruptEpisodeError(
                f"{header.file}: key {key!r}: checksum mismatch: blob hashes to {actual}, header "
                f"expects {entry.checksum}; the file is corrupt, restore or re-convert it"
            )
    stage = header.stages.get(key)
    try:
        if stage is None:
            return decode_chain(entry.chain(), bytes(blob), entry.spec)
        stored = decode_chain(entry.chain()[stage.lead :], bytes(blob), stage.stored)
        return stage.partial(stored)
    except CodecError as exc:
        raise CorruptEpisodeError(f"{header.file}: key {key!r}: cannot decode: {exc}") from None


def check_padding(header: EpisodeHeader, data: bytes | memoryview) -> None:
    """Check that every byte outside the header and blobs is zero (whole-file reads)."""
    view = memoryview(data)
    spans: list[tuple[int, int]] = []
    spans.append((PREAMBLE_SIZE + header.header_nbytes, header.data_start))
    pos = header.data_start
    for entry in sorted(header.blobs.values(), key=lambda e: (e.offset, e.nbytes)):
        spans.append((pos, entry.start(header.data_start)))
        pos = entry.end(header.data_start)
    spans.append((pos, header.file_size))
    for lo, hi in spans:
        if hi > lo and any(view[lo:hi]):
            raise CorruptEpisodeError(
                f"{header.file}: corrupt padding: non-zero bytes in [{lo}, {hi}) where zeros are expected"  # noqa: E501
            )
