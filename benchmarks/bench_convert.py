# ruff: noqa: E501
"""Conversion throughput: ``knonik convert`` with the local engine and with Ray, on one machine.

The first ``--episodes`` demos of ``--hdf5`` (a LIBERO HDF5 file or folder, in the order
``convert`` reads them) are copied into a scratch folder, then converted with ``--preset``
three ways back to back: the local engine with 1 process, the local engine with
``--workers`` processes, and ``--engine ray`` on a local Ray instance of ``--workers``
CPUs. Ray's start (``ray.init``) is timed apart: the Ray row's episodes/min is the
conversion alone, ``incl. start`` adds the start. Every run must write the same bytes
(episode files and manifest), which the ``identical`` column checks against the first run.

Usage::

    python benchmarks/bench_convert.py --hdf5 data/libero_object --episodes 20 --workers 2

Prints a table and writes JSON (with a machine description) to
``benchmarks/results/bench_convert.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def copy_first_demos(src: str, n: int, dst: Path) -> tuple[int, int]:
    """The first ``n`` demos of ``src`` into HDF5 files of the same names under ``dst``
    (attributes kept); returns ``(episodes, steps)`` copied."""
    from knonik_torchrl.envs import hdf5

    episodes = steps = 0
    root = Path(src) if Path(src).is_dir() else Path(src).parent
    for f in hdf5.iter_hdf5_files(src):
        if episodes == n:
            break
        demos = {}
        for demo in hdf5.list_demos(f)[: n - episodes]:
            arrays = hdf5.read_demo(f, demo)
            demos[demo] = (arrays, hdf5.read_demo_attrs(f, demo))
            steps += int(len(arrays["actions"]))
        episodes += len(demos)
        out = dst / f.relative_to(root)
        out.parent.mkdir(parents=True, exist_ok=True)
        hdf5.write_demos(out, demos, file_attrs=hdf5.read_file_attrs(f))
    return episodes, steps


def digest(dataset: Path) -> str:
    """One SHA-256 over the manifest and every episode file, in name order."""
    h = hashlib.sha256()
    for f in [dataset / "manifest.json", *sorted((dataset / "episodes").iterdir())]:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def run(src: Path, dst: Path, *, preset: str, engine: str, workers: int) -> dict[str, Any]:
    from knonik_torchrl.envs.convert import convert

    t0 = time.perf_counter()
    report = convert(src, dst, preset=preset, workers=workers, engine=engine, progress=False)
    seconds = time.perf_counter() - t0
    return {"engine": engine, "workers": workers, "episodes": report.episodes,
            "seconds": seconds, "episodes_per_min": 60 * report.episodes / seconds,
            "raw_bytes": report.raw_bytes, "encoded_bytes": report.encoded_bytes,
            "digest": digest(dst)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hdf5", required=True, help="LIBERO HDF5 file or folder of them")
    parser.add_argument("--episodes", type=int, default=20, help="demos to convert (the first N)")
    parser.add_argument("--workers", type=int, default=2, help="local processes / Ray CPUs")
    parser.add_argument("--preset", default="lossless", help="codec preset (default lossless)")
    parser.add_argument("--engines", default="local,ray", help="comma-separated: local, ray")
    parser.add_argument("--out", default="benchmarks/results/bench_convert.json")
    args = parser.parse_args(argv)

    from knonik_torchrl.machine import describe_machine

    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="knonik-bench-convert-") as tmp:
        src = Path(tmp) / "src"
        episodes, steps = copy_first_demos(args.hdf5, args.episodes, src)
        if "local" in engines:
            rows.append(run(src, Path(tmp) / "local1", preset=args.preset, engine="local", workers=1))
            if args.workers > 1:
                rows.append(run(src, Path(tmp) / "localN", preset=args.preset, engine="local",
                                workers=args.workers))
        if "ray" in engines:
            import ray

            t0 = time.perf_counter()
            ray.init(num_cpus=args.workers, include_dashboard=False)
            start = time.perf_counter() - t0
            try:
                row = run(src, Path(tmp) / "ray", preset=args.preset, engine="ray",
                          workers=args.workers)
            finally:
                ray.shutdown()
            row["ray_init_s"] = start
            row["episodes_per_min_incl_start"] = 60 * row["episodes"] / (row["seconds"] + start)
            rows.append(row)
    for row in rows:
        row["identical"] = row["digest"] == rows[0]["digest"]
        row["steps_per_s"] = steps / row["seconds"]
    print(f"{episodes} episodes, {steps} steps, preset {args.preset}, {os.cpu_count()} CPUs")
    print(f"{'engine':<7} {'workers':>7} {'seconds':>8} {'ep/min':>8} {'steps/s':>8} {'incl. start':>11} {'identical':>9}")
    for r in rows:
        incl = f"{r['episodes_per_min_incl_start']:.1f}" if "ray_init_s" in r else "-"
        print(f"{r['engine']:<7} {r['workers']:>7} {r['seconds']:>8.1f} {r['episodes_per_min']:>8.1f} "
              f"{r['steps_per_s']:>8.1f} {incl:>11} {str(r['identical']):>9}")
    doc = {"command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
           "machine": describe_machine(), "source": args.hdf5, "episodes": episodes,
           "steps": steps, "preset": args.preset, "runs": rows,
           "identical": all(r["identical"] for r in rows)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1)
    print(f"wrote {args.out}")
    return 0 if doc["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
