# ruff: noqa: E501
"""Loader benchmark: Knonik vs raw HDF5 + stock DataLoader vs TorchRL's own storages.

One run, one machine, the same LIBERO data, batches of 32 windows x 10 steps with both
cameras, proprio (gripper + joint states) and actions, in the common batch format of
:func:`knonik_torchrl.loaders.make_loader`:

* A ``robomimic-hdf5``: robomimic 0.3.0 ``SequenceDataset`` as LIBERO configures it
  (``seq_length=10``, pads on, ``hdf5_cache_mode="low_dim"``) through
  ``torch.utils.data.DataLoader`` (``RandomSampler``, 2 workers = the cores here);
* B ``memmap``: TorchRL ``LazyMemmapStorage`` + ``SliceSampler``;
* C ``compressed``: TorchRL ``CompressedListStorage`` (zstd) + ``SliceSampler``;
* Knonik lossless / lossy x ``cache="ram" | "mmap"`` x ``max_active_episodes`` None / 8,
  plus the lossy ``ram``, cap-8 configuration on half of the episodes (memory must not
  grow with dataset size).

Every configuration runs in a fresh subprocess, after an ``os.sync()`` so that the
files earlier ones wrote are not written back during its timed passes (so peak RSS,
sampled over the process tree every 10 ms from ``/proc`` and read exactly from the
kernel's high-water mark for the process itself, is its own) and reports: time to first
batch (loader
construction included; B/C also report the time to build their storage), a cold pass
(the first ``--cold-batches`` batches, decoding included; default one epoch of
windows), a warm pass (``--warm-batches`` more), batch-fetch mean / p50 / p99 ms,
windows/s, peak RSS above the process's own baseline, bytes on disk; Knonik configurations
without a cap also report the numpy copy floor (below). The baseline is
taken once the loader's modules are imported and multiprocessing's resource tracker
(a ~13 MiB helper process that every TorchRL storage and every DataLoader worker pool
starts) runs, before any data is read. Knonik ``mmap``
configurations also report the time to first batch of a restarted process that finds
the decoded-episode files of the first one.

The copy floor (as in ``benchmarks/bench_gather.py``): the batch's bytes copied with no
per-window work, one ``np.take(..., out=preallocated)`` per key from the decoded episodes
concatenated (in the dtypes the loader returns), for the sampler's own batch indices.
After the warm pass, ``--warm-batches`` more loader batches and as many floor copies run
interleaved (floor, batch, floor, batch...), so that both see the same machine;
``floor.ratio`` is the median over pairs of batch time / floor time (``ratio_means`` the
ratio of the means, ``cpu_ratio`` the median in process CPU time, steadier on a shared
machine), and the acceptance check wants ``ratio`` <= 1.35 for the uncapped
configurations.

The process exits 1 when a configuration failed (its stderr is printed and kept in the
JSON), so a broken run is not mistaken for a result.

Usage::

    python benchmarks/bench_loader.py --hdf5 data/libero_object
    python benchmarks/bench_loader.py --hdf5 data/libero_object --quick   # fewer batches
    python benchmarks/bench_loader.py --hdf5 DIR_OF_A_FEW_DEMOS --work /tmp/kb --quick \
        --cold-batches 5 --warm-batches 5                                    # a smoke run

Converted Knonik datasets are kept in ``--work`` (default ``/tmp/knonik-bench``) and
reused by later runs. Prints a table and writes ``benchmarks/results/bench_loader.json``.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

_RESULTS = Path(__file__).resolve().parent / "results"

KEYS = ["obs/agentview_rgb", "obs/eye_in_hand_rgb", "obs/gripper_states", "obs/joint_states", "actions"]
BATCH, SEQ = 32, 10


# ----------------------------------------------------------------------------- data
def _encode(args: tuple[str, str, str]) -> Any:
    import h5py

    from knonik_torchrl.format import encode_episode

    file, demo, preset = args
    with h5py.File(file, "r") as f:
        group = f[f"data/{demo}"]
        arrays = {}

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                arrays[name] = obj[()]

        group.visititems(visit)
        language = f["data"].attrs.get("language_instruction", "")
    arrays = {k: v for k, v in arrays.items() if k in KEYS}
    return encode_episode(arrays, preset=preset), (str(language), demo)


def hdf5_files(src: str) -> list[str]:
    files = sorted(glob.glob(os.path.join(src, "*.hdf5")))
    if not files:
        raise SystemExit(f"{src}: no .hdf5 files (LIBERO layout); collect them first (knonik collect-libero).")
    return files


def convert(src: str, dst: str, preset: str, workers: int) -> str:
    """LIBERO HDF5 directory -> Knonik dataset (the benchmark's keys), reused when complete."""
    import h5py

    from knonik_torchrl.format import Dataset, DatasetWriter, is_dataset

    files = hdf5_files(src)
    jobs = []
    for file in files:
        with h5py.File(file, "r") as f:
            demos = sorted(f["data"].keys(), key=lambda d: int(d.split("_")[-1]))
        jobs += [(file, demo) for demo in demos]
    done: set[tuple[str, int]] = set()
    if is_dataset(dst):  # append what is missing
        ds = Dataset(dst)
        done = {(ds.episode(i).metadata["source_file"], ds.episode(i).metadata["demo_id"]) for i in range(len(ds))}
    todo = [(file, demo) for file, demo in jobs if (os.path.basename(file), int(demo.split("_")[-1])) not in done]
    if not todo:
        return dst
    t0 = time.time()
    with ProcessPoolExecutor(workers) as pool, DatasetWriter(dst, preset=preset, append=bool(done)) as writer:
        results = pool.map(_encode, [(file, demo, preset) for file, demo in todo])
        for (file, demo), (encoded, (language, _)) in zip(todo, results, strict=True):
            writer.add_encoded(encoded, metadata={
                "task": os.path.basename(file).removesuffix("_demo.hdf5"), "suite": "libero_object",
                "language_instruction": language, "demo_id": int(demo.split("_")[-1]),
                "source_file": os.path.basename(file)})
    print(f"converted {len(todo)} episodes to {preset} in {time.time() - t0:.0f} s -> {dst}", flush=True)
    return dst


def hdf5_key_bytes(src: str) -> int:
    """Bytes the benchmark's keys take in the (uncompressed) HDF5 files."""
    import h5py

    total = 0
    for file in hdf5_files(src):
        with h5py.File(file, "r") as f:
            for demo in f["data"]:
                total += sum(f[f"data/{demo}/{k}"].id.get_storage_size() for k in KEYS)
    return total


def dir_bytes(path: str) -> int:
    if os.path.isfile(path):
        return os.path.getsize(path)
    return sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs)


# ---------------------------------------------------------------------- one config
class RSSMonitor:
    """Peak RSS of this process and its children.

    The process tree is sampled every 10 ms with
    :func:`knonik_torchrl.metrics.process_tree_rss` (``/proc`` for the tree only); this
    process's own peak is also read exactly from the kernel's high-water mark
    (:func:`~knonik_torchrl.metrics.peak_rss`, reset on entry), so a peak between two
    samples is not missed. A child younger than 0.2 s is skipped:
    between fork and exec a subprocess (e.g. a library probing a shared object at import)
    briefly reports the whole parent's RSS, which once added ~240 MiB to a single sample.
    """

    def __init__(self) -> None:
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def rss() -> int:
        from knonik_torchrl.metrics import process_tree_rss

        return process_tree_rss(min_child_age_s=0.2)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self.rss())
            time.sleep(0.01)

    def __enter__(self) -> RSSMonitor:
        from knonik_torchrl.metrics import reset_peak_rss

        self._exact = reset_peak_rss()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        from knonik_torchrl.metrics import peak_rss

        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.rss(), (peak_rss() or 0) if self._exact else 0)


def stats(times: list[float]) -> dict[str, float]:
    a = np.asarray(times) * 1e3
    return {"mean_ms": float(a.mean()), "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)), "windows_per_s": float(BATCH / (a.mean() / 1e3)),
            "total_s": float(a.sum() / 1e3), "batches": int(a.size)}


# The modules each loader kind runs on, imported before the RSS baseline is taken: the
# baseline is the process with its libraries loaded and no data, so "RSS above baseline"
# counts data (decoded episodes, batches, worker copies), not library code.
LOADER_MODULES = {
    "knonik": ["av", "knonik_torchrl.format", "knonik_torchrl.samplers",
               "knonik_torchrl.storages.knonik_storage", "torchrl.data"],
    "robomimic-hdf5": ["h5py", "robomimic.utils.dataset", "robomimic.utils.obs_utils"],
    "memmap": ["torchrl.data", "knonik_torchrl.format"],
    "compressed": ["torchrl.data", "knonik_torchrl.format"],
}


def copy_floor(loader: Any, batches: int) -> dict[str, Any]:
    """The numpy copy floor of a Knonik loader's batches, interleaved with its own batches.

    The decoded episodes (every one: a cache without a cap holds them all after a pass)
    are concatenated per key; each floor batch is one ``np.take(..., out=...)`` per key at
    the global step indices the loader's sampler draws, into preallocated arrays of the
    dtypes the loader returns. Floor copies and loader batches alternate, after one
    untimed pair (the floor's outputs are then mapped, like the loader's pooled ones).
    ``ratio`` is the median over pairs of loader / floor wall time (a pair shares the
    machine's state, so a descheduled moment does not decide it), ``ratio_means`` the ratio
    of the means, ``cpu_ratio`` the same median in process CPU time.
    """
    storage, sampler = loader.info["storage"], loader.sampler
    keys = [k for k in KEYS if k in storage.keys]
    ids = storage.episode_ids
    loaded = storage.cache.get_many(ids.tolist())
    concat = {k: np.concatenate([loaded[int(e)][k] for e in ids]) for k in keys}
    outs = {k: np.empty((BATCH * SEQ, *concat[k].shape[1:]), concat[k].dtype) for k in keys}
    draws = [sampler.sample(storage, BATCH)[0].numpy().reshape(-1) for _ in range(batches + 1)]
    it = iter(loader)
    wall: dict[str, list[float]] = {"floor": [], "fetch": []}
    cpu: dict[str, list[float]] = {"floor": [], "fetch": []}

    def timed(name: str, fn: Any) -> None:
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall[name].append(time.perf_counter() - t)
        cpu[name].append(time.process_time() - c)

    for steps in draws:
        timed("floor", lambda steps=steps: [np.take(concat[k], steps, axis=0, out=outs[k], mode="clip") for k in keys])
        timed("fetch", lambda: next(it))
    for d in (wall, cpu):  # the untimed pair
        for v in d.values():
            del v[0]
    f, b = stats(wall["floor"]), stats(wall["fetch"])
    ratios = np.asarray(wall["fetch"]) / np.asarray(wall["floor"])
    cpu_ratios = np.asarray(cpu["fetch"]) / np.maximum(np.asarray(cpu["floor"]), 1e-9)
    return {"floor": f, "interleaved": b, "ratio": float(np.median(ratios)),
            "ratio_means": b["mean_ms"] / f["mean_ms"], "cpu_ratio": float(np.median(cpu_ratios)),
            "cpu_floor_ms": float(1e3 * np.mean(cpu["floor"])), "cpu_fetch_ms": float(1e3 * np.mean(cpu["fetch"])),
            "keys": keys}


def run_config(cfg: dict[str, Any]) -> dict[str, Any]:
    import importlib

    import torch  # noqa: F401
    import torchrl  # noqa: F401

    from knonik_torchrl.loaders import make_loader

    torch.set_num_threads(1)
    kind = cfg["kind"]
    for module in LOADER_MODULES.get(kind, []):
        importlib.import_module(module)
    # multiprocessing's resource tracker, a helper process (~13 MiB RSS) that the first
    # semaphore of the process starts: every TorchRL storage makes one (``Storage``
    # holds an ``mp.Value``), and so do DataLoader workers. It is the same fixed helper
    # for every loader, so it belongs to the baseline, not to the data.
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    time.sleep(0.25)  # older than the 0.2 s the monitor waits before counting a child
    monitor = RSSMonitor()
    baseline = monitor.rss()
    kw: dict[str, Any] = {"batch_size": BATCH, "seq_len": SEQ, "seed": 0}
    if kind == "knonik":
        kw.update(cache=cfg["cache"], max_active_episodes=cfg["cap"], cache_dir=cfg["cache_dir"],
                  episodes=cfg.get("episodes"))
    elif kind == "robomimic-hdf5":
        kw.update(num_workers=cfg.get("num_workers", 2))
    elif kind == "memmap":
        kw.update(scratch_dir=cfg["scratch_dir"])
    out: dict[str, Any] = {}
    with monitor:
        t0 = time.perf_counter()
        loader = make_loader(kind, cfg["source"], **kw)
        out["setup_s"] = time.perf_counter() - t0
        it = iter(loader)
        t1 = time.perf_counter()
        first = next(it)
        now = time.perf_counter()
        out["batch_bytes"] = int(sum(v.numel() * v.element_size() for v in first.values(True, True)))
        del first
        out["ttfb_s"] = now - t0
        cold = [now - t1]
        for _ in range(cfg["cold_batches"] - 1):
            t = time.perf_counter()
            next(it)
            cold.append(time.perf_counter() - t)
        warm = []
        for _ in range(cfg["warm_batches"]):
            t = time.perf_counter()
            next(it)
            warm.append(time.perf_counter() - t)
        if kind == "memmap":
            out["disk_bytes"] = dir_bytes(cfg["scratch_dir"])
        elif kind == "compressed":
            out["disk_bytes"] = None
            out["ram_bytes"] = int(loader.info["storage"].bytes())
        if kind != "knonik" or cfg["cap"] is not None:
            loader.close()
    if kind == "knonik" and cfg["cap"] is None:
        # after the RSS window: the floor's concatenated copy of the data is not the loader's
        out["floor"] = copy_floor(loader, cfg["warm_batches"])
        loader.close()
    out.update(cold=stats(cold), warm=stats(warm), peak_rss=monitor.peak, baseline_rss=baseline,
               rss_above_baseline=monitor.peak - baseline)
    if kind == "knonik" and cfg["cache"] == "mmap":
        # A restarted run (same seed, so the same episode order) finds the decoded files
        # of the first: its first batch, and a warm pass with every decode already done.
        t0 = time.perf_counter()
        again = make_loader(kind, cfg["source"], **kw)
        it = iter(again)
        next(it)
        out["ttfb_restart_s"] = time.perf_counter() - t0
        restart = []
        for _ in range(cfg["warm_batches"]):
            t = time.perf_counter()
            next(it)
            restart.append(time.perf_counter() - t)
        out["warm_restart"] = stats(restart)
        again.close()
    return out


# --------------------------------------------------------------------------- driver
def machine() -> dict[str, Any]:
    from knonik_torchrl.machine import describe_machine

    return describe_machine()


def decoded_episode_bytes(path: str) -> float:
    from knonik_torchrl.format import Dataset

    ds = Dataset(path)
    per_step = 0
    for key in KEYS:
        spec = ds.schema[key]
        itemsize = 4 if np.dtype(spec.dtype).kind == "f" else np.dtype(spec.dtype).itemsize
        per_step += itemsize * int(np.prod(spec.shape))
    return float(per_step * ds.episode_lengths.mean())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hdf5", default="data/libero_object", help="directory of LIBERO HDF5 task files")
    parser.add_argument("--work", default="/tmp/knonik-bench", help="converted datasets, caches, scratch")
    parser.add_argument("--cold-batches", type=int, default=None, help="cold pass length (default: one epoch of windows)")
    parser.add_argument("--warm-batches", type=int, default=None, help="warm pass length (default 100; 40 with --quick)")
    parser.add_argument("--quick", action="store_true", help="cold 40 and warm 40 batches (unless given)")
    parser.add_argument("--only", nargs="*", help="run only these configuration names (and convert only the presets they read)")
    parser.add_argument("--encode-workers", type=int, default=2, help="processes converting episodes")
    parser.add_argument("--prepare-only", action="store_true", help="only convert the HDF5 files (incrementally)")
    parser.add_argument("--out", default=None, help="JSON output (default: benchmarks/results/bench_loader.json, bench_loader_quick.json with --quick, so a smoke run keeps the full run's file)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = str(_RESULTS / ("bench_loader_quick.json" if args.quick else "bench_loader.json"))
    if args.worker:
        print("RESULT " + json.dumps(run_config(json.loads(args.worker))), flush=True)
        return

    os.makedirs(args.work, exist_ok=True)
    datasets = {p: os.path.join(args.work, p) for p in ("lossless", "lossy")}
    scratch = tempfile.mkdtemp(prefix="bench-", dir=args.work)
    configs = loader_configs(args.hdf5, datasets, scratch, half=None)

    def selected(name: str) -> bool:
        return not args.only or any(o == name or name.startswith(HALF) and o.startswith(HALF) for o in args.only)

    unknown = [o for o in args.only or [] if not any(o == n or o.startswith(HALF) and n.startswith(HALF) for n, _ in configs)]
    if unknown:
        raise SystemExit(f"--only: no configuration named {unknown}; the names are {[n for n, _ in configs]}")
    needed = [p for p in ("lossless", "lossy")
              if args.prepare_only or any(selected(n) and c.get("source") == datasets[p] for n, c in configs)]
    for p in needed:  # the lossless dataset also gives the episode and step counts
        convert(args.hdf5, datasets[p], p, args.encode_workers)
    if args.prepare_only:
        shutil.rmtree(scratch, ignore_errors=True)
        return
    from knonik_torchrl.format import Dataset

    counted = datasets["lossless"] if "lossless" in needed else None
    n_eps = len(Dataset(counted)) if counted else len(list_demos(args.hdf5))
    steps = int(Dataset(counted).num_steps) if counted else None
    cold = args.cold_batches or (40 if args.quick or steps is None else max(1, steps // BATCH))
    warm = args.warm_batches if args.warm_batches is not None else (40 if args.quick else 100)
    configs = loader_configs(args.hdf5, datasets, scratch, half=n_eps // 2)
    configs = [c for c in configs if selected(c[0])]

    results: dict[str, Any] = {}
    for name, cfg in configs:
        cfg = dict(cfg, cold_batches=cold, warm_batches=warm)
        # Flush the files earlier configurations wrote (B's memmap, the mmap caches: about
        # 0.5 GB each), so that their writeback does not stall this one's timed passes.
        if hasattr(os, "sync"):
            os.sync()
        proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(cfg)],
                              capture_output=True, text=True)
        line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
        if line is None:
            print(f"{name}: FAILED\n{proc.stderr[-3000:]}", flush=True)
            results[name] = {"error": proc.stderr[-3000:]}
            continue
        res = json.loads(line[len("RESULT "):])
        if cfg["kind"] == "knonik":
            res["disk_bytes"] = Dataset(cfg["source"]).nbytes
        elif cfg["kind"] == "robomimic-hdf5":
            res["disk_bytes"] = dir_bytes(args.hdf5)
            res["disk_bytes_benchmark_keys"] = hdf5_key_bytes(args.hdf5)
        results[name] = dict(res, config={k: v for k, v in cfg.items() if k != "episodes"})
        restart = f", warm (restart) {res['warm_restart']['mean_ms']:.1f} ms" if "warm_restart" in res else ""
        floor = f", {res['floor']['ratio']:.2f}x the copy floor ({res['floor']['floor']['mean_ms']:.1f} ms)" if "floor" in res else ""
        print(f"{name}: warm {res['warm']['mean_ms']:.1f} ms{restart}, cold {res['cold']['total_s']:.1f} s, ttfb {res['ttfb_s']:.2f} s{floor}", flush=True)
    shutil.rmtree(scratch, ignore_errors=True)

    episode_bytes = decoded_episode_bytes(datasets["lossless"])
    print_table(results)
    verdict = acceptance(results, episode_bytes)
    for line in verdict["lines"]:
        print(line)
    doc = {"machine": machine(), "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
           "episodes": n_eps, "steps": steps, "batch_size": BATCH, "seq_len": SEQ, "keys": KEYS,
           "cold_batches": cold, "warm_batches": warm, "decoded_episode_bytes": episode_bytes,
           "results": results, "acceptance": verdict}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1)
    print(f"wrote {args.out}")
    failed = [name for name, r in results.items() if "error" in r]
    if failed:
        raise SystemExit(f"{len(failed)} configuration(s) failed: {failed} (stderr above and in {args.out})")


HALF = "K lossy ram cap=8 half"


def loader_configs(hdf5: str, datasets: dict[str, str], scratch: str, *, half: int | None) -> list[tuple[str, dict[str, Any]]]:
    """Every configuration, by name; ``half``: episodes of the half-dataset one (None: a placeholder)."""
    configs: list[tuple[str, dict[str, Any]]] = [
        ("A robomimic-hdf5", {"kind": "robomimic-hdf5", "source": hdf5}),
        ("B memmap+SliceSampler", {"kind": "memmap", "source": hdf5, "scratch_dir": os.path.join(scratch, "memmap")}),
        ("C CompressedListStorage", {"kind": "compressed", "source": hdf5}),
    ]
    for preset in ("lossless", "lossy"):
        for cache in ("ram", "mmap"):
            for cap in (None, 8):
                configs.append((f"K {preset} {cache} cap={cap}", {
                    "kind": "knonik", "source": datasets[preset], "cache": cache, "cap": cap,
                    "cache_dir": os.path.join(scratch, f"cache-{preset}-{cache}-{cap}")}))
    configs.append((HALF if half is None else f"{HALF} ({half} eps)", {
        "kind": "knonik", "source": datasets["lossy"], "cache": "ram", "cap": 8,
        "cache_dir": os.path.join(scratch, "cache-half"), "episodes": list(range(half or 0))}))
    return configs


def list_demos(src: str) -> list[tuple[str, str]]:
    """``(file, demo)`` of every demonstration in the HDF5 files of ``src``."""
    import h5py

    out = []
    for file in hdf5_files(src):
        with h5py.File(file, "r") as f:
            out += [(file, demo) for demo in f["data"]]
    return out


def _mb(x: Any) -> str:
    return "-" if x is None else f"{x / 2**20:.0f}"


def print_table(results: dict[str, Any]) -> None:
    head = (f"{'configuration':<34} {'warm mean':>9} {'p50':>6} {'p99':>6} {'win/s':>7} {'cold pass':>9} "
            f"{'cold mean':>9} {'TTFB':>6} {'restart':>7} {'rs.warm':>7} {'RSS+':>6} {'disk':>6} {'floor':>6} {'x floor':>7}")
    print(head)
    print(f"{'':<34} {'ms':>9} {'ms':>6} {'ms':>6} {'':>7} {'s':>9} {'ms':>9} {'s':>6} {'s':>7} {'ms':>7} {'MiB':>6} {'MiB':>6} {'ms':>6} {'':>7}")
    for name, r in results.items():
        if "error" in r:
            print(f"{name:<34} FAILED")
            continue
        w, c = r["warm"], r["cold"]
        restart = f"{r['ttfb_restart_s']:.2f}" if "ttfb_restart_s" in r else "-"
        rwarm = f"{r['warm_restart']['mean_ms']:.1f}" if "warm_restart" in r else "-"
        disk = r.get("disk_bytes")
        print(f"{name:<34} {w['mean_ms']:>9.1f} {w['p50_ms']:>6.1f} {w['p99_ms']:>6.1f} {w['windows_per_s']:>7.0f} "
              f"{c['total_s']:>9.1f} {c['mean_ms']:>9.1f} {r['ttfb_s']:>6.2f} {restart:>7} {rwarm:>7} "
              f"{_mb(r['rss_above_baseline']):>6} {_mb(disk):>6} {_floor(r)}")


def _floor(r: dict[str, Any]) -> str:
    f = r.get("floor")
    return f"{'-':>6} {'-':>7}" if f is None else f"{f['floor']['mean_ms']:>6.1f} {f['ratio']:>6.2f}x"


def acceptance(results: dict[str, Any], episode_bytes: float) -> dict[str, Any]:
    lines: list[str] = []
    checks: dict[str, Any] = {}

    def get(name: str) -> dict[str, Any] | None:
        r = results.get(name)
        return None if r is None or "error" in r else r

    a, b = get("A robomimic-hdf5"), get("B memmap+SliceSampler")
    best = min((r for n, r in results.items() if n.startswith("K lossless") and "half" not in n and "error" not in r),
               key=lambda r: r["warm"]["mean_ms"], default=None)
    ks = {n: r for n, r in results.items() if n.startswith("K lossless") and "error" not in r and "half" not in n}
    # "warm" is the same pass for every loader: the batches after a cold pass of one epoch
    # (which decoded every episode once). A restarted mmap run's pass (decoded files on
    # disk, every episode mapped anew) is shown beside it, not checked.
    def warm_ms(r: dict[str, Any]) -> float:
        return r["warm"]["mean_ms"]

    if a and ks:
        for n, r in ks.items():
            speed = a["warm"]["mean_ms"] / warm_ms(r)
            checks[f"warm >= 5x A: {n}"] = {"ratio": speed, "ok": speed >= 5}
            if "warm_restart" in r:
                checks[f"warm >= 5x A: {n}"]["restart_ratio"] = a["warm"]["mean_ms"] / r["warm_restart"]["mean_ms"]
            cold_ok = r["cold"]["total_s"] < a["cold"]["total_s"]
            checks[f"cold pass < A: {n}"] = {"knonik_s": r["cold"]["total_s"], "a_s": a["cold"]["total_s"], "ok": cold_ok}
    if b and ks:
        for n, r in ks.items():
            ratio = warm_ms(r) / b["warm"]["mean_ms"]
            checks[f"warm <= 1.25x B: {n}"] = {"ratio": ratio, "ok": ratio <= 1.25}
    for n, r in results.items():
        if "floor" in r:  # uncapped Knonik: the interleaved pass against the numpy copy floor
            checks[f"warm <= 1.35x copy floor: {n}"] = {
                "ratio": r["floor"]["ratio"], "ratio_means": r["floor"]["ratio_means"], "cpu_ratio": r["floor"]["cpu_ratio"],
                "floor_ms": r["floor"]["floor"]["mean_ms"], "ok": r["floor"]["ratio"] <= 1.35}
    for n, r in results.items():
        if n.startswith("K") and "error" not in r:
            checks[f"TTFB <= 1 s: {n}"] = {"ttfb_s": r["ttfb_s"], "restart_s": r.get("ttfb_restart_s"), "ok": r["ttfb_s"] <= 1.0}
    budget = 1.5 * 8 * episode_bytes
    full, half = get("K lossy ram cap=8"), next((r for n, r in results.items() if "half" in n and "error" not in r), None)
    for n, r in results.items():
        if n.startswith("K") and "cap=8" in n and "error" not in r:
            # Decomposed for the reader: one output batch (the pooled buffers every loop
            # holds) is part of the RSS the check counts.
            checks[f"RSS <= 1.5 x 8 decoded episodes + baseline: {n}"] = {
                "rss_above_baseline_mib": r["rss_above_baseline"] / 2**20, "budget_mib": budget / 2**20,
                "of_which_output_batch_mib": r.get("batch_bytes", 0) / 2**20,
                "ok": r["rss_above_baseline"] <= budget}
    if full and half:
        growth = full["rss_above_baseline"] / max(1, half["rss_above_baseline"])
        checks["RSS cap=8 does not grow with dataset size (full / half)"] = {"ratio": growth, "ok": growth <= 1.15}
    for name, c in checks.items():
        detail = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in c.items() if k != "ok")
        lines.append(f"[{'PASS' if c['ok'] else 'FAIL'}] {name}: {detail}")
    if best is not None:
        lines.append(f"best Knonik lossless warm fetch: {best['warm']['mean_ms']:.1f} ms")
    return {"checks": checks, "lines": lines}


if __name__ == "__main__":
    main()
