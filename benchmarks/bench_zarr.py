#!/usr/bin/env python
"""Zarr v3 vs Knonik on the same frames: bytes on disk and window-loading latency.

Writes one task's episodes of a Knonik dataset (lossless: the frames of the source
HDF5, bit for bit) to a Zarr v3 store twice, without a compressor and with Zarr's
default one, and times ``[B, T]`` window batches read by one process and by torch
DataLoader workers, next to the Knonik loader on the dataset itself. The study runs
the same function (``knonik_torchrl.study.ablations.zarr_ablation``).

Example::

    python benchmarks/bench_zarr.py --dataset data/study_cpu_work/datasets/lossless \\
        --task 0 --batches 30 --out /tmp/zarr.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, help="Knonik dataset (lossless) to copy into Zarr")
    p.add_argument("--task", type=int, default=None, help="only this task's episodes")
    p.add_argument("--batches", type=int, default=30, help="batches per configuration (30)")
    p.add_argument("--batch-size", type=int, default=16, help="windows per batch (16)")
    p.add_argument("--seq-len", type=int, default=10, help="steps per window (10)")
    p.add_argument("--workers", type=int, default=2, help="DataLoader workers of the parallel row")
    p.add_argument("--chunk-steps", type=int, default=10, help="Zarr chunk length in steps (10)")
    p.add_argument("--work", default=None, help="scratch directory (default: a temporary one)")
    p.add_argument("--out", default=None, help="also write the result as JSON here")
    args = p.parse_args(argv)

    from knonik_torchrl.machine import describe_machine as _machine
    from knonik_torchrl.study.ablations import zarr_ablation
    from knonik_torchrl.study.aggregate import zarr_table
    from knonik_torchrl.study.protocol import StudyLayout
    from knonik_torchrl.study.results import Study

    with tempfile.TemporaryDirectory(prefix="bench-zarr-", dir=args.work) as work:
        res = zarr_ablation(
            args.dataset, work, task=args.task, batches=args.batches, batch_size=args.batch_size,
            seq_len=args.seq_len, obs_keys=("agentview_rgb", "eye_in_hand_rgb", "gripper_states",
                                            "joint_states"),
            workers=args.workers, chunk_steps=args.chunk_steps, knonik_dataset=args.dataset)
    res["machine"] = _machine()
    res["command"] = "python benchmarks/bench_zarr.py " + " ".join(argv or sys.argv[1:])
    print(zarr_table(Study(layout=StudyLayout("."), ablations={"zarr": res})).markdown(
        heading=True))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
