# ruff: noqa: E501
"""Low-dim bytes, overall ratio and low-dim encode/decode time, per episode format version.

For each LIBERO episode and preset the episode is encoded three ways, the camera blobs
shared (encoded once, with the preset), so the difference is the low-dim keys and the
header alone:

- ``v1``: every low-dim key whole with the best of the 7 original exact chains
  (``ARRAY_CANDIDATES``), plain JSON header: the original format.
- ``v2``: the ``alias`` / ``constant`` column stage, then the best of those 7 chains,
  plain JSON header (the previous encoder).
- ``v3``: what :func:`knonik_torchrl.format.encode_episode` writes now: the column
  stage, the ``lossless`` preset's 17 low-dim candidates (delta of delta, zigzag,
  planes from the most significant byte, zstd 19 and LZMA) ranked at zstd 3 with only
  the best encoded fully, and the header zstd-compressed (format version 3).

Sizes are whole ``.knk`` files (header, alignment padding included); ratio = raw bytes
of every array / file bytes; the low-dim ratio is raw low-dim bytes / low-dim blob
bytes. Times are CPU seconds of this thread: low-dim encode (the best of ``--repeat``
runs: the machine may be loaded), and decode of the low-dim keys together
(``decode_keys``, aliases resolved, checksums included) and of the camera keys.

Usage::

    python benchmarks/bench_lowdim.py --data data/libero_object --episodes 3   # ~10 min
    python benchmarks/bench_lowdim.py --episodes 5 --lowdim-only               # ~1 min, no cameras
    python benchmarks/bench_lowdim.py --quick                                  # 1 episode, lossy (~1 min)

Writes JSON (with a machine description) to ``benchmarks/results/bench_lowdim.json``
unless ``--out`` says otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import glob
import json
import os
import platform
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

import knonik_torchrl.format.encode as encode_module
from knonik_torchrl.envs import hdf5
from knonik_torchrl.envs.convert import _task_fields
from knonik_torchrl.format import ArraySpec, StreamPolicy, encode_episode, get_preset, stream_kind
from knonik_torchrl.format.episode import EncodedArray, EncodedEpisode, decode_keys, parse_header
from knonik_torchrl.format.presets import ARRAY_CANDIDATES

VERSIONS = ("v1", "v2", "v3")


def _episodes(data: str, n: int) -> list[tuple[str, str]]:
    """``n`` episodes spread over the task files (demo 7k mod D of file k mod F)."""
    files = sorted(glob.glob(os.path.join(data, "*.hdf5")))
    if not files:
        raise SystemExit(f"no *.hdf5 under {data!r}")
    out = []
    for k in range(n):
        f = files[k % len(files)]
        demos = hdf5.list_demos(f)
        out.append((f, demos[(k * 7) % len(demos)]))
    return out


def _lowdim(arrays: dict[str, np.ndarray]) -> list[str]:
    return [k for k, a in arrays.items() if stream_kind(ArraySpec.of(a)) == "array"]


@contextlib.contextmanager
def _previous_encoder() -> Iterator[None]:
    """encode_episode as before the ranking: every candidate encoded in full."""
    saved = encode_module._encode_exact
    encode_module._encode_exact = lambda policy, key, a: policy.encode(key, a)
    try:
        yield
    finally:
        encode_module._encode_exact = saved


def _cpu(fn: Callable[[], Any], repeat: int) -> tuple[Any, float]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.thread_time()
        out = fn()
        best = min(best, time.thread_time() - t0)
    return out, best


def _encode_lowdim(low: dict[str, np.ndarray], preset: str, version: str, repeat: int):
    """``({key: EncodedArray}, CPU seconds)`` of the low-dim keys as ``version`` encodes them."""
    if version == "v3":
        enc, s = _cpu(lambda: encode_episode(low, preset=preset), repeat)
        return dict(enc.arrays), s
    old = dataclasses.replace(get_preset(preset), array=StreamPolicy(ARRAY_CANDIDATES))
    if version == "v2":
        with _previous_encoder():
            enc, s = _cpu(lambda: encode_episode(low, preset=old), repeat)
        return dict(enc.arrays), s

    def whole() -> dict[str, EncodedArray]:
        out = {}
        for key, a in low.items():
            chain, data = old.policy_for(key, ArraySpec.of(a)).encode(key, a)
            out[key] = EncodedArray(ArraySpec.of(a), chain, data)
        return out

    return _cpu(whole, repeat)


def _decode_cpu(data: bytes, keys: list[str], repeat: int) -> float:
    header = parse_header("ep.knk", data, len(data))
    views = {k: header.blob(data, k) for k in header.blobs}
    return _cpu(lambda: decode_keys(header, keys, views), repeat)[1] if keys else 0.0


def _one(f: str, demo: str, preset: str, args: argparse.Namespace) -> dict[str, Any]:
    arrays = hdf5.read_demo(f, demo)
    meta = {**_task_fields(hdf5.read_file_attrs(f), Path(f)), "demo_id": int(demo.split("_")[1]),
            "source_file": os.path.basename(f)}
    low = {k: arrays[k] for k in _lowdim(arrays)}
    cams = {} if args.lowdim_only else {k: a for k, a in arrays.items() if k not in low}
    cam_enc = encode_episode(cams, preset=preset).arrays if cams else {}
    row: dict[str, Any] = {"preset": preset, "file": os.path.basename(f), "demo": demo,
                           "steps": len(next(iter(low.values()))),
                           "raw_lowdim": sum(a.nbytes for a in low.values()),
                           "raw": sum(a.nbytes for a in low.values()) + sum(a.nbytes for a in cams.values())}
    for version in VERSIONS:
        enc_low, encode_s = _encode_lowdim(low, preset, version, args.repeat)
        ep = EncodedEpisode(row["steps"], {**cam_enc, **enc_low}, preset, meta)
        data, _ = ep.to_bytes(compress_header=version == "v3")
        header = parse_header("ep.knk", data, len(data))
        row[version] = {
            "lowdim_bytes": sum(len(e.data) for e in enc_low.values()),
            "camera_bytes": sum(len(e.data) for e in cam_enc.values()),
            "header_bytes": header.header_nbytes, "file_bytes": len(data),
            "format_version": header.version, "lowdim_encode_cpu_s": encode_s,
            "lowdim_decode_cpu_s": _decode_cpu(data, list(low), args.repeat),
            "camera_decode_cpu_s": _decode_cpu(data, list(cams), 1),
            "chains": {k: "+".join(c.name for c in e.chain) for k, e in enc_low.items()},
        }
    return row


def run(args: argparse.Namespace, presets: list[str], n: int) -> dict[str, Any]:
    rows = [_one(f, demo, p, args) for p in presets for f, demo in _episodes(args.data, n)]
    summary: dict[str, Any] = {}
    for p in presets:
        mine = [r for r in rows if r["preset"] == p]
        raw, raw_low = sum(r["raw"] for r in mine), sum(r["raw_lowdim"] for r in mine)
        summary[p] = {v: {"lowdim_ratio": raw_low / sum(r[v]["lowdim_bytes"] for r in mine),
                          "ratio": raw / sum(r[v]["file_bytes"] for r in mine),
                          "header_bytes_per_episode": sum(r[v]["header_bytes"] for r in mine) / len(mine),
                          "lowdim_encode_cpu_s_per_episode": sum(r[v]["lowdim_encode_cpu_s"] for r in mine) / len(mine),
                          "lowdim_decode_cpu_s_per_episode": sum(r[v]["lowdim_decode_cpu_s"] for r in mine) / len(mine),
                          "camera_decode_cpu_s_per_episode": sum(r[v]["camera_decode_cpu_s"] for r in mine) / len(mine)}
                      for v in VERSIONS}
    return {"episodes": rows, "summary": summary}


def _print(results: dict[str, Any], cameras: bool) -> None:
    for p, s in results["summary"].items():
        rows = [r for r in results["episodes"] if r["preset"] == p]
        print(f"\n== {p}: {len(rows)} episode(s){'' if cameras else ' (low-dim keys only)'}")
        print(f"{'episode':34} {'steps':>5} " + " ".join(f"{v + ' low':>9} {v + ' all':>8}" for v in VERSIONS))
        for r in rows:
            cells = " ".join(f"{r['raw_lowdim'] / r[v]['lowdim_bytes']:8.3f}x {r['raw'] / r[v]['file_bytes']:7.2f}x" for v in VERSIONS)
            print(f"{r['file'][:24] + ':' + r['demo']:34} {r['steps']:5d} {cells}")
        for v in VERSIONS:
            t = s[v]
            print(f"{v}: low-dim {t['lowdim_ratio']:.3f}x, overall {t['ratio']:.2f}x, header {t['header_bytes_per_episode']:.0f} B; "
                  f"low-dim encode {t['lowdim_encode_cpu_s_per_episode']:.3f} s, decode {1e3 * t['lowdim_decode_cpu_s_per_episode']:.2f} ms; "
                  f"cameras decode {1e3 * t['camera_decode_cpu_s_per_episode']:.1f} ms (CPU per episode)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/libero_object", help="directory of LIBERO *.hdf5 files")
    parser.add_argument("--episodes", type=int, default=3, help="episodes, spread over the files")
    parser.add_argument("--presets", default="lossless,lossy", help="comma-separated presets")
    parser.add_argument("--repeat", type=int, default=3, help="runs per low-dim timing (the best counts)")
    parser.add_argument("--lowdim-only", action="store_true", help="skip the cameras (seconds, not minutes)")
    parser.add_argument("--quick", action="store_true", help="1 episode, lossy only")
    parser.add_argument("--out", default=None, help="JSON output ('' for none; default: benchmarks/results/"
                        "bench_lowdim.json, bench_lowdim_quick.json with --quick)")
    args = parser.parse_args()
    if args.out is None:  # a smoke run keeps the full run's file
        name = "bench_lowdim_quick.json" if args.quick else "bench_lowdim.json"
        args.out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", name)
    n, presets = (1, ["lossy"]) if args.quick else (args.episodes, args.presets.split(","))
    if args.lowdim_only:
        presets = presets[:1]  # every preset stores low-dim keys alike
    results = run(args, presets, n)
    results["machine"] = {"platform": platform.platform(), "cpus": os.cpu_count(),
                          "python": platform.python_version()}
    _print(results, not args.lowdim_only)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
