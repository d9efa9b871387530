"""Array specifications and validation of the arrays handed to a writer."""

from __future__ import annotations

import math
import operator
import reprlib
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from knonik_torchrl.errors import CorruptEpisodeError, InvalidEpisodeError

__all__ = [
    "ArraySpec",
    "SUPPORTED_DTYPES",
    "MAX_ARRAY_NBYTES",
    "MAX_NDIM",
    "validate_arrays",
    "check_lengths",
    "check_key",
    "stream_kind",
    "as_index",
]

#: dtypes an episode may hold (stored little-endian).
SUPPORTED_DTYPES = (
    "bool",
    "int8", "int16", "int32", "int64",
    "uint8", "uint16", "uint32", "uint64",
    "float16", "float32", "float64",
)  # fmt: skip

#: smallest height and width for an array to count as an image stream.
MIN_IMAGE_SIZE = 16

#: largest array (whole episode, decoded) a file may declare: 64 GiB. Readers allocate
#: only sizes that passed this check.
MAX_ARRAY_NBYTES = 64 << 30

#: most dimensions an array may declare (numpy's historical limit).
MAX_NDIM = 32


def as_index(value: object) -> int:
    """``value`` as an int: an ``int``, a numpy integer or anything with ``__index__``;
    bools (``True`` is an int) and floats (which ``int()`` would truncate) are a bare
    ``TypeError`` for the caller to name.

    Examples:
        >>> as_index(np.int64(3))
        3
        >>> as_index(2.5)
        Traceback (most recent call last):
        ...
        TypeError
    """
    if isinstance(value, bool | np.bool_):
        raise TypeError
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError from None


def _is_int(value: object) -> bool:
    """A JSON integer: ``int`` but not ``bool`` (``true`` would pass ``isinstance(_, int)``)."""
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class ArraySpec:
    """dtype name and shape of an array (per step in a schema, whole in a codec call).

    Examples:
        >>> ArraySpec("uint8", (128, 128, 3))
        ArraySpec(dtype='uint8', shape=(128, 128, 3))
        >>> ArraySpec.of(np.zeros((4, 7))).to_json()
        {'dtype': 'float64', 'shape': [4, 7]}
    """

    dtype: str
    shape: tuple[int, ...]

    @classmethod
    def of(cls, array: np.ndarray) -> ArraySpec:
        """The spec of ``array``."""
        return cls(np.dtype(array.dtype).name, tuple(int(s) for s in array.shape))

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype)

    @property
    def nbytes(self) -> int:
        # exact Python integers: an int64 product could wrap around for hostile shapes
        return math.prod(int(s) for s in self.shape) * self.np_dtype.itemsize

    def to_json(self) -> dict:
        return {"dtype": self.dtype, "shape": list(self.shape)}

    @classmethod
    def from_json(cls, obj: object, *, where: str = "array spec") -> ArraySpec:
        """Parse and check ``{"dtype": ..., "shape": [...]}`` read from a file.

        The dtype must be one of :data:`SUPPORTED_DTYPES` (by name: native byte order,
        which the codecs decode explicitly from little-endian); the shape a list of at
        most :data:`MAX_NDIM` non-negative integers whose size is at most
        :data:`MAX_ARRAY_NBYTES`. Nothing is allocated.

        Args:
            obj: the JSON object.

        Keyword Args:
            where: what the spec belongs to, for messages (e.g. ``"ep.knk: key 'actions'"``).

        Raises:
            CorruptEpisodeError: a missing or malformed field (names ``where``, the field
                and the bad value).

        Examples:
            >>> ArraySpec.from_json({"dtype": "float32", "shape": [10, 7]})
            ArraySpec(dtype='float32', shape=(10, 7))
            >>> ArraySpec.from_json({"dtype": "object", "shape": [3]}, where="ep.knk: key 'x'")
            Traceback (most recent call last):
            ...
            knonik_torchrl.errors.CorruptEpisodeError: ep.knk: key 'x': unsupported dtype 'object'; expected one of bool, int8, int16, int32, int64, uint8, uint16, uint32, uint64, float16, float32, float64
        """  # noqa: E501
        if not isinstance(obj, Mapping):
            raise CorruptEpisodeError(
                f"{where}: expected an object with 'dtype' and 'shape', got {_short(obj)}"
            )
        for name in ("dtype", "shape"):
            if name not in obj:
                raise CorruptEpisodeError(f"{where}: missing field {name!r}")
        dtype, shape = obj["dtype"], obj["shape"]
        if not isinstance(dtype, str) or dtype not in SUPPORTED_DTYPES:
            raise CorruptEpisodeError(
                f"{where}: unsupported dtype {_short(dtype)}; expected one of "
                f"{', '.join(SUPPORTED_DTYPES)}"
            )
        if not isinstance(shape, list) or not all(_is_int(s) and s >= 0 for s in shape):
            raise CorruptEpisodeError(
                f"{where}: shape {_short(shape)} is not a list of non-negative integers"
            )
        if len(shape) > MAX_NDIM:
            raise CorruptEpisodeError(
                f"{where}: shape has {len(shape)} dimensions, at most {MAX_NDIM} are supported"
            )
        spec = cls(dtype, tuple(shape))
        if spec.nbytes > MAX_ARRAY_NBYTES:
            raise CorruptEpisodeError(
                f"{where}: shape {shape} of {dtype} is {spec.nbytes} bytes, more than the "
                f"{MAX_ARRAY_NBYTES} bytes (64 GiB) an array may hold"
            )
        return spec


_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 60
_REPR.maxlist = _REPR.maxdict = 8


def _short(value: object) -> str:
    """A bounded ``repr`` of a value read from a file, for messages (a hostile header may
    hold a 60 MiB string)."""
    return _REPR.repr(value)


def stream_kind(spec: ArraySpec) -> str:
    """Classify a whole-episode array ``(T, ...)`` as ``rgb``, ``gray``, ``depth`` or ``array``.

    Examples:
        >>> stream_kind(ArraySpec("uint8", (10, 128, 128, 3)))
        'rgb'
        >>> stream_kind(ArraySpec("uint16", (10, 64, 64, 1)))
        'depth'
        >>> stream_kind(ArraySpec("float64", (10, 7)))
        'array'
    """
    step = spec.shape[1:]
    image_like = len(step) in (2, 3) and min(step[:2]) >= MIN_IMAGE_SIZE
    if not image_like:
        return "array"
    channels = step[2] if len(step) == 3 else 1
    if spec.dtype == "uint8" and channels == 3:
        return "rgb"
    if spec.dtype == "uint8" and channels == 1:
        return "gray"
    if spec.dtype == "uint16" and channels == 1:
        return "depth"
    return "array"


def check_key(key: object) -> str:
    """Check that ``key`` is a ``/``-separated path such as ``"obs/agentview_rgb"``."""
    if not isinstance(key, str) or not key or any(part == "" for part in key.split("/")):
        raise InvalidEpisodeError(
            f"key {key!r}: expected a non-empty '/'-separated path such as "
            "'obs/agentview_rgb' (no leading, trailing or doubled '/')"
        )
    return key


def validate_arrays(arrays: Mapping[str, object]) -> dict[str, np.ndarray]:
    """Check that ``arrays`` can form an episode and return them as little-endian arrays.

    A bool array holding bytes other than 0 and 1 (which numpy reads as True) comes back
    with those bytes as 1: the same values, in the bytes every codec stores.

    Raises:
        InvalidEpisodeError: no arrays, a bad key, a scalar, an unsupported dtype,
            zero steps, or arrays whose leading (time) dimensions differ.
    """
    if not isinstance(arrays, Mapping) or not arrays:
        raise InvalidEpisodeError(
            "episode has no arrays: expected a mapping of key -> np.ndarray with at least "
            f"one entry, got {type(arrays).__name__} of length {len(arrays) if hasattr(arrays, '__len__') else '?'}"  # noqa: E501
        )
    out: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        check_key(key)
        array = np.asarray(value)
        name = array.dtype.name
        if name not in SUPPORTED_DTYPES:
            raise InvalidEpisodeError(
                f"key {key!r}: unsupported dtype {array.dtype}; expected one of "
                f"{', '.join(SUPPORTED_DTYPES)}. Convert the array first (e.g. .astype(np.float32))."  # noqa: E501
            )
        if array.ndim == 0:
            raise InvalidEpisodeError(
                f"key {key!r}: expected an array with a leading time dimension, got a scalar; "
                "store per-episode values in metadata instead"
            )
        if array.dtype.byteorder == ">":
            array = array.astype(array.dtype.newbyteorder("<"))
        if array.dtype == np.bool_ and array.size and array.view(np.uint8).max() > 1:
            # bytes other than 0/1 (``.view(bool)`` of uint8 data) are True to numpy:
            # store them as the canonical True byte the codecs expect
            array = array.view(np.uint8) != 0
        out[key] = np.ascontiguousarray(array)
    check_lengths({key: a.shape[0] for key, a in out.items()})
    return out


def check_lengths(lengths: Mapping[str, int], prefix: str = "", fix: str = "") -> int:
    """The episode length of arrays with these leading dimensions (``key -> steps``).

    Raises:
        InvalidEpisodeError: the lengths differ (ragged) or are 0 (empty); the message is
            ``prefix`` + the problem, then ``fix`` if given.

    Examples:
        >>> check_lengths({"actions": 4, "obs/x": 4})
        4
    """
    if len(set(lengths.values())) > 1:
        first = next(iter(lengths))
        other = next(k for k, n in lengths.items() if n != lengths[first])
        raise InvalidEpisodeError(
            f"{prefix}ragged episode: key {other!r} has {lengths[other]} steps but key "
            f"{first!r} has {lengths[first]}; every array must share the leading time "
            f"dimension (lengths: {dict(lengths)})"
        )
    length = next(iter(lengths.values()))
    if length == 0:
        raise InvalidEpisodeError(
            f"{prefix}empty episode: every array has 0 steps (keys: {sorted(lengths)}); "
            f"expected at least one{fix}"
        )
    return int(length)
