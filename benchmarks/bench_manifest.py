"""Manifest scaling: commit cost, bytes written per commit and open time against N.

The current layout (format version 2: a small ``manifest.json`` index plus immutable
manifest segments, folded now and then) is measured by committing tiny pre-encoded
episodes (1 step, ``DatasetWriter.add_encoded``) up to each point N and timing the
``--window`` commits that follow; the old layout (version 1: one ``manifest.json``
rewritten whole per commit) by building its document of N entries directly and timing
the same rewrite the old writer did (encode the whole document, write it atomically),
so no O(N^2) run is needed. Bytes written per commit count every file the commit
writes (episode, segments, index; for the old layout episode + document). Open time is
``Dataset(path)`` on the N-episode dataset, best of 3.

    nice -n 15 .venv/bin/python benchmarks/bench_manifest.py            # ~1-2 minutes
    nice -n 15 .venv/bin/python benchmarks/bench_manifest.py --tiny     # seconds

Prints a table and writes JSON (machine description, exact command) to
``benchmarks/results/bench_manifest.json`` (``--out`` to change).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.format import Dataset, DatasetWriter, encode_episode
from knonik_torchrl.format.episode import dumps_json
from knonik_torchrl.format.io import LocalFileSystem
from knonik_torchrl.format.manifest import MANIFEST

RESULTS = Path(__file__).parent / "results" / "bench_manifest.json"
TINY_RESULTS = RESULTS.with_name("bench_manifest_tiny.json")  # a smoke run keeps the full one


class _Counting:
    """Counts the bytes :meth:`LocalFileSystem.write_atomic` writes while installed."""

    def __init__(self) -> None:
        self.bytes = 0
        self._real = LocalFileSystem.write_atomic

    def __enter__(self) -> _Counting:
        real, counter = self._real, self

        def counted(fs: LocalFileSystem, path: str, data: bytes) -> None:
            counter.bytes += len(data)
            real(fs, path, data)

        LocalFileSystem.write_atomic = counted  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        LocalFileSystem.write_atomic = self._real  # type: ignore[method-assign]


def _open_time(path: Path) -> float:
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        Dataset(path)
        best = min(best, time.perf_counter() - t)
    return best


def bench_new(points: list[int], window: int, root: Path) -> list[dict[str, Any]]:
    enc = encode_episode({"x": np.zeros((1, 2), np.float32)}, preset="lossless")
    path = root / "new"
    rows = []
    with DatasetWriter(path, preset="lossless") as w:
        for n in points:
            while len(w) < n:
                w.add_encoded(enc, metadata={"demo_id": len(w)})
            open_s = _open_time(path)
            times, written = [], []
            for _ in range(window):
                with _Counting() as c:
                    t = time.perf_counter()
                    w.add_encoded(enc, metadata={"demo_id": len(w)})
                    times.append(time.perf_counter() - t)
                written.append(c.bytes)
            index = json.loads((path / MANIFEST).read_text())
            rows.append({
                "layout": "v2 index + segments", "episodes": n,
                "commit_ms_median": 1e3 * statistics.median(times),
                "commit_ms_mean": 1e3 * statistics.mean(times),
                "bytes_per_commit_mean": statistics.mean(written),
                "open_s": open_s, "segments": len(index["segments"]),
                "index_bytes": (path / MANIFEST).stat().st_size,
            })
    return rows


def bench_old(points: list[int], window: int, root: Path) -> list[dict[str, Any]]:
    """The version-1 writer's per-commit work, on a document of N entries built directly."""
    enc = encode_episode({"x": np.zeros((1, 2), np.float32)}, preset="lossless")
    path = root / "old"
    with DatasetWriter(path, preset="lossless") as w:
        w.add_encoded(enc, metadata={"demo_id": 0})
    doc = json.loads(
        json.dumps({**Dataset(path)._manifest, "format_version": 1})  # the v1 shape
    )
    for key in ("generation", "num_episodes"):
        doc.pop(key, None)
    template = doc["episodes"][0]
    template.pop("episode", None)
    data, _ = enc.to_bytes({"demo_id": 0})
    fs = LocalFileSystem()
    rows = []
    for n in points:
        doc["episodes"] = [
            {**template, "file": f"episodes/episode_{i:06d}.knk", "metadata": {"demo_id": i}}
            for i in range(n)
        ]
        fs.write_atomic(str(path / MANIFEST), dumps_json(doc, indent=1).encode())
        for i in range(1, n):  # every entry needs its file for open to mean the same
            target = path / "episodes" / f"episode_{i:06d}.knk"
            if not target.exists():
                target.write_bytes(data)
        open_s = _open_time(path)
        times, written = [], []
        for _ in range(window):
            t = time.perf_counter()
            fs.write_atomic(str(path / "episodes" / "next.knk"), data)
            doc["episodes"].append({**template, "metadata": {"demo_id": len(doc["episodes"])}})
            blob = dumps_json(doc, indent=1).encode()
            fs.write_atomic(str(path / MANIFEST), blob)
            times.append(time.perf_counter() - t)
            written.append(len(data) + len(blob))
            doc["episodes"].pop()
        rows.append({
            "layout": "v1 single document", "episodes": n,
            "commit_ms_median": 1e3 * statistics.median(times),
            "commit_ms_mean": 1e3 * statistics.mean(times),
            "bytes_per_commit_mean": statistics.mean(written), "open_s": open_s,
            "segments": 0, "index_bytes": (path / MANIFEST).stat().st_size,
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--points", default="100,1000,3000,10000",
                   help="comma-separated dataset sizes N (default: %(default)s)")
    p.add_argument("--window", type=int, default=20, help="commits timed at each N")
    p.add_argument("--no-old", action="store_true", help="skip the version-1 layout")
    p.add_argument("--tiny", action="store_true", help="N = 20, 50; a smoke test")
    p.add_argument("--out", type=Path, default=None,
                   help=f"JSON output (default {RESULTS}; with --tiny {TINY_RESULTS.name})")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = TINY_RESULTS if args.tiny else RESULTS
    # ascending: one writer grows the dataset from point to point
    points = [20, 50] if args.tiny else sorted({int(x) for x in args.points.split(",")})
    window = 5 if args.tiny else args.window
    with tempfile.TemporaryDirectory() as tmp:
        rows = bench_new(points, window, Path(tmp))
        if not args.no_old:
            rows += bench_old(points, window, Path(tmp))
    print(f"{'layout':22} {'N':>7} {'commit ms':>10} {'mean ms':>8} {'bytes/commit':>13} "
          f"{'open s':>8} {'segments':>8}")
    for r in rows:
        print(f"{r['layout']:22} {r['episodes']:7d} {r['commit_ms_median']:10.2f} "
              f"{r['commit_ms_mean']:8.2f} {r['bytes_per_commit_mean']:13.0f} "
              f"{r['open_s']:8.3f} {r['segments']:8d}")
    from knonik_torchrl.machine import describe_machine

    result = {"benchmark": "bench_manifest", "command": " ".join(sys.argv),
              "machine": describe_machine(device="cpu"), "window": window, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
