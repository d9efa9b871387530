"""Capped ``ram`` cache with and without its compressed tier, against the numpy copy floor.

One Knonik dataset (e.g. 3 LIBERO-Object holdout episodes), batches of 32 windows x 10
steps of both cameras, gripper and joint states and actions (``KnonikStorage`` +
``KnonikWindowSampler`` through ``TensorDictReplayBuffer``). Configurations, each in a
fresh subprocess: ``ram`` uncapped; ``ram`` capped at ``--cap`` episodes (default 2);
the same cap with ``tier_limit=--tier-limit`` (default 1GB).

The copy floor is bench_gather.py's: one ``np.take(..., out=preallocated)`` per key from
the episodes concatenated, for the same steps. The measurement is paired, so that a busy
machine slows both alike: every batch's fetch (``rb.sample()``) is followed by the floor
copy of its steps. Warm batches are those after every episode was decoded once (the
cold decodes are the same with or without a cap); ratios are sums of fetch over sums of
floor. Also reported: camera frames/s of warm fetches, video decodes, decoded bytes
resident (peak) and the tier's compressed bytes per episode.

Usage::

    nice -n 19 python benchmarks/bench_cache_tier.py DS            # ~1 min per config
    nice -n 19 python benchmarks/bench_cache_tier.py DS --quick    # 30 batches
    python benchmarks/bench_cache_tier.py DS --json benchmarks/results/bench_cache_tier.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np

KEYS = ["obs/agentview_rgb", "obs/eye_in_hand_rgb", "obs/gripper_states", "obs/joint_states",
        "actions"]
BATCH, SEQ = 32, 10


def run_one(path: str, cap: int | None, tier_limit: str | None, batches: int) -> dict[str, Any]:
    """One configuration, in this process: the paired fetch / floor timings."""
    import torch
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.format import Dataset
    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

    torch.set_num_threads(1)
    ds = Dataset(path)
    starts = np.concatenate([[0], np.cumsum(ds.episode_lengths)[:-1]])
    concat = {}
    for key in KEYS:
        a = np.concatenate([ds.read_episode(e, keys=[key])[key] for e in range(len(ds))])
        concat[key] = a.astype(np.float32) if a.dtype.kind == "f" else a
    outs = {k: np.empty((BATCH * SEQ, *v.shape[1:]), v.dtype) for k, v in concat.items()}
    storage = KnonikStorage(path, cache="ram", max_active_episodes=cap, keys=KEYS,
                            tier_limit=tier_limit)
    rb = TensorDictReplayBuffer(storage=storage, sampler=KnonikWindowSampler(SEQ, seed=0),
                                batch_size=BATCH)
    cache = storage.cache
    rows, resident = [], 0
    for _ in range(batches):
        warm = cache.loads >= len(ds)
        t = time.perf_counter()
        batch = rb.sample()
        fetch = time.perf_counter() - t
        steps = starts[batch["episode"].reshape(-1).numpy()] + batch["step"].reshape(-1).numpy()
        del batch
        t = time.perf_counter()
        for key in KEYS:
            np.take(concat[key], steps, axis=0, out=outs[key], mode="clip")
        rows.append((warm, fetch, time.perf_counter() - t))
        resident = max(resident, cache.snapshot().resident_nbytes)
    warm_rows = np.array([r[1:] for r in rows if r[0]])
    if not len(warm_rows):
        raise SystemExit(f"cap={cap}: none of the {batches} batches came after every episode "
                         "was loaded once (no warm batch); raise --batches")
    frames = BATCH * SEQ * sum(1 for v in concat.values() if v.ndim == 4)
    out = {
        "cap": cap, "tier_limit": tier_limit, "batches": batches, "warm_batches": len(warm_rows),
        "warm_fetch_ms": 1e3 * float(warm_rows[:, 0].mean()),
        "warm_floor_ms": 1e3 * float(warm_rows[:, 1].mean()),
        "warm_ratio": float(warm_rows[:, 0].sum() / warm_rows[:, 1].sum()),
        "warm_p99_ms": 1e3 * float(np.percentile(warm_rows[:, 0], 99)),
        "all_ratio": float(sum(r[1] for r in rows) / sum(r[2] for r in rows)),
        "warm_frames_per_s": frames / float(warm_rows[:, 0].mean()),
        "video_decodes": cache.decodes, "loads": cache.loads,
        "decoded_mb_per_episode": sum(int(v.nbytes) for v in concat.values()) / len(ds) / 1e6,
        "peak_resident_decoded_mb": resident / 1e6,
    }
    if cache.tier is not None:
        stats = cache.tier.stats()
        out["tier_mb_per_episode"] = stats.nbytes / max(1, stats.episodes) / 1e6
        out["tier_episodes"], out["tier_hits"] = stats.episodes, stats.hits
    storage.close()
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", help="a Knonik dataset (e.g. 3 converted holdout episodes)")
    parser.add_argument("--cap", type=int, default=2, help="max_active_episodes (default 2)")
    parser.add_argument("--tier-limit", default="1GB", help="tier_limit of the tier run")
    parser.add_argument("--batches", type=int, default=60, help="batches per config (60)")
    parser.add_argument("--quick", action="store_true", help="30 batches per config")
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    batches = 30 if args.quick else args.batches
    if args.one is not None:
        cap, tier = json.loads(args.one)
        print(json.dumps(run_one(args.dataset, cap, tier, batches)))
        return
    configs = {"ram uncapped": (None, None), f"ram cap={args.cap}": (args.cap, None),
               f"ram cap={args.cap} tier={args.tier_limit}": (args.cap, args.tier_limit)}
    results = {}
    for name, config in configs.items():
        cmd = [sys.executable, __file__, args.dataset, "--batches", str(batches),
               "--one", json.dumps(config)]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            sys.stderr.write(done.stderr)
            raise SystemExit(f"bench_cache_tier: the {name!r} run failed (exit "
                             f"{done.returncode}; its output is above)")
        results[name] = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"{'config':28s} {'warm x floor':>12s} {'all x floor':>11s} {'fetch ms':>9s} "
          f"{'floor ms':>9s} {'frames/s':>9s} {'decodes':>7s} {'tier MB/ep':>10s}")
    for name, r in results.items():
        tier = f"{r['tier_mb_per_episode']:.2f}" if "tier_mb_per_episode" in r else "-"
        print(f"{name:28s} {r['warm_ratio']:12.2f} {r['all_ratio']:11.2f} "
              f"{r['warm_fetch_ms']:9.1f} {r['warm_floor_ms']:9.1f} "
              f"{r['warm_frames_per_s']:9.0f} {r['video_decodes']:7d} {tier:>10s}")
    if args.json:
        from knonik_torchrl.machine import describe_machine

        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"dataset": args.dataset, "machine": describe_machine(),
                       "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
