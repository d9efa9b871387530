"""Statistics the study tables need: spreads, intervals, and plain-language comparisons.

Torch-free. Success rates get Wilson intervals (the reference study's choice); two
rates or two timing samples are called different only when their 95% intervals do
not overlap, otherwise the table says "no significant difference".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from knonik_torchrl.metrics.stats import wilson_interval

__all__ = [
    "mean_std",
    "mean_interval",
    "overlap",
    "compare_rates",
    "compare_samples",
    "seed_deltas",
    "wilson_interval",
]

NO_DIFFERENCE = "no significant difference"


def mean_std(values: Sequence[float | None]) -> tuple[float | None, float | None]:
    """Mean and (population) std of the non-missing values; ``(None, None)`` if none.

    Examples:
        >>> mean_std([1.0, 3.0, None])
        (2.0, 1.0)
        >>> mean_std([])
        (None, None)
    """
    arr = np.asarray([v for v in values if v is not None and not _nan(v)], dtype=np.float64)
    if arr.size == 0:
        return None, None
    return float(arr.mean()), float(arr.std())


def _nan(v: Any) -> bool:
    return isinstance(v, float) and math.isnan(v)


def mean_interval(values: Sequence[float], z: float = 1.959964) -> tuple[float, float, float]:
    """Mean and its normal-approximation 95% interval ``(mean, lo, hi)``.

    The lower end is clipped at 0 when every value is non-negative (times, rates).

    Examples:
        >>> m, lo, hi = mean_interval([1.0, 2.0, 3.0, 4.0])
        >>> m, round(lo, 3), round(hi, 3)
        (2.5, 1.235, 3.765)
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(arr.mean())
    if arr.size < 2:
        return m, m, m
    half = z * float(arr.std(ddof=1)) / math.sqrt(arr.size)
    lo = max(0.0, m - half) if float(arr.min()) >= 0 else m - half
    return m, lo, m + half


def overlap(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether intervals ``a = (lo, hi)`` and ``b`` overlap.

    Examples:
        >>> overlap((0.0, 0.3), (0.2, 0.5)), overlap((0.0, 0.1), (0.2, 0.5))
        (True, False)
    """
    return not (a[1] < b[0] or b[1] < a[0])


def compare_rates(
    successes_a: int, n_a: int, successes_b: int, n_b: int, *, names: tuple[str, str] = ("A", "B")
) -> dict[str, Any]:
    """Two success rates with Wilson 95% intervals and a plain conclusion.

    Examples:
        >>> compare_rates(10, 20, 12, 20)["conclusion"]
        'no significant difference'
        >>> compare_rates(2, 50, 40, 50, names=("hdf5", "lossless"))["conclusion"]
        'lossless higher'
    """
    wa, wb = wilson_interval(successes_a, n_a), wilson_interval(successes_b, n_b)
    ra = successes_a / n_a if n_a else float("nan")
    rb = successes_b / n_b if n_b else float("nan")
    if n_a == 0 or n_b == 0:
        conclusion = "not measured"
    elif overlap(wa, wb):
        conclusion = NO_DIFFERENCE
    else:
        conclusion = f"{names[1] if rb > ra else names[0]} higher"
    return {"a": ra, "b": rb, "a_wilson95": list(wa), "b_wilson95": list(wb),
            "difference": rb - ra, "conclusion": conclusion}


def compare_samples(
    a: Sequence[float], b: Sequence[float], *, names: tuple[str, str] = ("A", "B"),
    lower_is_better: bool = True, what: str = "faster",
) -> dict[str, Any]:
    """Two timing samples: means, 95% intervals of the means, ratio, plain conclusion.

    Examples:
        >>> r = compare_samples([1.0, 1.1, 0.9, 1.0], [2.0, 2.1, 1.9, 2.0], names=("x", "y"))
        >>> r["conclusion"], round(r["ratio"], 2)
        ('x faster (2.00x)', 2.0)
    """
    ma, la, ha = mean_interval(a)
    mb, lb, hb = mean_interval(b)
    ratio = mb / ma if ma else float("nan")
    if not len(a) or not len(b):
        conclusion = "not measured"
    elif overlap((la, ha), (lb, hb)):
        conclusion = NO_DIFFERENCE
    else:
        a_wins = (ma < mb) == lower_is_better
        winner = names[0] if a_wins else names[1]
        factor = max(ma, mb) / min(ma, mb) if min(ma, mb) > 0 else float("inf")
        conclusion = f"{winner} {what} ({factor:.2f}x)"
    return {"a_mean": ma, "a_ci95": [la, ha], "b_mean": mb, "b_ci95": [lb, hb],
            "ratio": ratio, "conclusion": conclusion}


def seed_deltas(per_seed: dict[Any, dict[Any, float | None]]) -> list[float]:
    """``|success(seed i) - success(seed j)|`` for every task and seed pair.

    Args:
        per_seed: ``{task: {seed: success}}``.

    Examples:
        >>> seed_deltas({0: {0: 0.2, 47: 0.5}, 1: {0: 0.4, 47: 0.4}})
        [0.3, 0.0]
    """
    out: list[float] = []
    for task in sorted(per_seed):
        vals = [(s, v) for s, v in sorted(per_seed[task].items()) if v is not None]
        for i in range(len(vals)):
            for j in range(i + 1, len(vals)):
                out.append(round(abs(vals[i][1] - vals[j][1]), 12))
    return out
