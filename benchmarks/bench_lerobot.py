# ruff: noqa: E501
"""LeRobot's own loader as a measured peer: LeRobot v3 + LeRobotDataset vs Knonik lossy/ultra.

One run, one machine, the LIBERO-Object episodes ``bench_loader.py`` uses (every demo of
every ``*.hdf5`` in ``--hdf5``, files sorted, demos in number order; ``--episodes N``
keeps the first N), both cameras (128x128), gripper + joint states and actions, batches
of 32 windows x 10 steps:

* A ``LeRobot v3``: the episodes written by LeRobot 0.4.4's own writer
  (``LeRobotDataset.create`` + ``add_frame`` + ``save_episode``: PNG frames encoded with
  its defaults, libsvtav1 yuv420p crf 30, g 2, preset 12, episodes appended per camera
  into one mp4), read by ``LeRobotDataset(delta_timestamps=...)`` (10-step windows for
  both cameras, the proprio and the action; LeRobot's default video backend, torchcodec)
  through ``torch.utils.data.DataLoader`` as ``lerobot-train`` builds it (4 workers,
  ``prefetch_factor=2``, shuffled, ``drop_last=False``; a new iterator each epoch, like
  its ``cycle``). LeRobot's pins (torch < 2.11) need their own virtual environment:
  that side runs in ``--lerobot-python`` (``make bench-lerobot`` creates
  ``benchmarks/.venv-lerobot``), the Knonik side in this interpreter.
* A' ``Knonik export-lerobot``: the same episodes through ``knonik_torchrl``'s
  ``export_lerobot`` (from a ``lossless-fast`` Knonik dataset: the raw frames bit for bit;
  LeRobot's settings), read the same
  way: does our exporter write what LeRobot writes? (It encodes with this venv's PyAV
  and FFmpeg, A with those of LeRobot's venv: PyAV 18 / FFmpeg 8 vs PyAV 15 / FFmpeg 7
  here, whose SVT-AV1 preset 12 differ: the same code made 279656 vs 252725 bytes at
  36.52 vs 36.53 dB for one LIBERO camera episode.)
* K ``lossy`` / ``ultra`` through ``KnonikStorage`` + ``KnonikWindowSampler``
  (``make_loader("knonik")``, the configuration ``bench_loader.py`` measures), cache
  ``ram`` and ``mmap``.

Reported per configuration: bytes on disk (the whole dataset directory), camera PSNR
and SSIM against the raw HDF5 frames (pooled over every frame of both cameras; SSIM as
scikit-image's default: 7x7 uniform window, K1 0.01, K2 0.03, mean over channels; the
LeRobot frames are those its loader decodes), time to first batch (dataset/loader
construction included; LeRobot's first run builds its Hugging Face arrow cache, a
restarted run finds it), a cold pass (the first ``--cold-batches``, default one epoch of
windows), a warm pass (``--warm-batches`` more), batch-fetch mean / p50 / p99, peak RSS
of the process tree above its baseline (sampled every 10 ms as in ``bench_loader.py``;
DataLoader workers' shared pages count once per worker, so for LeRobot the PSS of the
tree at the end of the warm pass above its baseline is reported beside it; the Knonik
configurations run in one process). Every loader configuration runs in a fresh subprocess.

Also checked on A (``round_trip``): LeRobot v3 -> ``import_lerobot`` -> ``export_lerobot``
(at LeRobot's crf 30 and at crf 20) -> ``import_lerobot``: low-dim arrays bit-exact, and
the re-exported frames' PSNR/SSIM against A's (issue 17's bar: >= 40 dB).

The data directory's episodes are whatever it holds now: ``--episodes 50`` keeps the first
50 in bench_loader's order.

Usage::

    make bench-lerobot                                   # creates the venv, full run
    python benchmarks/bench_lerobot.py --lerobot-python benchmarks/.venv-lerobot/bin/python
    python benchmarks/bench_lerobot.py --lerobot-python benchmarks/.venv-lerobot/bin/python --quick

Prints a table and writes ``benchmarks/results/bench_lerobot.json``.
"""

from __future__ import annotations

import argparse
import glob
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
FPS = 20  # LIBERO's control rate
BATCH, SEQ, WORKERS = 32, 10, 4  # lerobot-train's num_workers default
#: Knonik key -> LeRobot feature name (LeRobot's naming for LIBERO).
NAMES = {
    "obs/agentview_rgb": "observation.images.agentview",
    "obs/eye_in_hand_rgb": "observation.images.eye_in_hand",
    "obs/gripper_states": "observation.gripper_states",
    "obs/joint_states": "observation.joint_states",
    "actions": "action",
}
CAMERAS = ["observation.images.agentview", "observation.images.eye_in_hand"]
LEROBOT_REPO = "knonik-bench/libero_object"


# ------------------------------------------------------------------ image quality (numpy)
def _box7(z: np.ndarray) -> np.ndarray:
    """Means over every 7x7 window fully inside the (..., H, W, C) images."""
    c = np.pad(z.cumsum(-3).cumsum(-2), [(0, 0)] * (z.ndim - 3) + [(1, 0), (1, 0), (0, 0)])
    return (c[..., 7:, 7:, :] - c[..., :-7, 7:, :] - c[..., 7:, :-7, :] + c[..., :-7, :-7, :]) / 49.0


def quality(raw: np.ndarray, got: np.ndarray) -> dict[str, float]:
    """Summed squared error, SSIM sum and counts of uint8 (T, H, W, 3) frames (to pool)."""
    x, y = raw.astype(np.float64), got.astype(np.float64)
    ux, uy = _box7(x), _box7(y)
    norm = 49.0 / 48.0  # sample covariance, as scikit-image
    vx, vy = norm * (_box7(x * x) - ux * ux), norm * (_box7(y * y) - uy * uy)
    vxy = norm * (_box7(x * y) - ux * uy)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux**2 + uy**2 + c1) * (vx + vy + c2))
    return {"sse": float(((x - y) ** 2).sum()), "values": float(x.size),
            "ssim_sum": float(s.mean(axis=(1, 2, 3)).sum()), "frames": float(len(x))}


def pooled(parts: list[dict[str, float]]) -> dict[str, float]:
    sse, n = sum(p["sse"] for p in parts), sum(p["values"] for p in parts)
    mse = sse / n
    return {"psnr_db": float("inf") if mse == 0 else float(10 * np.log10(255**2 / mse)),
            "ssim": sum(p["ssim_sum"] for p in parts) / sum(p["frames"] for p in parts),
            "frames": int(sum(p["frames"] for p in parts))}


# --------------------------------------------------------------------- shared measuring
def _hardware() -> Any:
    """``knonik_torchrl/metrics/hardware.py`` by path: the same RSS code in both venvs."""
    spec = importlib.util.spec_from_file_location(
        "_knonik_hardware", os.path.join(ROOT, "knonik_torchrl", "metrics", "hardware.py"))
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    return module


class Monitor:
    """Peak RSS of this process tree (10 ms samples + the kernel's high-water mark), as bench_loader.RSSMonitor."""

    def __init__(self) -> None:
        self.hw = _hardware()
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def rss(self) -> int:
        return self.hw.process_tree_rss(min_child_age_s=0.2)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self.rss())
            time.sleep(0.01)

    def __enter__(self) -> Monitor:
        self._exact = self.hw.reset_peak_rss()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.rss(), (self.hw.peak_rss() or 0) if self._exact else 0)


def tree_pss(pid: int | None = None) -> int:
    """Proportional set size of this process and its children (``/proc/*/smaps_rollup``)."""
    hw = _hardware()
    pid = pid or os.getpid()
    total = 0
    for p in [pid, *(hw._child_pids(pid) or [])]:
        try:
            with open(f"/proc/{p}/smaps_rollup") as f:
                total += sum(int(ln.split()[1]) * 1024 for ln in f if ln.startswith("Pss:"))
        except OSError:
            continue
    return total


def timing(times: list[float]) -> dict[str, float]:
    a = np.asarray(times) * 1e3
    return {"mean_ms": float(a.mean()), "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)), "windows_per_s": float(BATCH / (a.mean() / 1e3)),
            "total_s": float(a.sum() / 1e3), "batches": int(a.size)}


def dir_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs)


# ------------------------------------------------------------ LeRobot side (its own venv)
def lerobot_write(npz_dir: str, root: str) -> dict[str, Any]:
    """Write the npz episodes as a LeRobot v3 dataset with LeRobot's own writer and defaults."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    files = sorted(glob.glob(os.path.join(npz_dir, "episode_*.npz")))
    first = np.load(files[0])
    features = {}
    for name in NAMES.values():
        a = first[name]
        if name in CAMERAS:
            features[name] = {"dtype": "video", "shape": tuple(a.shape[1:]), "names": ["height", "width", "channels"]}
        else:
            features[name] = {"dtype": str(a.dtype), "shape": (a.shape[1],), "names": None}
    shutil.rmtree(root, ignore_errors=True)
    t0 = time.perf_counter()
    ds = LeRobotDataset.create(LEROBOT_REPO, fps=FPS, features=features, root=root, robot_type="panda", use_videos=True)
    for file in files:
        ep = np.load(file)
        task = str(ep["task"])
        for k in range(len(ep["action"])):
            ds.add_frame({**{n: ep[n][k] for n in NAMES.values()}, "task": task})
        ds.save_episode()
    ds.finalize()
    return {"write_s": time.perf_counter() - t0, "episodes": len(files)}


def lerobot_quality(root: str, npz_dir: str, backend: str | None) -> dict[str, Any]:
    """PSNR/SSIM of the frames LeRobot's loader decodes (its decode_video_frames) vs the raw ones."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.datasets.video_utils import decode_video_frames, get_safe_default_codec

    backend = backend or get_safe_default_codec()
    meta = LeRobotDatasetMetadata(LEROBOT_REPO, root=root)
    files = sorted(glob.glob(os.path.join(npz_dir, "episode_*.npz")))
    parts: dict[str, list[dict[str, float]]] = {c: [] for c in CAMERAS}
    for e, file in enumerate(files):
        raw = np.load(file)
        row = meta.episodes[e]
        n = len(raw["action"])
        ts = (np.arange(n) / meta.fps).astype(np.float32)
        for cam in CAMERAS:
            start = row[f"videos/{cam}/from_timestamp"]
            path = os.path.join(root, str(meta.get_video_file_path(e, cam)))
            frames = decode_video_frames(path, [start + float(t) for t in ts], 1e-4, backend)
            got = (frames.numpy() * 255).round().astype(np.uint8).transpose(0, 2, 3, 1)
            parts[cam].append(quality(raw[cam], got))
    return {"backend": backend, "cameras": {c: pooled(p) for c, p in parts.items()},
            "all": pooled([x for p in parts.values() for x in p])}


def lerobot_loader(cfg: dict[str, Any]) -> dict[str, Any]:
    """One LeRobotDataset + DataLoader run (cfg: root, cold_batches, warm_batches, backend)."""
    import torch

    torch.set_num_threads(1)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.video_utils import get_safe_default_codec

    backend = cfg.get("backend") or get_safe_default_codec()
    if backend == "torchcodec":
        import torchcodec.decoders  # noqa: F401  (imported before the baseline, as its modules)
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    time.sleep(0.25)
    monitor = Monitor()
    baseline = monitor.rss()
    pss_baseline = tree_pss()
    window = [k / FPS for k in range(SEQ)]
    delta = {name: window for name in NAMES.values()}
    out: dict[str, Any] = {"backend": backend, "num_workers": WORKERS}

    def batches(loader: Any):
        while True:  # lerobot-train's cycle(): a new iterator (new workers) every epoch
            yield from loader

    with monitor:
        t0 = time.perf_counter()
        ds = LeRobotDataset(LEROBOT_REPO, root=cfg["root"], delta_timestamps=delta, video_backend=backend)
        loader = torch.utils.data.DataLoader(
            ds, batch_size=BATCH, shuffle=True, num_workers=WORKERS, pin_memory=False, drop_last=False,
            prefetch_factor=2, generator=torch.Generator().manual_seed(0))
        out["setup_s"] = time.perf_counter() - t0
        it = batches(loader)
        t1 = time.perf_counter()
        first = next(it)
        now = time.perf_counter()
        out["ttfb_s"] = now - t0
        out["batch_bytes"] = int(sum(v.numel() * v.element_size() for v in first.values() if isinstance(v, torch.Tensor)))
        out["batch_shapes"] = {k: list(v.shape) for k, v in first.items() if isinstance(v, torch.Tensor) and v.ndim > 2}
        del first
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
        out["pss_end"] = tree_pss()
        it.close()
    # Batches that opened an epoch (its new worker processes started) within the warm pass.
    per_epoch = len(loader)
    starts = [i for i in range(len(warm)) if (cfg["cold_batches"] + i) % per_epoch == 0]
    steady = [t for i, t in enumerate(warm) if i not in starts]
    out.update(cold=timing(cold), warm=timing(warm), peak_rss=monitor.peak, baseline_rss=baseline,
               rss_above_baseline=monitor.peak - baseline, pss_baseline=pss_baseline,
               pss_above_baseline=out["pss_end"] - pss_baseline, frames=len(ds), episodes=ds.num_episodes,
               batches_per_epoch=per_epoch, warm_epoch_starts=len(starts),
               warm_without_epoch_starts=timing(steady) if steady else None)
    return out


# --------------------------------------------------------------------------- Knonik side
def episodes(hdf5: str, limit: int | None) -> list[tuple[str, str]]:
    """bench_loader.py's episodes: every demo of every file (sorted), demos in number order."""
    import h5py
    from bench_loader import hdf5_files

    jobs = []
    for file in hdf5_files(hdf5):
        with h5py.File(file, "r") as f:
            demos = sorted(f["data"].keys(), key=lambda d: int(d.split("_")[-1]))
        jobs += [(file, demo) for demo in demos]
    return jobs[:limit] if limit else jobs


def _holds(path: str, jobs: list[tuple[str, str]], preset: str) -> bool:
    """Whether ``path`` is a ``preset`` Knonik dataset of exactly ``jobs``' episodes."""
    from knonik_torchrl.format import Dataset, is_dataset

    if not is_dataset(path) or Dataset(path).preset != preset:
        return False
    ds = Dataset(path)
    want = [[os.path.basename(f), int(d.split("_")[-1])] for f, d in jobs]
    have = [[ds.episode(i).metadata.get("source_file"), ds.episode(i).metadata.get("demo_id")] for i in range(len(ds))]
    return have == want and set(NAMES) <= set(ds.schema)


def build_knonik(jobs: list[tuple[str, str]], dst: str, preset: str, workers: int, reuse: str | None = None) -> str:
    """The benchmark's keys of ``jobs`` as a Knonik dataset (bench_loader's encoder).

    Reuses ``dst`` when complete, or ``reuse`` (e.g. bench_loader's own conversion) when it
    holds exactly these episodes with this preset.
    """
    from concurrent.futures import ProcessPoolExecutor

    from bench_loader import _encode

    from knonik_torchrl.format import DatasetWriter, is_dataset

    for candidate in (dst, reuse):
        if candidate and _holds(candidate, jobs, preset):
            return candidate
    if is_dataset(dst):
        shutil.rmtree(dst)
    t0 = time.time()
    with ProcessPoolExecutor(workers) as pool, DatasetWriter(dst, preset=preset) as writer:
        for (file, demo), (encoded, (language, _)) in zip(jobs, pool.map(_encode, [(f, d, preset) for f, d in jobs]), strict=True):
            writer.add_encoded(encoded, metadata={
                "task": os.path.basename(file).removesuffix("_demo.hdf5"), "suite": "libero_object",
                "language_instruction": language, "demo_id": int(demo.split("_")[-1]),
                "source_file": os.path.basename(file), "fps": FPS})
    print(f"converted {len(jobs)} episodes to {preset} in {time.time() - t0:.0f} s -> {dst}", flush=True)
    return dst


def write_npz(jobs: list[tuple[str, str]], npz_dir: str) -> None:
    """Raw episodes (LeRobot names, HDF5 dtypes) for LeRobot's writer and the quality checks."""
    import h5py

    os.makedirs(npz_dir, exist_ok=True)
    for e, (file, demo) in enumerate(jobs):
        path = os.path.join(npz_dir, f"episode_{e:06d}.npz")
        if os.path.exists(path):
            continue
        with h5py.File(file, "r") as f:
            arrays = {name: f[f"data/{demo}/{key}"][()] for key, name in NAMES.items()}
            task = str(f["data"].attrs.get("language_instruction", ""))
        np.savez(path + ".tmp.npz", task=np.array(task), **arrays)
        os.replace(path + ".tmp.npz", path)


def round_trip(source: str, npz_dir: str, work: str, crfs: tuple[int | str, ...] = ("auto", 30)) -> dict[str, Any]:
    """Issue 17's bar on real data: LeRobot v3 -> Knonik -> LeRobot v3.

    A (LeRobot's own dataset) is imported (``lossless-fast``: the decoded frames bit for
    bit), exported with LeRobot's settings at each ``crf`` (``"auto"``, the exporter's
    default: 20 for frames imported from LeRobot; 30, LeRobot's recorder default, for
    reference: a second lossy encode at 30 loses more) and imported again: the low-dim arrays must equal
    the raw ones bit for bit both times; the re-exported frames are compared with A's
    (the frames LeRobot's loader serves from A, which the import keeps exactly).
    """
    from knonik_torchrl.envs.lerobot import export_lerobot, import_lerobot
    from knonik_torchrl.format import Dataset

    first = os.path.join(work, "rt-imported")
    shutil.rmtree(first, ignore_errors=True)
    t0 = time.perf_counter()
    import_lerobot(source, first, preset="lossless-fast", progress=False)
    out: dict[str, Any] = {"import_s": time.perf_counter() - t0}
    a = Dataset(first)
    low = [n for n in NAMES.values() if n not in CAMERAS]
    for crf in crfs:
        exported, again = os.path.join(work, f"rt-exported-crf{crf}"), os.path.join(work, f"rt-reimported-crf{crf}")
        for path in (exported, again):
            shutil.rmtree(path, ignore_errors=True)
        t1 = time.perf_counter()
        export_lerobot(first, exported, crf=crf, progress=False)
        export_s = time.perf_counter() - t1
        import_lerobot(exported, again, preset="lossless-fast", progress=False)
        b = Dataset(again)
        exact, parts = True, []
        for e in range(len(a)):
            raw, x, y = np.load(os.path.join(npz_dir, f"episode_{e:06d}.npz")), a.read_episode(e), b.read_episode(e)
            for name in low:
                key = name.replace(".", "/")
                exact &= bool(x[key].dtype == raw[name].dtype and np.array_equal(x[key], raw[name]) and np.array_equal(y[key], x[key]))
            parts.extend(quality(x[c.replace(".", "/")], y[c.replace(".", "/")]) for c in CAMERAS)
        out[f"crf{crf}"] = {"low_dim_bit_exact": exact, "frames_vs_source": pooled(parts), "export_s": export_s,
                            "exported_bytes": dir_bytes(exported), "episodes": len(a)}
        shutil.rmtree(again, ignore_errors=True)
    return out


def knonik_quality(path: str, npz_dir: str) -> dict[str, Any]:
    from knonik_torchrl.format import Dataset

    ds = Dataset(path)
    parts: dict[str, list[dict[str, float]]] = {c: [] for c in CAMERAS}
    for e in range(len(ds)):
        raw = np.load(os.path.join(npz_dir, f"episode_{e:06d}.npz"))
        got = ds.read_episode(e, keys=list(NAMES)[:2])
        for key in list(NAMES)[:2]:
            parts[NAMES[key]].append(quality(raw[NAMES[key]], got[key]))
    return {"cameras": {c: pooled(p) for c, p in parts.items()}, "all": pooled([x for p in parts.values() for x in p])}


# --------------------------------------------------------------------------------- driver
def run_sub(cmd: list[str], env: dict[str, str] | None = None) -> dict[str, Any]:
    if hasattr(os, "sync"):
        os.sync()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if line is None or proc.returncode != 0:
        return {"error": (proc.stderr or proc.stdout)[-3000:]}
    return json.loads(line[len("RESULT "):])


def lerobot_env(hf_home: str) -> dict[str, str]:
    env = dict(os.environ, HF_HOME=hf_home, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1",
               TOKENIZERS_PARALLELISM="false", WANDB_MODE="disabled")
    env.pop("PYTHONPATH", None)
    return env


def lerobot_call(py: str, mode: str, payload: dict[str, Any], hf_home: str) -> dict[str, Any]:
    return run_sub([py, __file__, "--lerobot-side", mode, json.dumps(payload)], lerobot_env(hf_home))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hdf5", default="data/libero_object", help="directory of LIBERO HDF5 task files")
    parser.add_argument("--lerobot-python", default=os.path.join(HERE, ".venv-lerobot", "bin", "python"),
                        help="python of the LeRobot 0.4.4 venv (make bench-lerobot creates it)")
    parser.add_argument("--work", default="/tmp/knonik-bench-lerobot", help="datasets, caches, scratch")
    parser.add_argument("--episodes", type=int, default=None, help="first N episodes only (default: all, as bench_loader)")
    parser.add_argument("--cold-batches", type=int, default=None, help="cold pass length (default: one epoch of windows)")
    parser.add_argument("--warm-batches", type=int, default=100, help="warm pass length")
    parser.add_argument("--quick", action="store_true", help="3 episodes, 5 cold + 5 warm batches")
    parser.add_argument("--encode-workers", type=int, default=2, help="processes converting episodes")
    parser.add_argument("--no-export", action="store_true", help="skip A' (Knonik export-lerobot read by LeRobot)")
    parser.add_argument("--no-round-trip", action="store_true", help="skip the LeRobot -> Knonik -> LeRobot check on A")
    parser.add_argument("--reuse", default="/tmp/knonik-bench",
                        help="bench_loader.py's --work: its datasets of a preset are used when they hold exactly these episodes")
    parser.add_argument("--out", default=None, help="JSON written (default benchmarks/results/bench_lerobot.json; "
                        "--quick: WORK/bench_lerobot_quick.json, so a smoke run never replaces the committed result)")
    parser.add_argument("--lerobot-side", nargs=2, metavar=("MODE", "JSON"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.lerobot_side:  # in the LeRobot venv
        mode, payload = args.lerobot_side[0], json.loads(args.lerobot_side[1])
        fn = {"write": lambda p: lerobot_write(p["npz"], p["root"]),
              "quality": lambda p: lerobot_quality(p["root"], p["npz"], p.get("backend")),
              "loader": lerobot_loader}[mode]
        print("RESULT " + json.dumps(fn(payload)), flush=True)
        return
    if not os.path.exists(args.lerobot_python):
        raise SystemExit(f"{args.lerobot_python}: no LeRobot venv; run `make bench-lerobot` (it creates benchmarks/.venv-lerobot)")

    if args.out is None:
        args.out = os.path.join(args.work, "bench_lerobot_quick.json") if args.quick else "benchmarks/results/bench_lerobot.json"
    limit = args.episodes or (3 if args.quick else None)
    jobs = episodes(args.hdf5, limit)
    tag = f"{len(jobs)}ep"
    work = args.work
    os.makedirs(work, exist_ok=True)
    npz = os.path.join(work, f"raw-{tag}")
    write_npz(jobs, npz)
    knonik = {p: build_knonik(jobs, os.path.join(work, f"{p}-{tag}"), p, args.encode_workers,
                              reuse=os.path.join(args.reuse, p) if args.reuse else None)
              for p in ("lossy", "ultra", *(() if args.no_export else ("lossless-fast",)))}
    steps = sum(len(np.load(os.path.join(npz, f"episode_{e:06d}.npz"))["action"]) for e in range(len(jobs)))
    cold = args.cold_batches or (5 if args.quick else max(1, steps // BATCH))
    warm = 5 if args.quick else args.warm_batches
    py = args.lerobot_python
    hf = os.path.join(work, "hf-write")

    roots = {"A LeRobot v3 (LeRobot writer)": os.path.join(work, f"lerobot-{tag}")}
    built: dict[str, Any] = {}
    info = os.path.join(roots["A LeRobot v3 (LeRobot writer)"], "meta", "info.json")
    if os.path.exists(info) and json.load(open(info))["total_episodes"] == len(jobs):
        built["A LeRobot v3 (LeRobot writer)"] = {"reused": True}
    else:
        res = lerobot_call(py, "write", {"npz": npz, "root": roots["A LeRobot v3 (LeRobot writer)"]}, hf)
        built["A LeRobot v3 (LeRobot writer)"] = res
        print(f"LeRobot writer: {res}", flush=True)
        if "error" in res:
            raise SystemExit(f"LeRobot's writer failed:\n{res['error']}")
    if not args.no_export:
        from knonik_torchrl.envs.lerobot import export_lerobot

        dst = os.path.join(work, f"knonik-export-{tag}")
        t0 = time.perf_counter()
        export_lerobot(knonik["lossless-fast"], dst, rename=NAMES, overwrite=True, progress=False)
        roots["A' Knonik export-lerobot"] = dst
        built["A' Knonik export-lerobot"] = {"write_s": time.perf_counter() - t0}

    results: dict[str, Any] = {}
    for name, root in roots.items():
        r: dict[str, Any] = {"disk_bytes": dir_bytes(root), "build": built[name]}
        r["quality"] = lerobot_call(py, "quality", {"root": root, "npz": npz}, os.path.join(work, "hf-quality"))
        hf_cold = os.path.join(work, f"hf-{len(results)}")
        shutil.rmtree(hf_cold, ignore_errors=True)  # a cold start builds the arrow cache
        cfg = {"root": root, "cold_batches": cold, "warm_batches": warm}
        r.update(lerobot_call(py, "loader", cfg, hf_cold))
        if "error" not in r:
            again = lerobot_call(py, "loader", dict(cfg, cold_batches=1, warm_batches=warm), hf_cold)
            r["ttfb_restart_s"] = again.get("ttfb_s")
            r["warm_restart"] = again.get("warm")
        results[name] = r
        print(f"{name}: {summary(r)}", flush=True)

    trip = None
    if not args.no_round_trip:
        trip = round_trip(roots["A LeRobot v3 (LeRobot writer)"], npz, work)
        print(f"LeRobot v3 -> Knonik -> LeRobot v3: {trip}", flush=True)

    scratch = os.path.join(work, "caches")
    shutil.rmtree(scratch, ignore_errors=True)
    for preset in ("lossy", "ultra"):
        q = knonik_quality(knonik[preset], npz)
        for cache in ("ram", "mmap"):
            name = f"K {preset} {cache}"
            cfg = {"kind": "knonik", "source": knonik[preset], "cache": cache, "cap": None,
                   "cache_dir": os.path.join(scratch, f"{preset}-{cache}"), "cold_batches": cold, "warm_batches": warm}
            r = run_sub([sys.executable, os.path.join(HERE, "bench_loader.py"), "--worker", json.dumps(cfg)])
            from knonik_torchrl.format import Dataset

            r.update(disk_bytes=dir_bytes(knonik[preset]), dataset_nbytes=int(Dataset(knonik[preset]).nbytes), quality=q)
            results[name] = r
            print(f"{name}: {summary(r)}", flush=True)
    shutil.rmtree(scratch, ignore_errors=True)

    print_table(results)
    verdict = acceptance(results, trip)
    for line in verdict["lines"]:
        print(line)
    from bench_loader import machine

    doc = {"machine": machine(), "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
           "lerobot": lerobot_versions(py), "knonik_av": knonik_av(), "episodes": len(jobs), "episode_ids": [[os.path.basename(f), d] for f, d in jobs],
           "steps": steps, "fps": FPS, "batch_size": BATCH, "seq_len": SEQ, "lerobot_num_workers": WORKERS,
           "cold_batches": cold, "warm_batches": warm, "quick": bool(args.quick), "results": results, "round_trip": trip, "acceptance": verdict}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1)
    print(f"wrote {args.out}")


def knonik_av() -> dict[str, Any]:
    """This venv's PyAV and FFmpeg (A' is encoded here; A by LeRobot's venv's PyAV)."""
    import av

    return {"av": av.__version__, "libavcodec": ".".join(map(str, av.library_versions["libavcodec"]))}


def lerobot_versions(py: str) -> dict[str, str]:
    code = ("import json, av, importlib.metadata as m; d = {p: m.version(p) for p in "
            "['lerobot', 'torch', 'torchvision', 'torchcodec', 'datasets', 'av', 'pyarrow']}; "
            "d['libavcodec'] = '.'.join(map(str, av.library_versions['libavcodec'])); print(json.dumps(d))")
    proc = subprocess.run([py, "-c", code], capture_output=True, text=True)
    return json.loads(proc.stdout) if proc.returncode == 0 else {"error": proc.stderr[-500:]}


def summary(r: dict[str, Any]) -> str:
    if "error" in r:
        return "FAILED\n" + r["error"]
    q = r.get("quality", {}).get("all", {})
    return (f"{r['disk_bytes'] / 2**20:.1f} MiB, PSNR {q.get('psnr_db', float('nan')):.2f} dB, SSIM {q.get('ssim', float('nan')):.4f}, "
            f"warm {r['warm']['mean_ms']:.1f} ms, cold {r['cold']['total_s']:.1f} s, ttfb {r['ttfb_s']:.2f} s, "
            f"RSS+ {r['rss_above_baseline'] / 2**20:.0f} MiB")


def print_table(results: dict[str, Any]) -> None:
    print(f"{'configuration':<32} {'disk':>7} {'PSNR':>6} {'SSIM':>6} {'warm':>7} {'p99':>7} {'cold':>7} {'TTFB':>6} {'restart':>7} {'RSS+':>6} {'PSS+':>6}")
    print(f"{'':<32} {'MiB':>7} {'dB':>6} {'':>6} {'ms':>7} {'ms':>7} {'s':>7} {'s':>6} {'s':>7} {'MiB':>6} {'MiB':>6}")
    for name, r in results.items():
        if "error" in r:
            print(f"{name:<32} FAILED")
            continue
        q = r["quality"]["all"]
        restart = r.get("ttfb_restart_s")
        pss = r.get("pss_above_baseline")
        print(f"{name:<32} {r['disk_bytes'] / 2**20:>7.1f} {q['psnr_db']:>6.2f} {q['ssim']:>6.4f} {r['warm']['mean_ms']:>7.1f} "
              f"{r['warm']['p99_ms']:>7.1f} {r['cold']['total_s']:>7.1f} {r['ttfb_s']:>6.2f} "
              f"{'-' if restart is None else f'{restart:.2f}':>7} {r['rss_above_baseline'] / 2**20:>6.0f} "
              f"{'-' if pss is None else f'{pss / 2**20:.0f}':>6}")


def acceptance(results: dict[str, Any], trip: dict[str, Any] | None) -> dict[str, Any]:
    """Issue 17's bars: the round trip, and at LeRobot's PSNR or better Knonik is smaller and faster."""
    lines: list[str] = []
    checks: dict[str, Any] = {}
    for crf, rt in (trip or {}).items():
        if not crf.startswith("crf"):
            continue
        how = "default export" if crf == "crfauto" else f"export --crf {crf[3:]}"
        checks[f"LeRobot -> Knonik -> LeRobot ({how}): low-dim bit-exact"] = {"ok": rt["low_dim_bit_exact"]}
        psnr = rt["frames_vs_source"]["psnr_db"]
        if crf == "crfauto":  # the bar holds for what `knonik export-lerobot` does by default
            checks[f"LeRobot -> Knonik -> LeRobot ({how}): frames >= 40 dB vs the source's"] = {
                "psnr_db": psnr, "ok": psnr >= 40}
        else:
            lines.append(f"[INFO] round trip with {how}: frames {psnr:.2f} dB vs the source's")
    a = results.get("A LeRobot v3 (LeRobot writer)")
    if not a or "error" in a:
        lines.append("[SKIP] no LeRobot loader result to compare with")
        a = None
    a_psnr = a["quality"]["all"]["psnr_db"] if a else 0.0
    at_par: list[str] = []
    for name, r in results.items():
        if a is None or not name.startswith("K") or "error" in r:
            continue
        psnr = r["quality"]["all"]["psnr_db"]
        speed = a["warm"]["mean_ms"] / r["warm"]["mean_ms"]
        if psnr < a_psnr:  # the bar compares configurations at LeRobot's PSNR or better
            lines.append(f"[INFO] {name}: {psnr:.2f} dB, below LeRobot's {a_psnr:.2f} dB "
                         f"({a['disk_bytes'] / r['disk_bytes']:.2f}x smaller, warm fetch {speed:.1f}x)")
            continue
        at_par.append(name)
        checks[f"{name}: smaller than LeRobot at >= its PSNR"] = {
            "knonik_db": psnr, "lerobot_db": a_psnr, "ratio": a["disk_bytes"] / r["disk_bytes"],
            "ok": r["disk_bytes"] < a["disk_bytes"]}
        checks[f"{name}: warm fetch faster than LeRobot"] = {"speedup": speed, "ok": speed > 1}
    if a is not None:
        checks["a Knonik configuration at LeRobot's PSNR or better"] = {"configurations": at_par, "ok": bool(at_par)}
    exp = results.get("A' Knonik export-lerobot")
    if a is not None and exp and "error" not in exp:
        checks["A' export-lerobot: size within 10% of LeRobot's writer"] = {
            "ratio": exp["disk_bytes"] / a["disk_bytes"], "ok": abs(exp["disk_bytes"] / a["disk_bytes"] - 1) <= 0.10}
        checks["A' export-lerobot: PSNR within 0.2 dB of LeRobot's writer"] = {
            "diff_db": exp["quality"]["all"]["psnr_db"] - a_psnr, "ok": abs(exp["quality"]["all"]["psnr_db"] - a_psnr) <= 0.2}
    for name, c in checks.items():
        detail = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in c.items() if k != "ok")
        lines.append(f"[{'PASS' if c['ok'] else 'FAIL'}] {name}: {detail}")
    return {"checks": checks, "lines": lines}


if __name__ == "__main__":
    main()
