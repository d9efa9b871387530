"""Rate allocation across camera streams: one ``crf`` per stream, fewest bytes at a mean PSNR.

A lossy camera chain has one quality knob, its codec's ``crf`` (x264, x265, SVT-AV1). One
crf for every camera does not give the fewest bytes at a given mean PSNR: with
``PSNR_i ~ a_i + k_i log(bytes_i)`` per stream, the mean PSNR at a fixed total is highest
where the marginal dB per byte, ``k_i / bytes_i``, is the same for every stream, and two
cameras of one robot can differ twice in bytes at one crf (LIBERO-Object: the eye-in-hand
camera moves with the gripper, the agentview scene mostly stands still).

:func:`search_rates` measures each stream (a camera key over the sample episodes) at a few
crfs, models ``log(bytes)`` and PSNR as piecewise linear in the crf through the measured
points (extrapolated from the end segments), picks the crfs that minimise the modelled
bytes at the target (:func:`allocate`, exact over a crf grid), measures those, and repeats
until every crf it picks is measured. The answer is chosen among measured points only, so
the sample's bytes and mean PSNR at the chosen crfs are measurements, not predictions.

The mean PSNR is the one ``benchmarks/bench_codecs.py`` reports: per stream (one camera of
one episode) the PSNR of its MSE over every pixel of every frame, then the plain mean over
the streams.

Examples:
    >>> pts = {"a": [RatePoint(20.0, 100, 42.0, 1), RatePoint(24.0, 60, 40.0, 1)],
    ...        "b": [RatePoint(20.0, 200, 38.0, 1), RatePoint(24.0, 120, 36.0, 1)]}
    >>> {k: p.crf for k, p in allocate(pts, 39.0).items()}
    {'a': 20.0, 'b': 24.0}
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from knonik_torchrl.errors import CodecError
from knonik_torchrl.format.codecs import Codec, CodecChain, decode_chain, encode_chain
from knonik_torchrl.format.spec import ArraySpec

__all__ = [
    "PSNR_CAP",
    "RatePoint",
    "RateSearch",
    "CRF_RANGES",
    "allocate",
    "crf_bounds",
    "crf_of",
    "crf_step",
    "measure_point",
    "model_points",
    "rate_codec",
    "search_rates",
    "stream_psnr",
    "with_crf",
]

#: PSNR (dB) counted for a stream decoded exactly (its PSNR is infinite).
PSNR_CAP = 100.0


@dataclass(frozen=True)
class RatePoint:
    """One stream set (a key over the sample episodes) coded at one ``crf``.

    Attributes:
        crf: the codec's crf.
        nbytes: encoded bytes, summed over the streams.
        psnr_sum: per-stream PSNR (dB), summed over the streams.
        streams: how many streams (sample episodes) were measured.
    """

    crf: float
    nbytes: int
    psnr_sum: float
    streams: int

    @property
    def psnr(self) -> float:
        """Mean PSNR (dB) of the streams."""
        return self.psnr_sum / self.streams


def rate_codec(chain: Sequence[Codec]) -> int | None:
    """Index of the one lossy codec of ``chain`` with a ``crf`` field, else ``None``.

    Examples:
        >>> from knonik_torchrl.format.codecs import FFV1, X264
        >>> rate_codec((X264(),)), rate_codec((FFV1(),))
        (0, None)
    """
    found = [
        i
        for i, c in enumerate(chain)
        if not c.lossless
        and dataclasses.is_dataclass(c)
        and "crf" in {f.name for f in dataclasses.fields(c)}
    ]
    return found[0] if len(found) == 1 else None


def _rate_index(chain: Sequence[Codec]) -> int:
    i = rate_codec(chain)
    if i is None:
        raise CodecError(
            f"codec chain {'+'.join(str(c) for c in chain)} has no single lossy codec with "
            "a 'crf' setting; rate allocation needs one (x264, x265, svtav1)"
        )
    return i


def with_crf(chain: Sequence[Codec], crf: float) -> CodecChain:
    """``chain`` with its rate codec (:func:`rate_codec`) at ``crf``.

    Raises:
        CodecError: ``chain`` has no single rate codec.

    Examples:
        >>> from knonik_torchrl.format.codecs import X264
        >>> with_crf((X264(crf=23.5),), 21.75)[0].crf
        21.75
    """
    i = _rate_index(chain)
    codec = chain[i]
    value = type(codec.crf)(crf)  # type: ignore[attr-defined]
    return (*chain[:i], dataclasses.replace(codec, crf=value), *chain[i + 1 :])  # type: ignore[type-var]


def crf_of(chain: Sequence[Codec]) -> float:
    """The crf of ``chain``'s rate codec (:func:`rate_codec`), as a float.

    Raises:
        CodecError: ``chain`` has no single rate codec.
    """
    return float(chain[_rate_index(chain)].crf)  # type: ignore[attr-defined]


#: Valid crf range per codec name (others: x264's 0-51).
CRF_RANGES: dict[str, tuple[float, float]] = {"svtav1": (1.0, 63.0)}


def crf_bounds(chain: Sequence[Codec]) -> tuple[float, float]:
    """The valid crf range of ``chain``'s rate codec (:data:`CRF_RANGES`, else 0-51)."""
    i = rate_codec(chain)
    return CRF_RANGES.get("" if i is None else chain[i].name, (0.0, 51.0))


def crf_step(chain: Sequence[Codec]) -> float:
    """The crf grid's step: 0.25 for a float crf (x264, x265), 1 for an integer one (SVT-AV1)."""
    i = rate_codec(chain)
    return 1.0 if i is None or isinstance(chain[i].crf, int) else 0.25  # type: ignore[attr-defined]


def stream_psnr(original: np.ndarray, decoded: np.ndarray) -> float:
    """PSNR (dB) of a whole stream: its MSE over every pixel of every frame, capped at
    :data:`PSNR_CAP`; the peak is the dtype's maximum (255 for uint8).

    Examples:
        >>> a = np.zeros((2, 4, 4, 3), np.uint8)
        >>> round(stream_psnr(a, a + 1), 2), stream_psnr(a, a)
        (48.13, 100.0)
    """
    peak = float(np.iinfo(original.dtype).max)
    mse = float(np.mean((original.astype(np.float64) - decoded.astype(np.float64)) ** 2))
    if mse == 0.0:
        return PSNR_CAP
    return min(PSNR_CAP, 10.0 * math.log10(peak * peak / mse))


def measure_point(chain: Sequence[Codec], array: np.ndarray) -> tuple[bytes, float]:
    """Encode ``array`` with ``chain`` and decode it: ``(encoded bytes, stream PSNR)``."""
    data = encode_chain(chain, array)
    return data, stream_psnr(array, decode_chain(chain, data, ArraySpec.of(array)))


def _front(
    tables: Mapping[str, Sequence[RatePoint]],
) -> list[tuple[int, float, tuple[RatePoint, ...]]]:
    """Pareto front of ``(total bytes, total PSNR sum, choice per key)``: no entry has
    both fewer or equal bytes and more PSNR than another."""
    front: list[tuple[int, float, tuple[RatePoint, ...]]] = [(0, 0.0, ())]
    for key, points in tables.items():
        if not points:
            raise CodecError(f"rate allocation: key {key!r} has no measured point")
        merged = sorted(
            ((b + p.nbytes, s + p.psnr_sum, (*c, p)) for b, s, c in front for p in points),
            key=lambda e: (e[0], -e[1]),
        )
        front = []
        for entry in merged:
            if not front or entry[1] > front[-1][1]:
                front.append(entry)
    return front


def allocate(
    tables: Mapping[str, Sequence[RatePoint]], target: float, *, floor: float | None = None
) -> dict[str, RatePoint]:
    """One point per key: the fewest total bytes whose mean PSNR over every stream
    (``sum of psnr_sum / sum of streams``) is at least ``target``; when no combination
    reaches it, the one of the highest mean PSNR. Exact (a Pareto front over the keys).

    ``floor``: only points whose own mean PSNR is at least ``floor`` (a key with none
    keeps its best point).

    Raises:
        CodecError: a key has no points, or points of different stream counts.
    """
    if floor is not None:
        tables = {
            k: [p for p in v if p.psnr >= floor] or sorted(v, key=lambda p: p.psnr)[-1:]
            for k, v in tables.items()
        }
    streams = 0
    for key, points in tables.items():
        counts = {p.streams for p in points}
        if len(counts) > 1:
            raise CodecError(
                f"rate allocation: key {key!r} has points over {sorted(counts)} streams; "
                "measure every crf of a key on the same sample episodes"
            )
        streams += next(iter(counts), 0)
    front = _front(tables)
    feasible = [e for e in front if e[1] >= target * streams - 1e-9]
    best = feasible[0] if feasible else front[-1]
    return dict(zip(tables, best[2], strict=True))


def model_points(points: Sequence[RatePoint], crfs: Sequence[float]) -> list[RatePoint]:
    """Points at ``crfs`` from the measured ``points``: ``log(nbytes)`` and ``psnr_sum``
    linear in the crf between neighbours, extrapolated along the end segments (a single
    point is constant). Measured crfs come back exactly as measured.

    Examples:
        >>> pts = [RatePoint(20.0, 100, 42.0, 1), RatePoint(22.0, 81, 41.0, 1)]
        >>> [(p.nbytes, p.psnr_sum) for p in model_points(pts, [21.0, 22.0, 24.0])]
        [(90, 41.5), (81, 41.0), (66, 40.0)]
    """
    ordered = sorted({p.crf: p for p in points}.values(), key=lambda p: p.crf)
    xs = [p.crf for p in ordered]
    out = []
    for crf in crfs:
        if len(ordered) == 1:
            p = ordered[0]
            out.append(dataclasses.replace(p, crf=float(crf)))
            continue
        j = min(max(int(np.searchsorted(xs, crf)), 1), len(xs) - 1)
        a, b = ordered[j - 1], ordered[j]
        t = (crf - a.crf) / (b.crf - a.crf)
        lnb = math.log(a.nbytes) + t * (math.log(b.nbytes) - math.log(a.nbytes))
        s = a.psnr_sum + t * (b.psnr_sum - a.psnr_sum)
        exact = next((p for p in ordered if p.crf == crf), None)
        out.append(exact or RatePoint(float(crf), round(math.exp(lnb)), s, a.streams))
    return out


@dataclass(frozen=True)
class RateSearch:
    """What :func:`search_rates` found.

    Attributes:
        chosen: key -> the measured point picked for it.
        measured: key -> every point measured, by crf.
        target: the mean PSNR asked for.
        rounds: measurement rounds run.
        floor: the per-key PSNR floor asked for, if any.
    """

    chosen: Mapping[str, RatePoint]
    measured: Mapping[str, Sequence[RatePoint]]
    target: float
    rounds: int
    floor: float | None = None

    @property
    def psnr(self) -> float:
        """Mean PSNR over every stream of the chosen points."""
        pts = self.chosen.values()
        return sum(p.psnr_sum for p in pts) / sum(p.streams for p in pts)

    @property
    def nbytes(self) -> int:
        return sum(p.nbytes for p in self.chosen.values())

    def to_json(self) -> dict[str, Any]:
        floor = {} if self.floor is None else {"floor_psnr_db": self.floor}
        return {
            "target_psnr_db": self.target,
            **floor,
            "mean_psnr_db": self.psnr,
            "nbytes": self.nbytes,
            "rounds": self.rounds,
            "keys": {
                k: {
                    "crf": self.chosen[k].crf,
                    "streams": self.chosen[k].streams,
                    "measured": [[p.crf, p.nbytes, p.psnr] for p in pts],
                }
                for k, pts in self.measured.items()
            },
        }


Measure = Callable[[Mapping[str, Sequence[float]]], Mapping[str, Sequence[RatePoint]]]


def search_rates(
    measure: Measure,
    base: Mapping[str, float],
    target: float,
    *,
    step: Mapping[str, float] | float = 0.25,
    span: float = 8.0,
    first: Sequence[float] = (-2.0, 2.0),
    rounds: int = 6,
    bounds: Mapping[str, tuple[float, float]] | tuple[float, float] = (0.0, 51.0),
    floor: float | None = None,
) -> RateSearch:
    """Per key a crf that together give the fewest bytes at mean PSNR ``target``.

    Args:
        measure: ``{key: [crf, ...]}`` -> ``{key: [RatePoint, ...]}`` (each key over the
            same sample streams every time; e.g. in parallel worker processes).
        base: key -> the preset's crf (the search starts around it).
        target: mean PSNR (dB) over every stream of every key.

    Keyword Args:
        step: the crf grid step (per key or for all; :func:`crf_step`).
        span: crfs searched around ``base``: ``base - span`` to ``base + span``.
        first: offsets from ``base`` measured in the first round (at least two give the
            first model its slopes).
        rounds: most measurement rounds (the first included).
        bounds: the codec's valid crf range (per key or for all; :func:`crf_bounds`).
        floor: each key's mean PSNR at least this (:func:`allocate`).

    Returns:
        A :class:`RateSearch` whose ``chosen`` points were all measured.
    """
    steps = {k: step[k] if isinstance(step, Mapping) else step for k in base}
    limits = {k: bounds[k] if isinstance(bounds, Mapping) else bounds for k in base}
    grids = {}
    for key, crf in base.items():
        lo, hi = max(limits[key][0], crf - span), min(limits[key][1], crf + span)
        n = int(math.floor((hi - lo) / steps[key] + 1e-9))
        grids[key] = sorted({*(lo + i * steps[key] for i in range(n + 1)), crf})
    measured: dict[str, dict[float, RatePoint]] = {k: {} for k in base}
    todo: dict[str, list[float]] = {
        k: sorted({min(max(c + d, limits[k][0]), limits[k][1]) for d in first})
        for k, c in base.items()
    }
    done = 0
    while todo and done < rounds:
        for key, points in measure(todo).items():
            measured[key].update({p.crf: p for p in points})
        done += 1
        model = {k: model_points(list(measured[k].values()), grids[k]) for k in base}
        picked = allocate(model, target, floor=floor)
        todo = {k: [p.crf] for k, p in picked.items() if p.crf not in measured[k]}
    tables = {k: sorted(v.values(), key=lambda p: p.crf) for k, v in measured.items()}
    return RateSearch(allocate(tables, target, floor=floor), tables, target, done, floor)
