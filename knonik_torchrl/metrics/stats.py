"""Pure functions behind ``metrics.json``: utilisation, stalls, distributions, AUC, Wilson."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "distribution",
    "utilisation",
    "count_stalls",
    "success_auc",
    "epochs_to_fraction_of_peak",
    "wilson_interval",
    "estimated_cost",
]


def distribution(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Mean, std, min, p50, p90, p99, max and count of ``values`` (seconds, usually).

    Examples:
        >>> distribution([1.0, 2.0, 3.0])["p50"]
        2.0
        >>> distribution([])["count"]
        0
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        nan = float("nan")
        return {
            "count": 0, "mean": nan, "std": nan, "min": nan,
            "p50": nan, "p90": nan, "p99": nan, "max": nan,
        }
    p50, p90, p99 = np.percentile(arr, [50, 90, 99])
    return {
        "count": int(arr.size),
        "mean": float(arr.mean()),
        "std": float(arr.std()),
        "min": float(arr.min()),
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(arr.max()),
    }


def utilisation(step_times: Sequence[float], gaps: Sequence[float]) -> float:
    """Busy fraction of the compute device: ``sum(step) / (sum(step) + sum(gap))``.

    Examples:
        >>> utilisation([0.9, 0.9], [0.1, 0.1])
        0.9
        >>> utilisation([], [])
        0.0
    """
    s = float(np.sum(step_times))
    g = float(np.sum(gaps))
    return s / (s + g) if s + g > 0 else 0.0


def count_stalls(fetch_times: Sequence[float], factor: float = 2.0) -> int:
    """Fetches that took more than ``factor`` x the mean fetch time.

    Examples:
        >>> count_stalls([1.0, 1.0, 1.0, 5.0])
        1
    """
    arr = np.asarray(fetch_times, dtype=np.float64)
    if arr.size == 0:
        return 0
    return int(np.sum(arr > factor * arr.mean()))


def success_auc(epochs: Sequence[float], success: Sequence[float]) -> float:
    """Trapezoid area under success-vs-epoch, divided by the epoch span (so in [0, 1]).

    A single point gives its own value.

    Examples:
        >>> success_auc([0, 10, 20], [0.0, 0.5, 1.0])
        0.5
        >>> success_auc([5], [0.4])
        0.4
    """
    x = np.asarray(epochs, dtype=np.float64)
    y = np.asarray(success, dtype=np.float64)
    if x.size == 0:
        return 0.0
    if x.size == 1 or x[-1] == x[0]:
        return float(y.mean())
    area = float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))
    return area / float(x[-1] - x[0])


def epochs_to_fraction_of_peak(
    epochs: Sequence[float],
    success: Sequence[float],
    fractions: Sequence[float] = (0.5, 0.7, 0.9, 0.95),
) -> dict[str, float | None]:
    """First epoch whose success reaches each fraction of the peak success.

    ``None`` where the peak is 0 (nothing to reach).

    Examples:
        >>> epochs_to_fraction_of_peak([1, 2, 3], [0.2, 0.6, 0.8], (0.5, 0.9))
        {'50': 2.0, '90': 3.0}
    """
    x = np.asarray(epochs, dtype=np.float64)
    y = np.asarray(success, dtype=np.float64)
    out: dict[str, float | None] = {}
    peak = float(y.max()) if y.size else 0.0
    for f in fractions:
        key = f"{round(f * 100):d}"
        if peak <= 0:
            out[key] = None
            continue
        hit = np.nonzero(y >= f * peak - 1e-12)[0]
        out[key] = float(x[hit[0]])
    return out


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default).

    Examples:
        >>> lo, hi = wilson_interval(10, 20)
        >>> round(lo, 3), round(hi, 3)
        (0.299, 0.701)
        >>> wilson_interval(0, 0)
        (0.0, 1.0)
    """
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def estimated_cost(wall_time_s: float, hourly_rate: float) -> float:
    """``wall_time_s`` at ``hourly_rate`` currency units per hour.

    Examples:
        >>> estimated_cost(1800, 2.0)
        1.0
    """
    return wall_time_s / 3600.0 * hourly_rate
