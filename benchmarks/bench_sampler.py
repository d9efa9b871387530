"""The window sampler alone, from 1k to 1M episodes: setup, the first batches, the steady state.

The sampler is given episode lengths only (a stand-in storage with ``episode_lengths``
and ``__len__``, no data, no prefetch), drawn like LIBERO's demos (uniform 100-300
steps). For each size and mode it times, from a fresh sampler:

* ``setup_s``: ``sampleable_count`` (builds the rank's shard: O(episodes), once);
* ``first_batch_s`` and ``first_40_s``: the first batch, and the first 40 batches of
  ``--batch-size`` (setup included), with the slowest of them (``max_batch_ms``): the
  warm-up's batches, the ones the issue found O(windows);
* ``steady_ms``: the mean of ``--steady`` batches after those.

Modes: ``uniform`` (with replacement), ``without_replacement`` (epochs), both as rank 0
and rank 1 of 2 (``*-rank0of2``, ``*-rank1of2``), ``pool`` (an active pool of 8
episodes), and ``*+prefetch``: the storage also has ``prefetch`` and keeps each hint
(``longest_hint``: the most episodes one hint named). Bars (issue 18): ``first_40_s <= 2``
for 1M episodes uniform and for 100k episodes without replacement.

Usage::

    nice -n 15 python benchmarks/bench_sampler.py            # 1k..1M, about 30-60 s
    python benchmarks/bench_sampler.py --quick               # 1k and 10k, a few seconds

Prints a table and writes JSON (with the machine description) to
``benchmarks/results/bench_sampler.json`` (``--out`` to change).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

_RESULTS = Path(__file__).resolve().parent / "results"

SIZES = (1_000, 10_000, 100_000, 1_000_000)
QUICK_SIZES = (1_000, 10_000)
MODES: dict[str, dict[str, Any]] = {
    "uniform": {},
    "without_replacement": {"without_replacement": True},
    "uniform-rank0of2": {"rank": 0, "world_size": 2},
    "uniform-rank1of2": {"rank": 1, "world_size": 2},
    "without_replacement-rank0of2": {"without_replacement": True, "rank": 0, "world_size": 2},
    "without_replacement-rank1of2": {"without_replacement": True, "rank": 1, "world_size": 2},
    "pool": {"pool_size": 8},
    # the same, on a storage with ``prefetch`` (it keeps the hinted ids, as a cache does)
    "uniform+prefetch": {},
    "without_replacement+prefetch": {"without_replacement": True},
}


class LengthsOnly:
    """All the sampler is given: episode lengths and the step count."""

    def __init__(self, lengths: np.ndarray) -> None:
        self.episode_lengths = lengths
        self._steps = int(lengths.sum())

    def __len__(self) -> int:
        return self._steps


class LengthsAndPrefetch(LengthsOnly):
    """Lengths plus a ``prefetch`` that keeps the hint (what a cache does first)."""

    def __init__(self, lengths: np.ndarray) -> None:
        super().__init__(lengths)
        self.hint: list[int] = []
        self.longest_hint = 0

    def prefetch(self, ids: Any) -> None:
        self.hint = [int(e) for e in ids]
        self.longest_hint = max(self.longest_hint, len(self.hint))


def libero_lengths(episodes: int, seed: int = 0) -> np.ndarray:
    """Episode lengths like LIBERO's demos: uniform in 100..300 steps."""
    return np.random.default_rng(seed).integers(100, 301, episodes).astype(np.int64)


def run_one(lengths: np.ndarray, options: dict[str, Any], *, seq_len: int, batch_size: int,
            first: int, steady: int, prefetch: bool = False) -> dict[str, float]:
    """Times of one fresh sampler over ``lengths``."""
    from knonik_torchrl.samplers import KnonikWindowSampler

    storage = LengthsAndPrefetch(lengths) if prefetch else LengthsOnly(lengths)
    t0 = time.perf_counter()
    sampler = KnonikWindowSampler(seq_len, seed=0, **options)
    sampler.sampleable_count(storage)
    setup = time.perf_counter() - t0
    times = []
    for _ in range(first):
        t = time.perf_counter()
        sampler.sample(storage, batch_size)
        times.append(time.perf_counter() - t)
    first_total = time.perf_counter() - t0
    t = time.perf_counter()
    for _ in range(steady):
        sampler.sample(storage, batch_size)
    steady_s = (time.perf_counter() - t) / max(steady, 1)
    return {
        "setup_s": setup,
        "first_batch_s": times[0],
        f"first_{first}_s": first_total,
        "max_batch_ms": 1e3 * max(times),
        "steady_ms": 1e3 * steady_s,
        "longest_hint": getattr(storage, "longest_hint", 0),
    }


def machine() -> dict[str, Any]:
    try:
        from knonik_torchrl.machine import describe_machine
    except ImportError:  # an older checkout
        return {}
    return describe_machine()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="1k and 10k episodes only")
    parser.add_argument("--sizes", type=int, nargs="+", help="episode counts (overrides)")
    parser.add_argument("--modes", nargs="+", choices=list(MODES), help="modes (default all)")
    parser.add_argument("--seq-len", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--first", type=int, default=40, help="first batches timed")
    parser.add_argument("--steady", type=int, default=200, help="batches timed afterwards")
    parser.add_argument("--out", default=None,
                        help="JSON output (default: benchmarks/results/bench_sampler.json; "
                        "bench_sampler_quick.json with --quick or --sizes)")
    args = parser.parse_args(argv)
    if args.out is None:
        small = args.quick or args.sizes
        args.out = str(_RESULTS / ("bench_sampler_quick.json" if small else "bench_sampler.json"))
    sizes = args.sizes or (QUICK_SIZES if args.quick else SIZES)
    modes = args.modes or list(MODES)
    rows = []
    header = (f"{'episodes':>9} {'steps':>11} {'mode':<29} {'setup s':>8} {'1st s':>7} "
              f"{'first' + str(args.first) + ' s':>9} {'max ms':>7} {'steady ms':>9}")
    print(header)
    for episodes in sizes:
        lengths = libero_lengths(episodes)
        for mode in modes:
            r = run_one(lengths, MODES[mode], seq_len=args.seq_len, batch_size=args.batch_size,
                        first=args.first, steady=args.steady, prefetch="+prefetch" in mode)
            row = {"episodes": episodes, "steps": int(lengths.sum()), "mode": mode, **r}
            rows.append(row)
            print(f"{episodes:>9} {row['steps']:>11} {mode:<29} {r['setup_s']:>8.3f} "
                  f"{r['first_batch_s']:>7.3f} {r[f'first_{args.first}_s']:>9.3f} "
                  f"{r['max_batch_ms']:>7.2f} {r['steady_ms']:>9.3f}", flush=True)
    out = {
        "benchmark": "bench_sampler",
        "argv": sys.argv[1:] if argv is None else argv,
        "seq_len": args.seq_len,
        "batch_size": args.batch_size,
        "first_batches": args.first,
        "steady_batches": args.steady,
        "lengths": "uniform 100..300 steps (seed 0)",
        "machine": machine(),
        "rows": rows,
    }
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
