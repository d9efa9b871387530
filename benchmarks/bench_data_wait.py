# ruff: noqa: E501
"""Data wait of the trainer with each loader, measured back to back on one machine.

Trains the same ``cpu-small`` policy (same seed, sampler settings and steps) once per loader
and reports what ``metrics.json`` records: data wait ``gap / (step + gap)``, batch-fetch and
inter-step-gap means, stalls, time to first batch and throughput. Issue 5's bar: the Knonik
loader's data wait below 5% on this machine, with the robomimic HDF5 loader's figure from
the same session beside it.

Usage::

    python benchmarks/bench_data_wait.py --knonik runs/task0_60min/lossless \\
        --hdf5 runs/task0_60min/hdf5_export --task 0 --steps 76

``--hdf5`` is the same demonstrations as LIBERO HDF5 (``knonik export-hdf5`` writes them
bit-exactly from a lossless dataset). Writes ``benchmarks/results/bench_data_wait.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile

FIELDS = ["data_wait_fraction", "batch_fetch_s", "inter_step_gap_s", "stall_count",
          "time_to_first_batch_s", "throughput_samples_per_s", "steps", "train_time_s"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--knonik", required=True, help="Knonik dataset directory")
    parser.add_argument("--hdf5", required=True, help="the same demos as LIBERO HDF5 (file or folder)")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--steps", type=int, default=76, help="training steps per loader")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the training step")
    parser.add_argument("--loaders", nargs="*", default=["knonik", "robomimic-hdf5"])
    parser.add_argument("--out", default="benchmarks/results/bench_data_wait.json")
    args = parser.parse_args(argv)

    from knonik_torchrl.machine import describe_machine
    from knonik_torchrl.trainers import TrainConfig, train

    results = {}
    with tempfile.TemporaryDirectory(prefix="knonik-data-wait-") as tmp:
        for loader in args.loaders:
            data = args.knonik if loader == "knonik" else args.hdf5
            metrics = train(TrainConfig(
                data=data, task=args.task, out=os.path.join(tmp, loader), loader=loader,
                epochs=1, steps_per_epoch=args.steps, num_threads=args.threads, progress=False,
                loader_kwargs={"cache_dir": os.path.join(tmp, "cache")} if loader == "knonik" else {},
            ))
            results[loader] = {k: metrics.get(k) for k in FIELDS}
    print(f"{'loader':<16} {'data wait':>9} {'fetch ms':>9} {'gap ms':>7} {'stalls':>6} {'TTFB s':>7} {'samples/s':>9}")
    for loader, r in results.items():
        print(f"{loader:<16} {100 * r['data_wait_fraction']:>8.2f}% {1e3 * r['batch_fetch_s']['mean']:>9.1f} "
              f"{1e3 * r['inter_step_gap_s']['mean']:>7.1f} {r['stall_count']:>6} "
              f"{r['time_to_first_batch_s']:>7.2f} {r['throughput_samples_per_s']:>9.1f}")
    knonik = results.get("knonik")
    acceptance = None
    if knonik is not None:
        acceptance = {"knonik data wait < 5%": knonik["data_wait_fraction"] < 0.05}
        print(f"[{'PASS' if acceptance['knonik data wait < 5%'] else 'FAIL'}] knonik data wait "
              f"{100 * knonik['data_wait_fraction']:.2f}% < 5%")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
                   "machine": describe_machine(), "task": args.task, "steps": args.steps,
                   "threads": args.threads, "results": results, "acceptance": acceptance},
                  f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
