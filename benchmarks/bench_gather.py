"""Warm batch fetch against the numpy copy floor: ``storages.gather`` over a ram cache.

Random LIBERO-shaped episodes (two uint8 128x128x3 cameras and eight float32 low-dim
keys, 100-300 steps) sit in a dict, as a warm ``ram`` cache hands them to ``gather``;
each batch is 32 windows of 10 steps (end-padded like ``pad=True``). The copy floor is
one ``np.take(..., out=preallocated)`` per key from the episodes concatenated: the same
bytes copied with no per-window work. Best of ``--repeats`` interleaved runs.

Usage::

    nice -n 15 python benchmarks/bench_gather.py        # ~10 s
"""

from __future__ import annotations

import argparse
import time

import numpy as np

KEYS = {
    "obs/agentview_rgb": ((128, 128, 3), np.uint8),
    "obs/eye_in_hand_rgb": ((128, 128, 3), np.uint8),
    "actions": ((7,), np.float32),
    "obs/ee_pos": ((3,), np.float32),
    "obs/ee_ori": ((3,), np.float32),
    "obs/gripper_states": ((2,), np.float32),
    "obs/joint_states": ((7,), np.float32),
    "obs/ee_states": ((6,), np.float32),
    "robot_states": ((9,), np.float32),
    "states": ((79,), np.float32),
}


def main(argv: list[str] | None = None) -> None:
    from knonik_torchrl.storages.gather import BatchBuffers, gather

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--batches", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    batch, width = 32, 10
    lengths = rng.integers(100, 301, args.episodes)
    cache = {
        e: {k: (rng.integers(0, 256, (n, *s)).astype(d) if d == np.uint8
                else rng.standard_normal((n, *s)).astype(d)) for k, (s, d) in KEYS.items()}
        for e, n in enumerate(lengths)
    }
    specs = {k: (s, np.dtype(d)) for k, (s, d) in KEYS.items()}
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    concat = {k: np.concatenate([cache[e][k] for e in range(args.episodes)]) for k in KEYS}
    outs = {k: np.empty((batch * width, *s), d) for k, (s, d) in KEYS.items()}
    draws = []
    for _ in range(args.batches):
        ep = rng.integers(0, args.episodes, batch)
        anchor = (rng.random(batch) * lengths[ep]).astype(np.int64)
        local = np.clip(anchor[:, None] + np.arange(width), 0, lengths[ep][:, None] - 1).ravel()
        episodes = np.repeat(ep, width)
        draws.append((starts[episodes] + local, episodes, local))
    buffers = BatchBuffers()

    def floor() -> None:
        for steps, _, _ in draws:
            for k in KEYS:
                np.take(concat[k], steps, axis=0, out=outs[k], mode="clip")

    def fetch() -> None:
        for steps, episodes, local in draws:
            gather(steps, (batch, width), episodes, local, cache.__getitem__, specs, buffers)

    times: dict[str, list[float]] = {"floor": [], "gather": []}
    for _ in range(args.repeats):
        for name, run in (("floor", floor), ("gather", fetch)):
            t = time.perf_counter()
            run()
            times[name].append(1e3 * (time.perf_counter() - t) / args.batches)
    best = {k: min(v) for k, v in times.items()}
    median = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    print(f"copy floor {best['floor']:.3f} ms/batch (median {median['floor']:.3f}); gather "
          f"{best['gather']:.3f} ms/batch (median {median['gather']:.3f}): "
          f"{best['gather'] / best['floor']:.2f}x best, "
          f"{median['gather'] / median['floor']:.2f}x median")


if __name__ == "__main__":
    main()
