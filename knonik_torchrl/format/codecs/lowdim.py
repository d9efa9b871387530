"""Column codecs for low-dimensional arrays: ``alias`` and ``constant``.

A low-dimensional array ``(T, *step)`` is ``C = prod(step)`` columns, each a time series
of ``T`` values (a 1-D array is one column). Robot logs repeat columns across keys
(LIBERO's ``obs/ee_states`` is ``obs/ee_pos`` + ``obs/ee_ori``, ``robot_states`` repeats
both and the gripper, ``states`` repeats ``obs/joint_states`` and the gripper) and hold
columns that never change. Two array->array codecs may lead a key's chain, so that such
a column is not stored again:

- ``alias(columns, sources)``: column ``columns[i]`` is, bit for bit, column
  ``sources[i][1]`` of key ``sources[i][0]`` (another key or the same one). Its output
  is the other columns, ``(T, C - len(columns))``.
- ``constant(columns, values)``: column ``columns[i]`` of its input holds the same bits
  at every step; ``values`` is the hex of those little-endian bytes, one item per column
  (so NaN payloads, infinities and ``-0.0`` come back exactly). Output: the other columns.

A chain is ``[alias] [constant] <exact chain of the stored columns>``. An alias source
is never itself an alias column, so a reader resolves every alias in one step, never
through a chain or a cycle: it decodes the stored columns of the key and of its source
keys, then copies (:class:`ColumnStage`; ``alias`` alone cannot decode). The episode
header holds both configurations, so its CRC-32 and checksum cover them;
:func:`check_stages` checks a header's stages against its keys before anything is
decoded. :func:`plan_columns` finds aliases and constants by content, per episode and
deterministically; :func:`encode_columns` keeps a stage only where it makes the key's
blob plus its header entry smaller (by a quick zstd estimate).

Measured on LIBERO-Object (``benchmarks/bench_lowdim.py``): ``obs/ee_states`` becomes an
empty blob, ``robot_states`` 2.2x and ``states`` 1.12x smaller, low-dim 1.21x in all.
A constant column costs a few bytes in a delta + shuffle + zstd blob, less than its
header entry, so ``constant`` is rarely kept there; it pays where a chain does not
compress. What is left is mostly simulator velocities whose six low bytes are uniform
noise (7.96 bits per byte), which no exact coder shrinks: the stored columns then take
the preset's exact chains (``presets.LOWDIM_CANDIDATES``: delta of delta, zigzag,
planes from the most significant byte, zstd or LZMA; ranked by
:mod:`~knonik_torchrl.format.codecs.rank`), 2.00x in all on LIBERO-Object. Measured and
not adopted, for want of such columns there: affine functions of the step (the
simulator clock costs 58 bytes an episode after a delta), lagged aliases (none) and
float64 columns holding float32 values (only constant ones).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import zstandard

from knonik_torchrl.errors import CodecError, CorruptEpisodeError, KnonikError
from knonik_torchrl.format.codecs.array import Bytes
from knonik_torchrl.format.codecs.base import (
    Codec,
    CodecChain,
    chain_to_json,
    get_codec,
    register_codec,
)
from knonik_torchrl.format.spec import ArraySpec, _is_int, _short

__all__ = [
    "Alias",
    "Constant",
    "ColumnPlan",
    "ColumnStage",
    "COLUMN_CODECS",
    "MAX_PLAN_COLUMNS",
    "as_columns",
    "check_stages",
    "encode_columns",
    "encode_episode_columns",
    "MAX_STAGE_HEADER",
    "plan_columns",
]

#: names of the column codecs (they may only lead a chain, alias first).
COLUMN_CODECS = ("alias", "constant")

#: widest array (columns per step) :func:`plan_columns` looks at; wider ones are stored
#: as they are (their aliases would make long headers).
MAX_PLAN_COLUMNS = 4096

_HEX = re.compile(r"[0-9a-f]*")
_UINT = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}


def as_columns(array: np.ndarray) -> np.ndarray:
    """``array`` as ``(T, C)``: one column per per-step element (a view when contiguous).

    Examples:
        >>> as_columns(np.zeros((4, 2, 3))).shape, as_columns(np.zeros(4)).shape
        ((4, 6), (4, 1))
    """
    return array.reshape(array.shape[0], -1)


def _num_columns(spec: ArraySpec) -> int:
    return math.prod(spec.shape[1:])


def _bits(flat: np.ndarray) -> np.ndarray:
    """The unsigned-integer view of ``flat``: equal bits compare equal (NaN, -0.0)."""
    return np.ascontiguousarray(flat).view(_UINT[flat.dtype.itemsize])


def _int_tuple(value: object, codec: str, field: str) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)) or not all(_is_int(v) and v >= 0 for v in value):
        raise CodecError(
            f"codec {codec!r}: {field} must be a list of non-negative integers, got {_short(value)}"
        )
    out = tuple(int(v) for v in value)
    if any(b <= a for a, b in itertools.pairwise(out)):
        raise CodecError(
            f"codec {codec!r}: {field} must be strictly increasing, got {_short(value)}"
        )
    return out


def _out_of_range(columns: Sequence[int], spec: ArraySpec, codec: str) -> str | None:
    n = _num_columns(spec)
    if columns and columns[-1] >= n:
        return (
            f"codec {codec!r}: column {columns[-1]} is out of range: shape {list(spec.shape)} "
            f"has {n} column(s) per step"
        )
    return None


def _keep_mask(n: int, columns: Sequence[int]) -> np.ndarray:
    mask = np.ones(n, dtype=bool)
    mask[list(columns)] = False
    return mask


def _drop(flat: np.ndarray, columns: Sequence[int]) -> np.ndarray:
    return np.ascontiguousarray(flat[:, _keep_mask(flat.shape[1], columns)])


def _insert(rest: np.ndarray, columns: Sequence[int], n: int) -> np.ndarray:
    """``(T, n)`` with ``rest`` in the columns not in ``columns`` (those are zero)."""
    out = np.zeros((rest.shape[0], n), dtype=rest.dtype)
    out[:, _keep_mask(n, columns)] = rest
    return out


def _check_stored(data: np.ndarray, expected: ArraySpec, codec: str) -> None:
    if data.shape != expected.shape or data.dtype != expected.np_dtype:
        raise CodecError(
            f"codec {codec!r}: got stored columns of shape {list(data.shape)} dtype "
            f"{data.dtype}, expected shape {list(expected.shape)} dtype {expected.dtype}"
        )


@register_codec
@dataclass(frozen=True)
class Constant(Codec):
    """Columns holding the same bits at every step, stored once in the configuration.

    Examples:
        >>> x = np.array([[1.5, 0.0, -0.0], [2.5, 0.0, -0.0]])
        >>> c = Constant(columns=(1, 2), values=x[0, 1:].tobytes().hex())
        >>> c.values
        '00000000000000000000000000000080'
        >>> c.encode(x)
        array([[1.5],
               [2.5]])
        >>> np.signbit(c.decode(c.encode(x), ArraySpec.of(x)))
        array([[False, False,  True],
               [False, False,  True]])
    """

    name: ClassVar[str] = "constant"
    kind: ClassVar[str] = "array_to_array"
    columns: tuple[int, ...] = ()
    values: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "columns", _int_tuple(self.columns, self.name, "columns"))
        if not isinstance(self.values, str) or not _HEX.fullmatch(self.values):
            raise CodecError(
                f"codec 'constant': values must be lowercase hex digits, got {_short(self.values)}"
            )

    def value_array(self, dtype: str | np.dtype) -> np.ndarray:
        """The constant values, one per column, as ``dtype``."""
        little = np.dtype(dtype).newbyteorder("<")
        return np.frombuffer(bytes.fromhex(self.values), dtype=little).astype(dtype)

    def accepts(self, spec: ArraySpec) -> str | None:
        out_of_range = _out_of_range(self.columns, spec, self.name)
        if out_of_range is not None:
            return out_of_range
        expected = len(self.columns) * spec.np_dtype.itemsize
        if len(self.values) != 2 * expected:
            return (
                f"codec 'constant': values hold {len(self.values) // 2} byte(s), expected "
                f"{expected} for {len(self.columns)} column(s) of {spec.dtype}"
            )
        if spec.dtype == "bool" and any(b > 1 for b in bytes.fromhex(self.values)):
            return "codec 'constant': a bool value is a byte other than 0 and 1"
        return None

    def encoded_spec(self, spec: ArraySpec) -> ArraySpec:
        """The spec of what :meth:`encode` returns for an input of ``spec``."""
        return ArraySpec(spec.dtype, (spec.shape[0], _num_columns(spec) - len(self.columns)))

    def encode(self, data: np.ndarray) -> np.ndarray:
        flat = as_columns(np.ascontiguousarray(data))
        reason = self.accepts(ArraySpec.of(data))
        if reason is not None:
            raise CodecError(reason)
        want = _bits(self.value_array(flat.dtype)[None, :])
        if not (_bits(flat[:, list(self.columns)]) == want).all():
            raise CodecError("codec 'constant': the columns do not hold the configured values")
        return _drop(flat, self.columns)

    def decode(self, data: np.ndarray, spec: ArraySpec) -> np.ndarray:
        reason = self.accepts(spec)
        if reason is not None:
            raise CodecError(reason)
        _check_stored(data, self.encoded_spec(spec), self.name)
        out = _insert(data, self.columns, _num_columns(spec))
        out[:, list(self.columns)] = self.value_array(spec.dtype)
        return out.reshape(spec.shape)


def _hex(values: np.ndarray) -> str:
    return np.ascontiguousarray(values).astype(values.dtype.newbyteorder("<")).tobytes().hex()


def _is_source(item: object) -> bool:
    return (
        isinstance(item, (list, tuple))
        and len(item) == 2
        and isinstance(item[0], str)
        and _is_int(item[1])
        and item[1] >= 0
    )


def _sources(value: object) -> tuple[tuple[str, int], ...]:
    if not isinstance(value, (list, tuple)) or not all(_is_source(s) for s in value):
        raise CodecError(
            "codec 'alias': sources must be a list of [key, column] pairs (a string and a "
            f"non-negative integer), got {_short(value)}"
        )
    return tuple((str(s[0]), int(s[1])) for s in value)


@register_codec
@dataclass(frozen=True)
class Alias(Codec):
    """Columns that repeat, bit for bit, a column of another key (or of the same key).

    The column is not stored: ``columns[i]`` is column ``sources[i][1]`` of key
    ``sources[i][0]``. Decoding needs the source columns, which only the episode reader
    has (:class:`ColumnStage`), so :meth:`decode` alone raises.

    Examples:
        >>> a = Alias(columns=(0, 2), sources=(("obs/ee_pos", 0), ("obs/ee_pos", 1)))
        >>> a.encode(np.array([[1.0, 2.0, 3.0]]))
        array([[2.]])
        >>> a.restore(np.array([[2.0]]), ArraySpec("float64", (1, 3)), np.array([[1.0, 3.0]]))
        array([[1., 2., 3.]])
        >>> a.source_keys
        ('obs/ee_pos',)
    """

    name: ClassVar[str] = "alias"
    kind: ClassVar[str] = "array_to_array"
    columns: tuple[int, ...] = ()
    sources: tuple[tuple[str, int], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "columns", _int_tuple(self.columns, self.name, "columns"))
        object.__setattr__(self, "sources", _sources(self.sources))
        if len(self.sources) != len(self.columns):
            raise CodecError(
                f"codec 'alias': {len(self.columns)} column(s) but {len(self.sources)} "
                "source(s); expected one [key, column] source per column"
            )

    @property
    def source_keys(self) -> tuple[str, ...]:
        """The keys the columns repeat, in order of first use."""
        return tuple(dict.fromkeys(k for k, _ in self.sources))

    def accepts(self, spec: ArraySpec) -> str | None:
        return _out_of_range(self.columns, spec, self.name)

    def encoded_spec(self, spec: ArraySpec) -> ArraySpec:
        """The spec of what :meth:`encode` returns for an input of ``spec``."""
        return ArraySpec(spec.dtype, (spec.shape[0], _num_columns(spec) - len(self.columns)))

    def decode_workspace(self, spec: ArraySpec) -> int:
        # the partial array the source columns are gathered into. A read of a key subset
        # also decodes the source keys (low-dim arrays, a few KiB), not counted here.
        return spec.nbytes

    def encode(self, data: np.ndarray) -> np.ndarray:
        return _drop(as_columns(np.ascontiguousarray(data)), self.columns)

    def decode(self, data: np.ndarray, spec: ArraySpec) -> np.ndarray:
        raise CodecError(
            f"codec 'alias': columns {list(self.columns)[:8]} repeat columns of "
            f"{list(self.source_keys)}, which the episode reader resolves "
            "(knonik_torchrl.format.episode.decode_keys); a codec chain cannot decode it alone"
        )

    def restore(self, data: np.ndarray, spec: ArraySpec, values: np.ndarray | None) -> np.ndarray:
        """``(T, C)``: ``data`` (the other columns) with ``values`` put into ``columns``
        (``None``: zeros, to be filled later)."""
        _check_stored(data, self.encoded_spec(spec), self.name)
        out = _insert(data, self.columns, _num_columns(spec))
        if values is not None:
            out[:, list(self.columns)] = values
        return out


@dataclass(frozen=True)
class ColumnStage:
    """The ``alias`` / ``constant`` codecs leading one key's chain, checked against its spec.

    ``lead`` codecs lead the chain; the rest decodes the stored columns, of spec
    :attr:`stored`. :meth:`partial` rebuilds every column but the aliases; the reader
    then fills those from the partial arrays of the source keys (:meth:`resolve`).
    """

    spec: ArraySpec
    alias: Alias | None
    constant: Constant | None

    @property
    def lead(self) -> int:
        return int(self.alias is not None) + int(self.constant is not None)

    @property
    def codecs(self) -> CodecChain:
        return tuple(c for c in (self.alias, self.constant) if c is not None)

    @property
    def after_alias(self) -> ArraySpec:
        return self.spec if self.alias is None else self.alias.encoded_spec(self.spec)

    @property
    def stored(self) -> ArraySpec:
        """The spec of the stored columns (what the rest of the chain decodes to)."""
        spec = self.after_alias
        return spec if self.constant is None else self.constant.encoded_spec(spec)

    def partial(self, stored: np.ndarray) -> np.ndarray:
        """``(T, C)`` with the stored and constant columns in place, aliases zero."""
        data = stored.reshape(self.stored.shape)
        if self.constant is not None:
            data = as_columns(self.constant.decode(data, self.after_alias))
        if self.alias is None:
            return as_columns(data)
        return self.alias.restore(data, self.spec, None)

    def resolve(self, partial: np.ndarray, partials: Mapping[str, np.ndarray]) -> np.ndarray:
        """Fill the alias columns of ``partial`` (in place) from the keys' partial arrays;
        returns the key's array, of :attr:`spec`."""
        if self.alias is not None:
            columns = np.asarray(self.alias.columns, dtype=np.int64)
            for source in self.alias.source_keys:
                pick = [i for i, (k, _) in enumerate(self.alias.sources) if k == source]
                taken = [self.alias.sources[i][1] for i in pick]
                partial[:, columns[pick]] = as_columns(partials[source])[:, taken]
        return partial.reshape(self.spec.shape)


# -- reading: checking a header's stages -----------------------------------------------
def _lead(names: Sequence[str]) -> int:
    lead = 1 if names and names[0] == "alias" else 0
    if len(names) > lead and names[lead] == "constant":
        lead += 1
    return lead


def _stage_of(
    file: str, key: str, spec: ArraySpec, codecs: Sequence[Mapping[str, Any]], version: int
) -> ColumnStage | None:
    names = [str(c["name"]) for c in codecs]
    lead = _lead(names)
    where = f"{file}: key {key!r}: corrupt header"
    misplaced = next((i for i, n in enumerate(names) if n in COLUMN_CODECS and i >= lead), None)
    if misplaced is not None:
        raise CorruptEpisodeError(
            f"{where}: codec {names[misplaced]!r} at position {misplaced} of the chain "
            f"{names}; 'alias' and 'constant' may only lead a chain, 'alias' first"
        )
    if lead == 0:
        return None
    if version < 2:
        raise CorruptEpisodeError(
            f"{where}: the chain {names} uses {names[:lead]}, which need episode format "
            f"version 2; the file says version {version}"
        )
    if lead == len(names):
        raise CorruptEpisodeError(
            f"{where}: the chain {names} has no codec for the stored columns after {names[:lead]}"
        )
    try:
        lead_codecs = [get_codec(c) for c in codecs[:lead]]
    except KnonikError as exc:
        raise CorruptEpisodeError(f"{where}: {exc}") from None
    alias = next((c for c in lead_codecs if isinstance(c, Alias)), None)
    constant = next((c for c in lead_codecs if isinstance(c, Constant)), None)
    stage = ColumnStage(spec, alias, constant)
    reason = None if alias is None else alias.accepts(spec)
    if reason is None and constant is not None:
        reason = constant.accepts(stage.after_alias)
    if reason is not None:
        raise CorruptEpisodeError(f"{where}: {reason}")
    return stage


def check_stages(
    file: str,
    specs: Mapping[str, ArraySpec],
    codecs: Mapping[str, Sequence[Mapping[str, Any]]],
    *,
    version: int,
) -> dict[str, ColumnStage]:
    """Check the ``alias`` / ``constant`` codecs of an episode header; ``{key: stage}``.

    Args:
        file: the file, for messages.
        specs: every key's whole-array spec.
        codecs: every key's chain as JSON (each item already a ``{"name", ...}`` object).

    Keyword Args:
        version: the file's format version (the column codecs need version 2).

    Raises:
        CorruptEpisodeError: a column codec not leading its chain, a bad configuration, an
            out-of-range column, a constant of the wrong size, or an alias pointing at a
            missing key or column, at a column of another dtype or at another alias (an
            alias of an alias, which also rules out cycles). Names file, key and value.
    """
    stages: dict[str, ColumnStage] = {}
    for key, chain in codecs.items():
        stage = _stage_of(file, key, specs[key], chain, version)
        if stage is not None:
            stages[key] = stage
    aliased = {k: frozenset(s.alias.columns) for k, s in stages.items() if s.alias is not None}
    for key, stage in stages.items():
        if stage.alias is None:
            continue
        where = f"{file}: key {key!r}: corrupt header: alias column"
        for column, (source, taken) in zip(stage.alias.columns, stage.alias.sources, strict=True):
            spec = specs.get(source)
            if spec is None:
                raise CorruptEpisodeError(
                    f"{where} {column} repeats key {_short(source)}, which is not in the episode"
                )
            if spec.dtype != stage.spec.dtype:
                raise CorruptEpisodeError(
                    f"{where} {column} repeats key {source!r}, of dtype {spec.dtype}; an alias "
                    f"needs the same dtype ({stage.spec.dtype})"
                )
            if taken >= _num_columns(spec):
                raise CorruptEpisodeError(
                    f"{where} {column} repeats column {taken} of key {source!r}, which has "
                    f"{_num_columns(spec)} column(s) per step"
                )
            if taken in aliased.get(source, ()):
                raise CorruptEpisodeError(
                    f"{where} {column} repeats column {taken} of key {source!r}, itself an alias; "
                    "an alias must point at a stored or constant column (no chains, no cycles)"
                )
    return stages


# -- writing: finding aliases and constants --------------------------------------------
#: most header bytes the column stages of one episode take (far below the header limit).
MAX_STAGE_HEADER = 1 << 20


def _header_nbytes(codecs: Sequence[Codec]) -> int:
    return len(json.dumps(chain_to_json(codecs))) if codecs else 0


@dataclass(frozen=True)
class ColumnPlan:
    """What :func:`plan_columns` found in one key: constant columns, and aliases as
    ``(column, source key, source column)``, columns of the whole array."""

    alias: tuple[tuple[int, str, int], ...]
    constant: tuple[int, ...]


def plan_columns(
    arrays: Mapping[str, np.ndarray], *, max_columns: int = MAX_PLAN_COLUMNS
) -> dict[str, ColumnPlan]:
    """Find, by content, the columns of ``arrays`` that need not be stored again.

    A column is constant when its bits are the same at every step (two steps at least);
    a column that is not constant and has the bits of an earlier one of the same dtype
    (in key order, then column order) aliases that first one, which is stored. So every
    alias points at a stored column, and the plan depends only on the arrays and their
    order.

    Examples:
        >>> x = np.array([[0.5, 1.0], [0.25, 1.0]])
        >>> plan = plan_columns({"a": x, "b": x[:, ::-1].copy()})
        >>> plan["a"]
        ColumnPlan(alias=(), constant=(1,))
        >>> plan["b"]
        ColumnPlan(alias=((1, 'a', 0),), constant=(0,))
    """
    first: dict[tuple[str, bytes], list[tuple[str, int, np.ndarray]]] = {}
    plans: dict[str, ColumnPlan] = {}
    for key, array in arrays.items():
        flat = as_columns(np.ascontiguousarray(array))
        steps, n = flat.shape
        if n == 0 or n > max_columns:
            continue
        bits = _bits(flat)
        constant = np.all(bits == bits[:1], axis=0) if steps >= 2 else np.zeros(n, dtype=bool)
        rows = np.ascontiguousarray(bits.T)
        alias: list[tuple[int, str, int]] = []
        for column in np.flatnonzero(~constant).tolist():
            row = rows[column]
            digest = (flat.dtype.name, hashlib.blake2b(row.tobytes(), digest_size=16).digest())
            seen = first.setdefault(digest, [])
            match = next(((k, c) for k, c, r in seen if np.array_equal(r, row)), None)
            if match is None:
                seen.append((key, column, row))
            else:
                alias.append((column, *match))
        if alias or constant.any():
            plans[key] = ColumnPlan(tuple(alias), tuple(np.flatnonzero(constant).tolist()))
    return plans


def _stage_for(
    flat: np.ndarray, spec: ArraySpec, plan: ColumnPlan, use_alias: bool, use_constant: bool
) -> ColumnStage:
    alias = None
    removed: list[int] = []
    if use_alias and plan.alias:
        alias = Alias(tuple(c for c, _, _ in plan.alias), tuple((k, s) for _, k, s in plan.alias))
        removed = list(alias.columns)
    constant = None
    if use_constant and plan.constant:
        # constant columns, numbered among the columns the alias leaves
        shift = np.searchsorted(np.asarray(removed, dtype=np.int64), plan.constant)
        columns = tuple(int(c - s) for c, s in zip(plan.constant, shift, strict=True))
        constant = Constant(columns, _hex(flat[0, list(plan.constant)]))
    return ColumnStage(spec, alias, constant)


def _verify(
    stage: ColumnStage,
    stored: np.ndarray,
    flat: np.ndarray,
    arrays: Mapping[str, np.ndarray],
    key: str,
) -> None:
    """Rebuild the key from its stored columns and the source arrays; compare the bits."""
    partial = stage.partial(stored)
    partials = {
        k: as_columns(np.ascontiguousarray(arrays[k]))
        for k in (stage.alias.source_keys if stage.alias is not None else ())
    }
    back = as_columns(stage.resolve(partial, partials))
    if not np.array_equal(_bits(back), _bits(flat)):
        raise CodecError(f"key {key!r}: the alias/constant stage does not rebuild the array")


def _proxy_nbytes(stored: np.ndarray) -> int:
    """A quick size estimate of stored columns (bit delta, column-major planes, zstd 3)."""
    if not stored.size:
        return 0
    bits = _bits(stored)
    delta = bits.copy()
    np.subtract(bits[1:], bits[:-1], out=delta[1:])
    planes = np.ascontiguousarray(delta.T).view(np.uint8).reshape(-1, bits.itemsize).T
    return len(zstandard.ZstdCompressor(level=3).compress(np.ascontiguousarray(planes).tobytes()))


def encode_columns(
    key: str,
    array: np.ndarray,
    plan: ColumnPlan,
    arrays: Mapping[str, np.ndarray],
    encode: Callable[[str, np.ndarray], tuple[CodecChain, bytes]],
    *,
    blob_cost: Callable[[int], int] = lambda n: n,
    header_budget: int = MAX_STAGE_HEADER,
    estimate: Callable[[np.ndarray], int] = _proxy_nbytes,
) -> tuple[CodecChain, bytes]:
    """Encode ``key`` with its alias/constant stage, part of it, or none: the smallest.

    The variants (none, alias and constant, alias only, constant only) are compared by
    a quick estimate of the stored columns' blob (``estimate``, as the file aligns it)
    plus the stage's header JSON (ties keep the simpler variant), and only the chosen
    one is encoded with ``encode``: the stage costs one quick compression per variant
    on top of the encode without it. Where ``encode`` compresses well a constant column
    costs a few bytes in the blob, less than its header entry, so ``constant`` is kept
    mostly where the stored chain does not compress.

    Args:
        key: the key; ``array`` its array; ``plan`` from :func:`plan_columns` over
            ``arrays`` (the episode's arrays, the alias sources among them).
        encode: ``(key, array) -> (chain, blob)`` for the stored columns (a preset's policy).

    Keyword Args:
        blob_cost: bytes a blob of ``n`` bytes takes in the file (its alignment).
        header_budget: most header bytes the stage may take (else it is not kept).
        estimate: bytes ``encode`` would make of stored columns; the default, delta,
            column-major byte planes and zstd level 3, suits the presets' exact chains.

    Returns:
        ``(chain, blob)``; the chain starts with the stage's codecs when one is kept,
        which is checked first by rebuilding the array from the stored columns and the
        sources.

    Examples:
        >>> from knonik_torchrl.format.codecs import Zstd
        >>> from knonik_torchrl.format.codecs.base import encode_chain
        >>> def enc(k, a):
        ...     return (Bytes(), Zstd(3)), encode_chain((Bytes(), Zstd(3)), a)
        >>> x = np.random.default_rng(0).normal(size=(50, 3))
        >>> arrays = {"pos": x, "pose": np.concatenate([x, x[:, :1] * 2], axis=1)}
        >>> plan = plan_columns(arrays)["pose"]
        >>> chain, blob = encode_columns("pose", arrays["pose"], plan, arrays, enc)
        >>> [c.name for c in chain], len(blob) < 50 * 8 + 20
        (['alias', 'bytes', 'zstd'], True)
    """
    spec = ArraySpec.of(array)
    flat = as_columns(np.ascontiguousarray(array))
    best: tuple[ColumnStage, np.ndarray] | None = None
    best_cost = blob_cost(estimate(flat))
    has = (bool(plan.alias), bool(plan.constant))
    pairs = ((True, True), (True, False), (False, True))
    variants = dict.fromkeys((has[0] and a, has[1] and c) for a, c in pairs)
    for use_alias, use_constant in variants:
        if not (use_alias or use_constant):
            continue
        stage = _stage_for(flat, spec, plan, use_alias, use_constant)
        header = _header_nbytes(stage.codecs)
        if header > header_budget:
            continue
        stored = flat
        for codec in stage.codecs:
            stored = codec.encode(stored)
        cost = blob_cost(estimate(stored) if stored.size else 0) + header
        if cost < best_cost:
            best, best_cost = (stage, stored), cost
    if best is None:
        return encode(key, array)
    stage, stored = best
    _verify(stage, stored, flat, arrays, key)
    if not stored.size:
        return (*stage.codecs, Bytes()), b""
    try:
        rest, data = encode(key, stored)
    except CodecError:  # no candidate takes the stored columns: store the array whole
        return encode(key, array)
    return (*stage.codecs, *rest), data


def encode_episode_columns(
    arrays: Mapping[str, np.ndarray],
    encode: Callable[[str, np.ndarray], tuple[CodecChain, bytes]],
    *,
    blob_cost: Callable[[int], int] = lambda n: n,
    estimate: Callable[[np.ndarray], int] = _proxy_nbytes,
) -> dict[str, tuple[CodecChain, bytes]]:
    """Encode the keys of ``arrays`` that :func:`plan_columns` finds something in.

    ``arrays`` are the episode's exactly-stored low-dimensional arrays (aliases point only
    among them); ``encode(key, array)`` encodes stored columns (:func:`encode_columns`).
    The stages of one episode take at most :data:`MAX_STAGE_HEADER` header bytes. Keys
    without a plan are not in the result; ``blob_cost`` and ``estimate`` are as for
    :func:`encode_columns`.

    Examples:
        >>> from knonik_torchrl.format.codecs import Zstd
        >>> from knonik_torchrl.format.codecs.base import encode_chain
        >>> def enc(k, a):
        ...     return (Bytes(), Zstd(3)), encode_chain((Bytes(), Zstd(3)), a)
        >>> x = np.random.default_rng(0).normal(size=(50, 3))
        >>> out = encode_episode_columns({"a": x, "b": x[:, ::-1].copy()}, enc)
        >>> sorted(out), [c.name for c in out["b"][0]], len(out["b"][1])
        (['b'], ['alias', 'bytes'], 0)
    """
    out: dict[str, tuple[CodecChain, bytes]] = {}
    used = 0
    for key, plan in plan_columns(arrays).items():
        chain, data = encode_columns(
            key,
            arrays[key],
            plan,
            arrays,
            encode,
            blob_cost=blob_cost,
            header_budget=MAX_STAGE_HEADER - used,
            estimate=estimate,
        )
        used += _header_nbytes([c for c in chain if c.name in COLUMN_CODECS])
        out[key] = (chain, data)
    return out
