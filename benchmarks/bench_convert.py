# ruff: noqa: E501
"""Conversion throughput: ``knonik convert`` per engine and per codec plan, on one machine.

The first ``--episodes`` demos of ``--hdf5`` (a LIBERO HDF5 file or folder, in the order
``convert`` reads them) are copied into a scratch folder, then converted with ``--preset``
once per codec plan of ``--codec-plans`` (``search``: every candidate codec on every
episode, the encoder before codec plans; ``auto``: a search on ``--plan-episodes`` sample
episodes, then one encode per stream) and per engine: the local engine with 1 process
(unless ``--no-single``), with ``--workers`` processes, and ``--engine ray`` on a local
Ray instance of ``--workers`` CPUs. Ray's start (``ray.init``) is timed apart.

Per run: seconds, episodes/min, episodes/min/core (wall: episodes/min divided by the
processes; CPU: episodes per CPU-minute of this process and its worker processes, which a
busy machine does not distort; not measured for Ray, whose workers are not our children)
and the ratio. Runs of one plan must write the same bytes (``identical``). For each
engine/worker setting run with both ``search`` and ``auto``, the table compares them: the
speed-up, the ratio cost of the plan, how often the plan's chain is the one the search
kept (per episode and camera, the sample episodes excluded) and, for a lossless preset,
that both datasets decode to the same arrays.

Usage::

    python benchmarks/bench_convert.py --hdf5 data/libero_object --episodes 50 --workers 2 \\
        --engines local --no-single        # search vs auto, ~6 min on 2 cores
    python benchmarks/bench_convert.py --hdf5 data/libero_object --episodes 20 --workers 2

Prints tables and writes JSON (with a machine description) to
``benchmarks/results/bench_convert.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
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


def _cpu_seconds() -> float:
    """CPU time of this process and of its finished (reaped) child processes."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def run(src: Path, dst: Path, *, preset: str, engine: str, workers: int, plan: str,
        plan_episodes: int) -> dict[str, Any]:
    from knonik_torchrl.envs.convert import convert

    t0, c0 = time.perf_counter(), _cpu_seconds()
    report = convert(src, dst, preset=preset, workers=workers, engine=engine, progress=False,
                     codec_plan=plan, plan_episodes=plan_episodes)
    seconds, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    row = {"engine": engine, "workers": workers, "codec_plan": plan, "episodes": report.episodes,
           "seconds": seconds, "episodes_per_min": 60 * report.episodes / seconds,
           "episodes_per_min_per_core_wall": 60 * report.episodes / seconds / workers,
           "cpu_seconds": None if engine == "ray" else cpu,
           "episodes_per_cpu_min": None if engine == "ray" else 60 * report.episodes / cpu,
           "raw_bytes": report.raw_bytes, "encoded_bytes": report.encoded_bytes,
           "ratio": report.raw_bytes / report.encoded_bytes, "plan": report.codec_plan,
           "dataset": str(dst), "digest": digest(dst)}
    print(f"  {engine} x{workers} {plan}: {seconds:.1f} s, {row['ratio']:.2f}x", file=sys.stderr)
    return row


def compare_plans(search: dict[str, Any], auto: dict[str, Any], *, lossless: bool,
                  verify: bool) -> dict[str, Any]:
    """Speed, ratio and per-stream agreement of an ``auto`` run against a ``search`` run."""
    from knonik_torchrl.format import ArraySpec, Dataset, stream_kind

    a, s = Dataset(auto["dataset"]), Dataset(search["dataset"])
    cams = [k for k, v in s.schema.items() if stream_kind(ArraySpec(v.dtype, (1, *v.shape))) != "array"]
    sampled = {str(x) for x in (auto["plan"] or {}).get("sample", [])}
    same = total = 0
    per_key: dict[str, dict[str, int]] = {k: {"same": 0, "total": 0, "auto_bytes": 0, "search_bytes": 0} for k in cams}
    for i in range(len(s)):
        ea, es = a.episode(i), s.episode(i)
        label = f"{es.metadata['source_file']}:{es.metadata.get('hdf5_demo', i)}"
        for k in cams:
            per_key[k]["auto_bytes"] += ea.key_nbytes[k]
            per_key[k]["search_bytes"] += es.key_nbytes[k]
            if label in sampled:
                continue
            hit = ea.codecs[k] == es.codecs[k]
            per_key[k]["same"] += hit
            per_key[k]["total"] += 1
            same, total = same + hit, total + 1
    arrays_equal = None
    if lossless and verify:
        arrays_equal = all(
            all(x[k].tobytes() == y[k].tobytes() for k in x)
            for x, y in zip(a.iter_episodes(), s.iter_episodes(), strict=True)
        )
    cpu = (search["cpu_seconds"] / auto["cpu_seconds"]) if auto["cpu_seconds"] else None
    return {"engine": auto["engine"], "workers": auto["workers"],
            "speedup_wall": search["seconds"] / auto["seconds"], "speedup_cpu": cpu,
            "ratio_search": search["ratio"], "ratio_auto": auto["ratio"],
            "ratio_cost": auto["encoded_bytes"] / search["encoded_bytes"] - 1,
            "agreement": same / total if total else None, "streams_compared": total,
            "per_key": {k: {**v, "agreement": v["same"] / v["total"] if v["total"] else None,
                            "ratio_cost": v["auto_bytes"] / v["search_bytes"] - 1}
                        for k, v in per_key.items()},
            "lossless_arrays_equal": arrays_equal}


def _configs(engines: list[str], workers: int, single: bool) -> list[tuple[str, int]]:
    out = []
    if "local" in engines:
        out += [("local", 1)] if single or workers == 1 else []
        out += [("local", workers)] if workers > 1 else []
    if "ray" in engines:
        out.append(("ray", workers))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hdf5", required=True, help="LIBERO HDF5 file or folder of them")
    parser.add_argument("--episodes", type=int, default=20, help="demos to convert (the first N)")
    parser.add_argument("--workers", type=int, default=2, help="local processes / Ray CPUs")
    parser.add_argument("--preset", default="lossless", help="codec preset (default lossless)")
    parser.add_argument("--engines", default="local,ray", help="comma-separated: local, ray")
    parser.add_argument("--no-single", action="store_true", help="skip the 1-process local run")
    parser.add_argument("--codec-plans", default="search,auto",
                        help="comma-separated codec plans to compare (default search,auto)")
    parser.add_argument("--plan-episodes", type=int, default=3,
                        help="sample episodes of the auto plan (default 3)")
    parser.add_argument("--no-verify", action="store_true",
                        help="skip decoding both datasets to compare their arrays")
    parser.add_argument("--out", default="benchmarks/results/bench_convert.json")
    args = parser.parse_args(argv)

    from knonik_torchrl.format import get_preset
    from knonik_torchrl.machine import describe_machine

    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    plans = [p.strip() for p in args.codec_plans.split(",") if p.strip()]
    rows: list[dict[str, Any]] = []
    comparisons: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="knonik-bench-convert-") as tmp:
        src = Path(tmp) / "src"
        episodes, steps = copy_first_demos(args.hdf5, args.episodes, src)
        for engine, workers in _configs(engines, args.workers, not args.no_single):
            start = None
            if engine == "ray":
                import ray

                t0 = time.perf_counter()
                ray.init(num_cpus=workers, include_dashboard=False)
                start = time.perf_counter() - t0
            try:
                for plan in plans:
                    row = run(src, Path(tmp) / f"{engine}{workers}-{plan}", preset=args.preset,
                              engine=engine, workers=workers, plan=plan,
                              plan_episodes=args.plan_episodes)
                    if start is not None:
                        row["ray_init_s"] = start
                        row["episodes_per_min_incl_start"] = 60 * row["episodes"] / (row["seconds"] + start)
                    rows.append(row)
            finally:
                if engine == "ray":
                    ray.shutdown()
            mine = {r["codec_plan"]: r for r in rows if (r["engine"], r["workers"]) == (engine, workers)}
            if {"search", "auto"} <= set(mine):
                comparisons.append(compare_plans(mine["search"], mine["auto"],
                                                 lossless=get_preset(args.preset).lossless,
                                                 verify=not args.no_verify))
    for row in rows:
        first = next(r for r in rows if r["codec_plan"] == row["codec_plan"])
        row["identical"] = row["digest"] == first["digest"]
        row["steps_per_s"] = steps / row["seconds"]
    print(f"{episodes} episodes, {steps} steps, preset {args.preset}, {os.cpu_count()} CPUs")
    print(f"{'engine':<7} {'workers':>7} {'plan':>7} {'seconds':>8} {'ep/min':>7} {'ep/min/core':>11} "
          f"{'ep/cpu-min':>10} {'ratio':>7} {'incl. start':>11} {'identical':>9}")
    for r in rows:
        incl = f"{r['episodes_per_min_incl_start']:.1f}" if "ray_init_s" in r else "-"
        cpu = "-" if r["episodes_per_cpu_min"] is None else f"{r['episodes_per_cpu_min']:.2f}"
        print(f"{r['engine']:<7} {r['workers']:>7} {r['codec_plan']:>7} {r['seconds']:>8.1f} "
              f"{r['episodes_per_min']:>7.2f} {r['episodes_per_min_per_core_wall']:>11.2f} {cpu:>10} "
              f"{r['ratio']:>7.3f} {incl:>11} {str(r['identical']):>9}")
    for c in comparisons:
        cpu = "-" if c["speedup_cpu"] is None else f"{c['speedup_cpu']:.2f}x"
        agree = "-" if c["agreement"] is None else f"{100 * c['agreement']:.1f}%"
        print(f"\nauto vs search ({c['engine']} x{c['workers']}): {c['speedup_wall']:.2f}x faster (wall), "
              f"{cpu} (CPU); ratio {c['ratio_auto']:.3f}x vs {c['ratio_search']:.3f}x "
              f"({100 * c['ratio_cost']:+.2f}% bytes); the plan's chain is the search's on {agree} "
              f"of {c['streams_compared']} streams outside the sample; lossless arrays equal: "
              f"{c['lossless_arrays_equal']}")
        for k, v in c["per_key"].items():
            a = "-" if v["agreement"] is None else f"{100 * v['agreement']:.1f}%"
            print(f"  {k:<24} agreement {a:>6}  bytes {100 * v['ratio_cost']:+.2f}%")
    doc = {"command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
           "machine": describe_machine(), "source": args.hdf5, "episodes": episodes,
           "steps": steps, "preset": args.preset, "plan_episodes": args.plan_episodes,
           "runs": [{k: v for k, v in r.items() if k != "dataset"} for r in rows],
           "plan_comparisons": comparisons, "identical": all(r["identical"] for r in rows)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1)
    print(f"wrote {args.out}")
    ok = doc["identical"] and all(c["lossless_arrays_equal"] is not False for c in comparisons)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
