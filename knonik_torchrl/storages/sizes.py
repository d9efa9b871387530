"""Byte sizes as users write them (``cache_limit="20GB"``, ``tier_limit="512MiB"``, ints).

One parser for every size option of the storages: SI units are powers of 1000 (``KB``,
``MB``, ``GB``, ``TB``, ``PB``), IEC units powers of 1024 (``KiB`` ... ``PiB``), case
aside, with an optional space and ``B``; a plain number is bytes. (mosaicml-streaming's
``cache_limit`` reads ``"20gb"`` as 20 GiB; here ``"20GB"`` is 20 * 10**9 bytes and
``"20GiB"`` 20 * 2**30.)
"""

from __future__ import annotations

import re

import numpy as np

__all__ = ["parse_size", "format_size"]

_UNITS = {
    "": 1, "b": 1,
    "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12, "pb": 10**15,
    "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40, "pib": 2**50,
}  # fmt: skip
_SIZE_RE = re.compile(r"\s*((?:\d+(?:\.\d*)?|\.\d+)(?:e[+-]?\d+)?)\s*([a-z]*)\s*", re.IGNORECASE)


def parse_size(value: int | str | None, *, name: str) -> int | None:
    """``value`` in bytes: an int, or a string such as ``"20GB"`` or ``"512MiB"``.

    Args:
        value: the size (``None`` stays ``None``: no limit).

    Keyword Args:
        name: the option's name, for the error message.

    Raises:
        ValueError: a bool, a float, a string that is not a size, or a size below 1 byte.

    Examples:
        >>> parse_size("20GB", name="cache_limit"), parse_size("512 MiB", name="x")
        (20000000000, 536870912)
        >>> parse_size(4096, name="x"), parse_size("1.5kib", name="x"), parse_size(None, name="x")
        (4096, 1536, None)
    """
    if value is None:
        return None
    size: int | None = None
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        size = int(value)
    elif isinstance(value, str):
        match = _SIZE_RE.fullmatch(value)
        unit = None if match is None else _UNITS.get(match.group(2).lower())
        if match is not None and unit is not None:
            size = int(round(float(match.group(1)) * unit))
    if size is None or size < 1:
        raise ValueError(
            f"{name}={value!r} is not a byte size: give an int of bytes (>= 1) or a string "
            "such as '20GB', '512MiB' or '1.5TB' (KB, MB, GB, TB, PB: powers of 1000; KiB, "
            "MiB, GiB, TiB, PiB: powers of 1024)."
        )
    return size


def format_size(nbytes: int) -> str:
    """``nbytes`` for a message, in MB (10**6 bytes) with one decimal.

    Examples:
        >>> format_size(14_800_000)
        '14.8 MB'
    """
    return f"{nbytes / 1e6:.1f} MB"
