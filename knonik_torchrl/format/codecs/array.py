"""Exactly invertible codecs for numeric arrays: raw bytes, byte shuffle, delta, zigzag,
zstd and LZMA."""

from __future__ import annotations

import lzma
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import zstandard

from knonik_torchrl.errors import CodecError
from knonik_torchrl.format.codecs.base import Codec, register_codec
from knonik_torchrl.format.spec import ArraySpec

__all__ = ["Bytes", "Shuffle", "Delta", "ZigZag", "Zstd", "Lzma"]


def _columns_first(array: np.ndarray, order: str) -> np.ndarray:
    """``order="F"`` stores each per-step feature as one contiguous time series."""
    if order == "F" and array.ndim > 1:
        return np.ascontiguousarray(array.reshape(array.shape[0], -1).T)
    return np.ascontiguousarray(array)


def _from_columns(flat: np.ndarray, spec: ArraySpec, order: str) -> np.ndarray:
    if order == "F" and len(spec.shape) > 1:
        t = spec.shape[0]
        return np.ascontiguousarray(flat.reshape(-1, t).T).reshape(spec.shape)
    return flat.reshape(spec.shape)


def _check_size(data: bytes | memoryview, spec: ArraySpec, name: str) -> None:
    if len(data) != spec.nbytes:
        raise CodecError(
            f"codec {name!r}: got {len(data)} bytes, expected {spec.nbytes} for {spec}"
        )


def _check_order(order: str, name: str) -> None:
    if order not in ("C", "F"):
        raise CodecError(f"codec {name!r}: order must be 'C' or 'F', got {order!r}")


@register_codec
@dataclass(frozen=True)
class Bytes(Codec):
    """Array -> its little-endian bytes (``order="F"``: feature-major, time innermost).

    Examples:
        >>> x = np.arange(6, dtype=np.int16).reshape(3, 2)
        >>> Bytes(order="F").encode(x)
        b'\\x00\\x00\\x02\\x00\\x04\\x00\\x01\\x00\\x03\\x00\\x05\\x00'
    """

    name: ClassVar[str] = "bytes"
    kind: ClassVar[str] = "array_to_bytes"
    order: str = "C"

    def __post_init__(self) -> None:
        _check_order(self.order, self.name)

    def encode(self, data: np.ndarray) -> bytes:
        return _columns_first(data, self.order).tobytes()

    def decode(self, data: bytes, spec: ArraySpec) -> np.ndarray:
        _check_size(data, spec, self.name)
        flat = np.frombuffer(data, dtype=spec.np_dtype.newbyteorder("<"))
        return _from_columns(flat, spec, self.order).astype(spec.np_dtype, copy=False)


@register_codec
@dataclass(frozen=True)
class Shuffle(Codec):
    """Byte shuffle: byte 0 of every element, then byte 1, ... (what Blosc/HDF5 call shuffle).

    Floats that change slowly share sign/exponent bytes, which zstd then finds.
    ``msb_first=True`` writes the planes from the most significant byte down, so the
    near-constant sign/exponent planes come first (0.2% smaller low-dim blobs on
    LIBERO after a delta); the configuration names it only when set, so the JSON of
    the default is what older files hold.

    Examples:
        >>> Shuffle().encode(np.array([1, 2], dtype=np.uint16))
        b'\\x01\\x02\\x00\\x00'
        >>> Shuffle(msb_first=True).encode(np.array([1, 2], dtype=np.uint16))
        b'\\x00\\x00\\x01\\x02'
        >>> Shuffle().to_json(), Shuffle(order="F", msb_first=True).to_json()["configuration"]
        ({'name': 'shuffle', 'configuration': {'order': 'C'}}, {'order': 'F', 'msb_first': True})
    """

    name: ClassVar[str] = "shuffle"
    kind: ClassVar[str] = "array_to_bytes"
    order: str = "C"
    msb_first: bool = False

    def __post_init__(self) -> None:
        _check_order(self.order, self.name)
        if not isinstance(self.msb_first, bool):
            raise CodecError(
                f"codec 'shuffle': msb_first must be true or false, got {self.msb_first!r}"
            )

    def to_json(self) -> dict[str, Any]:
        config: dict[str, Any] = {"order": self.order}
        if self.msb_first:
            config["msb_first"] = True
        return {"name": self.name, "configuration": config}

    def encode(self, data: np.ndarray) -> bytes:
        flat = _columns_first(data, self.order).reshape(-1)
        size = flat.dtype.itemsize
        planes = flat.view(np.uint8).reshape(-1, size).T
        return np.ascontiguousarray(planes[::-1] if self.msb_first else planes).tobytes()

    def decode(self, data: bytes, spec: ArraySpec) -> np.ndarray:
        _check_size(data, spec, self.name)
        size = spec.np_dtype.itemsize
        planes = np.frombuffer(data, dtype=np.uint8).reshape(size, -1)  # a view, no copy
        if self.msb_first:
            planes = planes[::-1]
        out = np.empty(spec.shape, dtype=spec.np_dtype.newbyteorder("<"))
        if self.order == "F" and len(spec.shape) > 1:
            # planes[b, f * T + t] is byte b of element (t, f): one pass into C order
            t = spec.shape[0]
            dst = out.reshape(t, -1).view(np.uint8).reshape(t, -1, size)
            dst[...] = planes.reshape(size, -1, t).transpose(2, 1, 0)
        else:
            out.reshape(-1).view(np.uint8).reshape(-1, size)[...] = planes.T
        return out.astype(spec.np_dtype, copy=False)


_UINT = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}


class _BitsCodec(Codec):
    """An ``array_to_array`` codec whose decode rewrites the unsigned-integer view of its
    input in place (:meth:`_undo`), on a copy unless the caller gave the input up."""

    def decode(self, data: np.ndarray, spec: ArraySpec) -> np.ndarray:
        return self.decode_in_place(np.array(data, order="C"), spec)

    def decode_in_place(self, data: np.ndarray, spec: ArraySpec) -> np.ndarray:
        if not (data.flags.c_contiguous and data.flags.writeable):
            data = np.array(data, order="C")
        return self._undo(data.view(_UINT[data.dtype.itemsize])).view(spec.np_dtype)

    def _undo(self, bits: np.ndarray) -> np.ndarray:
        raise NotImplementedError


@register_codec
@dataclass(frozen=True)
class Delta(_BitsCodec):
    """Delta of the raw bit patterns along time (modular ``sub`` or ``xor``); exact for floats.

    The first step is kept, each later step is replaced by its difference from the step
    before, computed on the unsigned integer view so that decoding is exact.

    Examples:
        >>> x = np.array([10, 12, 15], dtype=np.int32)
        >>> Delta().encode(x)
        array([10,  2,  3], dtype=int32)
        >>> Delta().decode(Delta().encode(x), ArraySpec.of(x))
        array([10, 12, 15], dtype=int32)
    """

    name: ClassVar[str] = "delta"
    kind: ClassVar[str] = "array_to_array"
    op: str = "sub"

    def __post_init__(self) -> None:
        if self.op not in ("sub", "xor"):
            raise CodecError(f"codec 'delta': op must be 'sub' or 'xor', got {self.op!r}")

    def encode(self, data: np.ndarray) -> np.ndarray:
        bits = np.ascontiguousarray(data).view(_UINT[data.dtype.itemsize])
        out = bits.copy()
        if self.op == "sub":
            np.subtract(bits[1:], bits[:-1], out=out[1:])
        else:
            np.bitwise_xor(bits[1:], bits[:-1], out=out[1:])
        return out.view(data.dtype)

    def _undo(self, bits: np.ndarray) -> np.ndarray:
        if self.op == "sub":
            np.cumsum(bits, axis=0, dtype=bits.dtype, out=bits)
        else:
            np.bitwise_xor.accumulate(bits, axis=0, out=bits)
        return bits


_SIGNED = {1: np.int8, 2: np.int16, 4: np.int32, 8: np.int64}


@register_codec
@dataclass(frozen=True)
class ZigZag(_BitsCodec):
    """Zigzag map of the bit patterns read as signed integers: 0, -1, 1, -2 -> 0, 1, 2, 3.

    After a :class:`Delta`, small negative differences are all-ones bit patterns; zigzag
    makes them small positive ones, so the high byte planes of a shuffle are zeros
    whatever the sign (1.1% smaller ``states`` blobs on LIBERO than the delta alone).
    Exact for every dtype (it works on the bit patterns).

    Examples:
        >>> x = np.array([0, -1, 1, -2, 127, -128], dtype=np.int8)
        >>> ZigZag().encode(x).view(np.uint8)
        array([  0,   1,   2,   3, 254, 255], dtype=uint8)
        >>> ZigZag().decode(ZigZag().encode(x), ArraySpec.of(x))
        array([   0,   -1,    1,   -2,  127, -128], dtype=int8)
    """

    name: ClassVar[str] = "zigzag"
    kind: ClassVar[str] = "array_to_array"

    def encode(self, data: np.ndarray) -> np.ndarray:
        signed = np.ascontiguousarray(data).view(_SIGNED[data.dtype.itemsize])
        bits = signed.itemsize * 8 - 1
        out = np.left_shift(signed, 1)
        out ^= np.right_shift(signed, bits)
        return out.view(data.dtype)

    def _undo(self, bits: np.ndarray) -> np.ndarray:
        low = (bits & 1).view(_SIGNED[bits.itemsize])
        np.right_shift(bits, 1, out=bits)
        bits ^= np.negative(low).view(bits.dtype)
        return bits


@register_codec
@dataclass(frozen=True)
class Zstd(Codec):
    """zstd compression of bytes (levels 1-22; 19+ for archives, decode speed is flat).

    Examples:
        >>> z = Zstd(level=3)
        >>> z.decode(z.encode(b"abc" * 100), ArraySpec("uint8", (300,)))[:6]
        b'abcabc'
    """

    name: ClassVar[str] = "zstd"
    kind: ClassVar[str] = "bytes_to_bytes"
    level: int = 19

    def __post_init__(self) -> None:
        level = self.level
        if isinstance(level, bool) or not isinstance(level, int) or not -7 <= level <= 22:
            raise CodecError(f"codec 'zstd': level must be an integer in [-7, 22], got {level!r}")

    def encode(self, data: bytes) -> bytes:
        return zstandard.ZstdCompressor(level=self.level).compress(data)

    def decode(self, data: bytes, spec: ArraySpec) -> bytes:
        """Decompress at most ``spec.nbytes`` bytes (what the array->bytes codec takes).

        One-shot decompression writes straight into a bytes object of the frame's
        recorded content size: no second buffer (a streaming reader would add zstd's
        window buffer on top of the output). That size is checked against ``spec``
        first, so a small frame that claims gigabytes is refused before anything is
        allocated; a frame without a recorded size gets an output of ``spec.nbytes``
        and fails as soon as it would write past it. Trailing data is refused.
        """
        limit = spec.nbytes
        try:
            declared = zstandard.frame_content_size(data)
        except zstandard.ZstdError as exc:
            raise CodecError(f"codec 'zstd': cannot decompress {len(data)} bytes: {exc}") from None
        if declared > limit:
            raise CodecError(
                f"codec 'zstd': frame of {len(data)} bytes declares {declared} decompressed "
                f"bytes, more than the {limit} expected for {spec}"
            )
        try:
            # max_output_size bounds frames without a recorded size (0 would mean no bound)
            return zstandard.ZstdDecompressor().decompress(
                data, max_output_size=max(limit, 1), allow_extra_data=False
            )
        except zstandard.ZstdError as exc:
            raise CodecError(f"codec 'zstd': cannot decompress {len(data)} bytes: {exc}") from None


#: largest LZMA dictionary the codec uses: 8 MiB (a decoder allocates it, an encoder
#: about 11x it; low-dim arrays are far smaller, byte planes gain nothing from more).
MAX_LZMA_DICT = 8 << 20


def _lzma_filters(nbytes: int, level: int | None = None) -> list[dict[str, Any]]:
    """Raw LZMA2 filters for an input of ``nbytes``: the dictionary is the input's size
    rounded up to a power of two (4 KiB to :data:`MAX_LZMA_DICT`), so the decoder, which
    derives it the same way from the declared size, never allocates more than that."""
    dict_size = min(max(4096, 1 << max(nbytes - 1, 1).bit_length()), MAX_LZMA_DICT)
    lzma2: dict[str, Any] = {"id": lzma.FILTER_LZMA2, "dict_size": dict_size}
    if level is not None:  # byte planes: no literal-position context (measured)
        lzma2.update(preset=level | lzma.PRESET_EXTREME, lc=1, lp=0, pb=0)
    return [lzma2]


@register_codec
@dataclass(frozen=True)
class Lzma(Codec):
    """LZMA2 (raw, as in ``xz -9e`` without the container) compression of bytes.

    Its context-modelling range coder takes the partly predictable byte planes of
    floating-point logs about 0.7% below zstd 19 (LIBERO ``states`` after delta,
    zigzag and shuffle), but decodes some 50x slower (about 30 MB/s: 4 ms for one
    LIBERO episode's ``states``), so a preset lists it beside zstd for low-dim arrays
    only. The stream has no header: the dictionary follows from the declared size.

    Examples:
        >>> z = Lzma()
        >>> z.decode(z.encode(b"abc" * 100), ArraySpec("uint8", (300,)))[:6]
        b'abcabc'
    """

    name: ClassVar[str] = "lzma"
    kind: ClassVar[str] = "bytes_to_bytes"
    level: int = 9

    def __post_init__(self) -> None:
        level = self.level
        if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level <= 9:
            raise CodecError(f"codec 'lzma': level must be an integer in [0, 9], got {level!r}")

    def decode_workspace(self, spec: ArraySpec) -> int:
        return int(_lzma_filters(spec.nbytes)[0]["dict_size"])

    def encode(self, data: bytes) -> bytes:
        filters = _lzma_filters(len(data), self.level)
        return lzma.compress(bytes(data), format=lzma.FORMAT_RAW, filters=filters)

    def decode(self, data: bytes, spec: ArraySpec) -> bytes:
        """Decompress at most ``spec.nbytes`` bytes; a stream that is truncated, holds
        more or is followed by other bytes is refused."""
        limit = spec.nbytes
        decoder = lzma.LZMADecompressor(lzma.FORMAT_RAW, filters=_lzma_filters(limit))
        try:
            out = decoder.decompress(bytes(data), max_length=limit)
        except lzma.LZMAError as exc:
            raise CodecError(f"codec 'lzma': cannot decompress {len(data)} bytes: {exc}") from None
        if not decoder.eof:
            what = "is truncated" if decoder.needs_input else f"holds more than {limit} bytes"
            raise CodecError(
                f"codec 'lzma': the {len(data)}-byte stream {what}; expected {limit} bytes "
                f"for {spec}"
            )
        if decoder.unused_data:
            raise CodecError(
                f"codec 'lzma': {len(decoder.unused_data)} byte(s) after the end of the stream"
            )
        return out
