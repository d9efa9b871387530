# ruff: noqa: E501
"""Codec benchmark on real LIBERO episodes: ratio, speed and quality per preset and codec.

For each preset (``lossless``, ``lossy``, ``ultra``) the episodes are encoded with
:func:`knonik_torchrl.format.encode_episode`, written with ``DatasetWriter`` and read
back with ``Dataset.read_episode``; ratio = raw bytes of every array / bytes of the
episode files on disk.

A preset with a ``psnr_target`` (``lossy``) is benched with the rate plan that
``knonik convert PLAN_DATA DST --preset lossy`` (its default ``--codec-plan auto``) records
for a new DST, built exactly as convert builds it: ``plan_episodes`` (3) sample episodes at
``sample_indices`` over convert's job order (``PLAN_DATA``'s HDF5 files sorted, each
file's demos by index), searched with :func:`knonik_torchrl.envs.codec_plan.plan_rates`
(the function convert's plan runs; tests/test_codec_plan.py checks that both give one
plan). ``--plan-data`` defaults to ``--data``: for ``data/libero_object`` (3 files x 20
demos) the sample is ``demo_10`` of each file, none of the ``--episodes 10`` benched here
(``demo_0``-``demo_3``, round-robin over the files), so the lossy row is measured on
episodes the plan never saw. ``--no-plan`` benches every preset without a plan (every
camera at the preset's crf, what ``DatasetWriter`` and online writers give). Other presets
(``lossless``) keep the per-episode search. For each candidate codec the camera streams are coded alone
(ratio, encode/decode frames per second, PSNR/SSIM or bit-exactness), and each
low-dimensional key is coded with every exactly invertible array chain.

Speeds are per core: every codec runs one thread, and frames/s is measured against
the CPU time of the calling thread (``time.thread_time``), so other processes on a
shared machine do not distort it; wall-clock rates are recorded too. (libx265 and
SVT-AV1 encode in their own worker thread even when limited to one, so their *encode*
CPU rates overstate; use the wall-clock rates in the JSON for those.)

At equal quality (``--psnr-target``, default 39 dB), each lossy encoder family of
:data:`PSNR_FAMILIES` (x264 / x265 4:4:4 ``tune=psnr``, SVT-AV1) is bisected over its CRF
per camera until the mean PSNR brackets the target, and its bytes are interpolated (log
bytes linear in PSNR) at exactly the target: the ratio each family reaches at that PSNR,
with its decode and encode rates. The lossless table adds bench-only codecs that no
preset uses (YCoCg-R + x265 lossless, VP9 lossless), for comparison.

Usage::

    python benchmarks/bench_codecs.py --data data/libero_object --episodes 10
    python benchmarks/bench_codecs.py --data data/libero_object --episodes 10 --presets lossy --no-candidates
    python benchmarks/bench_codecs.py --data data/libero_object --quick   # 3 episodes
    python benchmarks/bench_codecs.py --data data/libero_object --episodes 5 --presets lossless,lossy \
        --candidate-episodes 3 --equal-psnr   # + the equal-PSNR comparison

Reads LIBERO HDF5 files (``*_demo.hdf5`` with ``data/demo_i/...``); prints tables and
writes JSON (with a machine description) to ``benchmarks/results/bench_codecs.json``.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from knonik_torchrl.envs import hdf5
from knonik_torchrl.envs.codec_plan import plan_rates, sample_indices
from knonik_torchrl.format import (
    ArraySpec,
    Dataset,
    DatasetWriter,
    decode_chain,
    encode_chain,
    encode_episode,
    get_preset,
    stream_kind,
)
from knonik_torchrl.format.codecs import FFV1, SVTAV1, X264, X264RGB, X265, YCOCGX264, Bytes, Zstd
from knonik_torchrl.format.codecs.video import _av, _set_plane
from knonik_torchrl.format.presets import ARRAY_CANDIDATES, CodecPlan


# -- bench-only lossless codecs (no preset uses them; not registered, never written) ------
@dataclass(frozen=True)
class BenchYCoCgX265(YCOCGX264):
    """YCoCg-R planes (10-bit 4:4:4) coded by x265 in lossless mode."""

    name: ClassVar[str] = "bench_ycocg_x265"
    encoder: ClassVar[str] = "libx265"
    decoder: ClassVar[str] = "hevc"
    preset: str = "slow"

    def options(self) -> dict[str, str]:
        return {"preset": self.preset,
                "x265-params": "log-level=error:pools=1:frame-threads=1:lossless=1"}


@dataclass(frozen=True)
class BenchVP9Lossless(X264RGB):
    """libvpx-vp9 lossless on G, B, R planes."""

    name: ClassVar[str] = "bench_vp9_lossless"
    encoder: ClassVar[str] = "libvpx-vp9"
    decoder: ClassVar[str] = "vp9"
    cpu_used: int = 1

    def pix_fmt(self, spec: ArraySpec) -> str:
        return "gbrp"

    def options(self) -> dict[str, str]:
        return {"lossless": "1", "cpu-used": str(self.cpu_used), "deadline": "good", "row-mt": "0"}

    def to_frames(self, array: np.ndarray, pix_fmt: str) -> list[Any]:
        av = _av()
        frames = []
        for image in array:
            frame = av.VideoFrame(image.shape[1], image.shape[0], "gbrp")
            for plane, rgb in ((0, 1), (1, 2), (2, 0)):
                _set_plane(frame, plane, np.ascontiguousarray(image[..., rgb]))
            frames.append(frame)
        return frames


CAMERA_CANDIDATES = [
    ("zstd-19", (Bytes(), Zstd(19))),
    ("ycocg-r+x264 qp0 [lossless]", (YCOCGX264(preset="veryslow"),)),
    ("x264rgb qp0 veryslow", (X264RGB(preset="veryslow"),)),
    ("ffv1 bgr0", (FFV1(),)),
    ("ycocg-r+x265 lossless slow [bench only]", (BenchYCoCgX265(preset="slow"),)),
    ("vp9 lossless gbrp cpu-used 1 [bench only]", (BenchVP9Lossless(),)),
    ("x264 444 crf18", (X264(crf=18, pix_fmt_name="yuv444p", preset="veryslow"),)),
    ("x264 444 crf20", (X264(crf=20, pix_fmt_name="yuv444p", preset="veryslow"),)),
    ("x264 420 crf18", (X264(crf=18, pix_fmt_name="yuv420p", preset="veryslow"),)),
    ("x264 420 crf26", (X264(crf=26, pix_fmt_name="yuv420p", preset="veryslow"),)),
    ("x264 444 crf23 psnr [lossy before]", (X264(crf=23, pix_fmt_name="yuv444p", preset="veryslow", tune="psnr"),)),
    ("x264 444 10-bit crf23 psnr", (X264(crf=23, pix_fmt_name="yuv444p10le", preset="veryslow", tune="psnr"),)),
    ("x264 444 10-bit crf23.5 psnr qcomp0.5 cqp-2 [lossy]", (X264(crf=23.5, pix_fmt_name="yuv444p10le", preset="veryslow", tune="psnr", params="qcomp=0.5:chroma-qp-offset=-2"),)),
    ("x264 420 crf28 psnr", (X264(crf=28, pix_fmt_name="yuv420p", preset="veryslow", tune="psnr"),)),
    ("x265 444 crf20", (X265(crf=20, pix_fmt_name="yuv444p", preset="slow"),)),
    ("x265 444 crf22 psnr", (X265(crf=22, pix_fmt_name="yuv444p", preset="slow", tune="psnr"),)),
    ("svtav1 crf35 p4", (SVTAV1(crf=35, preset=4),)),
    ("svtav1 crf40 p4", (SVTAV1(crf=40, preset=4),)),
    ("svtav1 crf45 p2 [ultra]", (SVTAV1(crf=45, preset=2),)),
]

#: Lossy encoder families compared at equal PSNR: ``label -> (chain for a CRF, CRF range)``.
PSNR_FAMILIES: dict[str, tuple[Callable[[int], tuple[Any, ...]], tuple[int, int]]] = {
    "x264 444 veryslow tune=psnr": (lambda crf: (X264(crf=float(crf), pix_fmt_name="yuv444p", preset="veryslow", tune="psnr"),), (12, 36)),
    "x264 444 10-bit qcomp0.5 cqp-2 [lossy]": (lambda crf: (X264(crf=float(crf), pix_fmt_name="yuv444p10le", preset="veryslow", tune="psnr", params="qcomp=0.5:chroma-qp-offset=-2"),), (12, 36)),
    "x264 420 veryslow tune=psnr": (lambda crf: (X264(crf=float(crf), pix_fmt_name="yuv420p", preset="veryslow", tune="psnr"),), (8, 32)),
    "x265 444 slow tune=psnr": (lambda crf: (X265(crf=float(crf), pix_fmt_name="yuv444p", preset="slow", tune="psnr"),), (12, 36)),
    "svtav1 420 preset 4": (lambda crf: (SVTAV1(crf=crf, preset=4),), (10, 58)),
}


# -- data ------------------------------------------------------------------------------------
def iter_libero_episodes(data: str, limit: int) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
    """Yield ``(name, {key: array})`` from LIBERO HDF5 files under ``data``."""
    import h5py

    files = sorted(glob.glob(os.path.join(data, "**", "*.hdf5"), recursive=True))
    if not files:
        raise SystemExit(
            f"{data}: no *.hdf5 files; collect LIBERO demos first (knonik collect-libero)"
        )
    count = 0
    # round-robin over files so a few episodes still cover several tasks
    handles = [h5py.File(f, "r") for f in files]
    try:
        demos = [sorted(h["data"].keys(), key=lambda s: int(s.split("_")[-1])) for h in handles]
        for j in range(max(len(d) for d in demos)):
            for f, h, names in zip(files, handles, demos, strict=True):
                if j >= len(names):
                    continue
                group = h["data"][names[j]]
                arrays = _read_group(group)
                lengths = {a.shape[0] for a in arrays.values() if a.ndim}
                arrays = {k: a for k, a in arrays.items() if a.ndim and a.shape[0] == max(lengths)}
                yield f"{os.path.basename(f)}:{names[j]}", arrays
                count += 1
                if count >= limit:
                    return
    finally:
        for h in handles:
            h.close()


def _read_group(group: Any) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {}

    def visit(key: str, item: Any) -> None:
        if hasattr(item, "shape"):
            arrays[key] = item[()]

    group.visititems(visit)
    return arrays


# -- quality ---------------------------------------------------------------------------------
def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def _box(x: np.ndarray, r: int) -> np.ndarray:
    """Mean over (2r+1)^2 windows of the last two axes ('valid' region)."""
    k = 2 * r + 1
    c = np.cumsum(np.cumsum(x, axis=-1), axis=-2)
    c = np.pad(c, [(0, 0)] * (x.ndim - 2) + [(1, 0), (1, 0)])
    s = c[..., k:, k:] - c[..., :-k, k:] - c[..., k:, :-k] + c[..., :-k, :-k]
    return s / (k * k)


def ssim(a: np.ndarray, b: np.ndarray, *, step: int = 4) -> float:
    """Mean SSIM (7x7 uniform window, per channel, like scikit-image) on every ``step``-th frame."""
    x = a[::step].astype(np.float64).transpose(0, 3, 1, 2)
    y = b[::step].astype(np.float64).transpose(0, 3, 1, 2)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    mx, my = _box(x, 3), _box(y, 3)
    n = 49
    vx = (_box(x * x, 3) - mx * mx) * n / (n - 1)
    vy = (_box(y * y, 3) - my * my) * n / (n - 1)
    cxy = (_box(x * y, 3) - mx * my) * n / (n - 1)
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return float(s.mean())


def _timed(fn: Any, *args: Any) -> tuple[Any, float, float]:
    w, c = time.perf_counter(), time.thread_time()
    out = fn(*args)
    return out, time.perf_counter() - w, time.thread_time() - c


# -- benchmarks --------------------------------------------------------------------------
def convert_plan(
    name: str, data: str, plan_episodes: int = 3, workers: int = 1
) -> tuple[CodecPlan | None, float]:
    """The rate plan ``knonik convert DATA DST --preset NAME`` records for a new DST (None
    for a preset without a ``psnr_target``) and the wall seconds its search took here."""
    demos = [(f, d) for f in hdf5.iter_hdf5_files(data) for d in hdf5.list_demos(f)]
    picks = [demos[i] for i in sample_indices(len(demos), plan_episodes)]
    sample = [hdf5.read_demo(f, d) for f, d in picks]
    wall = time.perf_counter()
    plan = plan_rates(get_preset(name), sample, sample=[f"{f.name}:{d}" for f, d in picks],
                      workers=workers)  # fmt: skip
    return plan, time.perf_counter() - wall


def bench_preset(
    name: str, episodes: Sequence[dict[str, np.ndarray]], workdir: str,
    plan: CodecPlan | None = None,
) -> dict[str, Any]:
    path = os.path.join(workdir, name)
    raw_key: dict[str, int] = {}
    enc_cpu = enc_wall = 0.0
    preset = get_preset(name).with_plan(plan)
    with DatasetWriter(path, preset=preset) as w:
        for ep in episodes:
            enc, wall, cpu = _timed(lambda e: encode_episode(e, preset=preset), ep)
            enc_wall, enc_cpu = enc_wall + wall, enc_cpu + cpu
            w.add_encoded(enc)
            for k, a in ep.items():
                raw_key[k] = raw_key.get(k, 0) + a.nbytes
    ds = Dataset(path)
    cams = [
        k
        for k in ds.schema
        if stream_kind(ArraySpec(ds.schema[k].dtype, (1, *ds.schema[k].shape))) == "rgb"
    ]
    dec_cpu = dec_wall = 0.0
    exact = True
    quality: dict[str, dict[str, list[float]]] = {k: {"psnr": [], "ssim": []} for k in cams}
    for i, ep in enumerate(episodes):
        out, wall, cpu = _timed(ds.read_episode, i)
        dec_wall, dec_cpu = dec_wall + wall, dec_cpu + cpu
        for k, a in ep.items():
            same = out[k].tobytes() == a.tobytes()
            if k in cams:
                quality[k]["psnr"].append(psnr(a, out[k]))
                quality[k]["ssim"].append(ssim(a, out[k]))
                exact &= same or not get_preset(name).lossless
            elif not same:
                raise SystemExit(f"{name}: key {k!r} of episode {i} is not bit-exact")
    key_disk = ds.key_nbytes()
    steps = ds.num_steps
    cam_raw = sum(raw_key[k] for k in cams)
    cam_disk = sum(key_disk[k] for k in cams)
    low_raw = ds.raw_nbytes - cam_raw
    low_disk = sum(v for k, v in key_disk.items() if k not in cams)
    codecs: dict[str, dict[str, int]] = {}
    for i in range(len(ds)):
        for k, chain in ds.episode(i).codecs.items():
            label = "+".join(chain)
            codecs.setdefault(k, {})[label] = codecs.setdefault(k, {}).get(label, 0) + 1
    psnrs = [p for k in cams for p in quality[k]["psnr"]]
    return {
        "preset": name,
        "codec_plan": None if plan is None else plan.to_json(),
        "episodes": len(ds),
        "steps": steps,
        "camera_frames": steps * len(cams),
        "raw_nbytes": ds.raw_nbytes,
        "disk_nbytes": ds.nbytes,
        "ratio_overall": ds.raw_nbytes / ds.nbytes,
        "ratio_images": cam_raw / cam_disk,
        "ratio_lowdim": low_raw / low_disk if low_disk else None,
        "lowdim_share_of_disk": (ds.nbytes - cam_disk) / ds.nbytes,
        "per_key": {
            k: {
                "raw": raw_key[k],
                "disk": key_disk[k],
                "ratio": raw_key[k] / key_disk[k] if key_disk[k] else float("inf"),  # alias/constant: 0 bytes
                "codecs": codecs.get(k),
            }
            for k in ds.schema
        },
        "bit_exact_all_keys": exact and get_preset(name).lossless,
        "camera_psnr_db": {k: float(np.mean(q["psnr"])) for k, q in quality.items()},
        "camera_ssim": {k: float(np.mean(q["ssim"])) for k, q in quality.items()},
        "mean_camera_psnr_db": float(np.mean(psnrs)) if psnrs else None,
        "mean_camera_ssim": float(np.mean([s for k in cams for s in quality[k]["ssim"]])),
        "encode_steps_per_s_cpu": steps / enc_cpu,
        "decode_steps_per_s_cpu": steps / dec_cpu,
        "decode_camera_frames_per_s_cpu": steps * len(cams) / dec_cpu,
        "decode_steps_per_s_wall": steps / dec_wall,
        "decode_camera_frames_per_s_wall": steps * len(cams) / dec_wall,
    }


def bench_candidates(
    episodes: Sequence[dict[str, np.ndarray]], cams: list[str]
) -> list[dict[str, Any]]:
    rows = []
    for label, chain in CAMERA_CANDIDATES:
        for cam in cams:
            raw = disk = 0
            enc_cpu = dec_cpu = enc_wall = dec_wall = 0.0
            frames = 0
            psnrs, ssims, exact = [], [], True
            for ep in episodes:
                a = ep[cam]
                data, ew, ec = _timed(encode_chain, chain, a)
                back, dw, dc = _timed(decode_chain, chain, data, ArraySpec.of(a))
                enc_wall, dec_wall = enc_wall + ew, dec_wall + dw
                raw, disk, frames = raw + a.nbytes, disk + len(data), frames + len(a)
                enc_cpu, dec_cpu = enc_cpu + ec, dec_cpu + dc
                exact &= back.tobytes() == a.tobytes()
                psnrs.append(psnr(a, back))
                ssims.append(ssim(a, back))
            rows.append(
                {
                    "codec": label,
                    "chain": [c.to_json() for c in chain],
                    "stream": cam,
                    "lossless_claim": all(c.lossless for c in chain),
                    "bit_exact": exact,
                    "ratio": raw / disk,
                    "encode_fps_cpu": frames / enc_cpu,
                    "decode_fps_cpu": frames / dec_cpu,
                    "encode_fps_wall": frames / enc_wall,
                    "decode_fps_wall": frames / dec_wall,
                    "psnr_db": float(np.mean(psnrs)),
                    "ssim": float(np.mean(ssims)),
                }
            )
            print(f"  {label:30s} {cam:24s} {rows[-1]['ratio']:7.2f}x  dec {rows[-1]['decode_fps_cpu']:7.0f} f/s"
                  f"  {rows[-1]['psnr_db']:6.2f} dB", file=sys.stderr)  # fmt: skip
    return rows


def _measure(chain: tuple[Any, ...], arrays: Sequence[np.ndarray]) -> dict[str, float]:
    """Bytes, mean PSNR and per-core rates of ``chain`` over ``arrays`` (camera streams)."""
    disk = frames = 0
    enc_wall = dec_cpu = 0.0
    psnrs = []
    for a in arrays:
        data, ew, _ = _timed(encode_chain, chain, a)
        back, _, dc = _timed(decode_chain, chain, data, ArraySpec.of(a))
        disk, frames = disk + len(data), frames + len(a)
        enc_wall, dec_cpu = enc_wall + ew, dec_cpu + dc
        psnrs.append(psnr(a, back))
    return {"bytes": disk, "psnr": float(np.mean(psnrs)), "encode_fps_wall": frames / enc_wall,
            "decode_fps_cpu": frames / dec_cpu}


def _bracket(
    make: Callable[[int], tuple[Any, ...]], arrays: Sequence[np.ndarray], lo: int, hi: int,
    target: float,
) -> tuple[int, int, dict[int, dict[str, float]]]:
    """CRFs ``a < b = a + 1`` with PSNR(a) >= target > PSNR(b) by bisection (PSNR falls
    with the CRF), and every measurement made."""
    seen: dict[int, dict[str, float]] = {}

    def at(crf: int) -> dict[str, float]:
        if crf not in seen:
            seen[crf] = _measure(make(crf), arrays)
        return seen[crf]

    a, b = lo, hi
    while b - a > 1:
        m = (a + b) // 2
        a, b = (m, b) if at(m)["psnr"] >= target else (a, m)
    at(a), at(b)
    return a, b, seen


def bench_equal_psnr(
    episodes: Sequence[dict[str, np.ndarray]], cams: list[str], target: float
) -> list[dict[str, Any]]:
    """Per family of :data:`PSNR_FAMILIES` and camera: the ratio at exactly ``target`` dB.

    Bisects the CRF for the largest one whose mean PSNR is at least ``target``, then
    interpolates log(bytes) linearly in PSNR between it and the next CRF.
    """
    rows = []
    for family, (make, (lo, hi)) in PSNR_FAMILIES.items():
        for cam in cams:
            arrays = [ep[cam] for ep in episodes]
            raw = sum(a.nbytes for a in arrays)
            a, b, seen = _bracket(make, arrays, lo, hi, target)
            pa, pb = seen[a], seen[b]
            inside = pa["psnr"] >= target > pb["psnr"]
            frac = (pa["psnr"] - target) / (pa["psnr"] - pb["psnr"]) if pa["psnr"] != pb["psnr"] else 0.0
            nbytes = math.exp(math.log(pa["bytes"]) + frac * (math.log(pb["bytes"]) - math.log(pa["bytes"])))
            rows.append({"family": family, "stream": cam, "target_psnr_db": target, "bracketed": inside,
                         "crf": [a, b], "psnr_db": [pa["psnr"], pb["psnr"]], "bytes_at_target": nbytes,
                         "ratio_at_target": raw / nbytes, "decode_fps_cpu": pa["decode_fps_cpu"],
                         "encode_fps_wall": pa["encode_fps_wall"], "evaluated_crfs": sorted(seen)})
            print(f"  {family:30s} {cam:24s} {raw / nbytes:7.2f}x at {target} dB (crf {a}-{b})", file=sys.stderr)
    return rows


def bench_lowdim(
    episodes: Sequence[dict[str, np.ndarray]], keys: list[str]
) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for key in keys:
        raw = sum(ep[key].nbytes for ep in episodes)
        out[key] = {}
        for chain in ARRAY_CANDIDATES:
            disk = sum(len(encode_chain(chain, ep[key])) for ep in episodes)
            out[key]["+".join(str(c) for c in chain)] = raw / disk
    return out


def machine() -> dict[str, Any]:
    import av

    from knonik_torchrl.machine import describe_machine

    return describe_machine(
        ffmpeg_libraries={k: ".".join(map(str, v)) for k, v in av.library_versions.items()},
        threads_per_codec=1,
    )


def _finite(obj: Any) -> Any:
    """JSON has no infinity: lossless PSNR (inf) is written as null."""
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join(
        "  ".join(
            c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in rows
    )  # noqa: E501


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--data", default="data/libero_object", help="directory with LIBERO *.hdf5 files"
    )
    parser.add_argument("--episodes", type=int, default=10, help="episodes for the preset runs")
    parser.add_argument(
        "--candidate-episodes", type=int, default=3, help="episodes for the per-codec runs"
    )
    parser.add_argument(
        "--presets", default="lossless,lossy,ultra", help="comma-separated preset names"
    )
    parser.add_argument(
        "--no-candidates", action="store_true", help="skip the per-codec comparison"
    )
    parser.add_argument("--quick", action="store_true", help="3 episodes, 2 for the per-codec runs")
    parser.add_argument("--candidates", default=None,
                        help="only the per-codec rows whose label contains one of these "
                        "comma-separated strings (e.g. 'lossless,lossy,x265')")
    parser.add_argument("--equal-psnr", action="store_true",
                        help="also compare the lossy families of PSNR_FAMILIES at --psnr-target")
    parser.add_argument("--psnr-target", type=float, default=39.0,
                        help="PSNR (dB) of the equal-quality comparison (default 39)")
    parser.add_argument("--families", default=None,
                        help="comma-separated subset of PSNR_FAMILIES labels (default all)")
    parser.add_argument("--plan-data", default=None,
                        help="source whose `knonik convert` rate plan the presets with a "
                        "psnr_target (lossy) are benched with (default: --data)")
    parser.add_argument("--plan-episodes", type=int, default=3,
                        help="sample episodes of that plan (convert's --plan-episodes)")
    parser.add_argument("--plan-workers", type=int, default=1,
                        help="processes for the plan's search (bytes and PSNR do not depend on it)")
    parser.add_argument("--no-plan", action="store_true",
                        help="bench every preset without a codec plan (each camera at its crf)")
    parser.add_argument(
        "--out", default="benchmarks/results/bench_codecs.json", help="JSON output path"
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.episodes, args.candidate_episodes = 3, 2
    names_eps = list(iter_libero_episodes(args.data, args.episodes))
    episodes = [e for _, e in names_eps]
    first = episodes[0]
    cams = [k for k, a in first.items() if stream_kind(ArraySpec.of(a)) == "rgb"]
    lowdim = [k for k in first if k not in cams]
    raw = sum(a.nbytes for e in episodes for a in e.values())
    img = sum(e[k].nbytes for e in episodes for k in cams)
    print(f"{len(episodes)} episodes, {sum(len(e[cams[0]]) for e in episodes)} steps, cameras {cams}, "
          f"images {100 * img / raw:.1f}% of raw bytes", file=sys.stderr)  # fmt: skip
    result: dict[str, Any] = {
        "machine": machine(),
        "data": {
            "path": args.data,
            "episodes": [n for n, _ in names_eps],
            "image_share_of_raw": img / raw,
        },
        "ratio_definition": "raw bytes of every array (uint8 images + float64/uint8 low-dim) / bytes of episode files",
        "presets": [],
    }
    benched = {n for n, _ in names_eps}
    with tempfile.TemporaryDirectory() as workdir:
        for name in args.presets.split(","):
            plan, seconds = None, 0.0
            if not args.no_plan and get_preset(name).psnr_target is not None:
                source = args.plan_data or args.data
                print(f"preset {name}: the rate plan of `knonik convert {source} DST --preset "
                      f"{name}` ...", file=sys.stderr)  # fmt: skip
                plan, seconds = convert_plan(name, source, args.plan_episodes, args.plan_workers)
                if plan is not None:
                    print("  " + plan.describe().replace("\n", "\n  "), file=sys.stderr)
            print(f"preset {name} ...", file=sys.stderr)
            row = bench_preset(name, episodes, workdir, plan)
            if plan is not None:
                row["plan_search_wall_s"] = seconds
                row["plan_sample_in_benched_episodes"] = sorted(set(plan.sample) & benched)
            result["presets"].append(row)
    rows = [["preset", "overall", "images", "low-dim", "low-dim % disk", "PSNR dB", "SSIM", "exact",
             "enc steps/s", "dec steps/s", "dec cam-frames/s"]]  # fmt: skip
    for p in result["presets"]:
        rows.append([
            p["preset"], f"{p['ratio_overall']:.2f}x", f"{p['ratio_images']:.2f}x", f"{p['ratio_lowdim']:.2f}x",
            f"{100 * p['lowdim_share_of_disk']:.1f}", f"{p['mean_camera_psnr_db']:.2f}", f"{p['mean_camera_ssim']:.4f}",
            str(p["bit_exact_all_keys"]), f"{p['encode_steps_per_s_cpu']:.0f}", f"{p['decode_steps_per_s_cpu']:.0f}",
            f"{p['decode_camera_frames_per_s_cpu']:.0f}",
        ])  # fmt: skip
    print("\nPresets (speeds per core, CPU time of one thread)")
    print(_table(rows))
    for p in result["presets"]:
        if p.get("codec_plan"):
            plan = CodecPlan.from_json(p["codec_plan"])
            both = ", ".join(p["plan_sample_in_benched_episodes"]) or "none"
            print(f"\n{p['preset']}: codec plan (sample {', '.join(plan.sample)}; of it benched "
                  f"here: {both}; search {p['plan_search_wall_s']:.0f} s wall)\n  "
                  + plan.describe().replace("\n", "\n  "))  # fmt: skip
        print(f"\n{p['preset']}: per key")
        krows = [["key", "ratio", "PSNR dB", "codecs"]]
        for k, v in p["per_key"].items():
            db = p["camera_psnr_db"].get(k)
            krows.append(
                [
                    k,
                    f"{v['ratio']:.2f}x",
                    "" if db is None else "inf" if db == float("inf") else f"{db:.2f}",
                    ", ".join(f"{c} x{n}" for c, n in (v["codecs"] or {}).items()),
                ]
            )
        print(_table(krows))
    if args.candidates:
        wanted = [w.strip() for w in args.candidates.split(",") if w.strip()]
        CAMERA_CANDIDATES[:] = [c for c in CAMERA_CANDIDATES if any(w in c[0] for w in wanted)]
    if not args.no_candidates:
        sub = episodes[: args.candidate_episodes]
        print(f"candidates on {len(sub)} episodes ...", file=sys.stderr)
        result["candidates"] = bench_candidates(sub, cams)
        result["lowdim_candidates"] = bench_lowdim(episodes, lowdim)
        crow = [["codec", "stream", "ratio", "exact", "PSNR dB", "SSIM", "enc f/s", "dec f/s"]]
        for r in result["candidates"]:
            crow.append([
                r["codec"], r["stream"], f"{r['ratio']:.2f}x", str(r["bit_exact"]),
                "inf" if r["psnr_db"] == float("inf") else f"{r['psnr_db']:.2f}", f"{r['ssim']:.4f}",
                f"{r['encode_fps_cpu']:.0f}", f"{r['decode_fps_cpu']:.0f}",
            ])  # fmt: skip
        print(f"\nCamera codecs alone ({len(sub)} episodes; frames/s per core)")
        print(_table(crow))
    if args.equal_psnr:
        if args.families:
            wanted = [f.strip() for f in args.families.split(",")]
            for name in list(PSNR_FAMILIES):
                if name not in wanted:
                    del PSNR_FAMILIES[name]
        sub = episodes[: args.candidate_episodes]
        print(f"equal PSNR ({args.psnr_target} dB) on {len(sub)} episodes ...", file=sys.stderr)
        result["equal_psnr"] = bench_equal_psnr(sub, cams, args.psnr_target)
        erow = [["family", "stream", "ratio at target", "crf bracket", "PSNR bracket", "dec f/s", "enc f/s wall"]]
        for r in result["equal_psnr"]:
            erow.append([r["family"], r["stream"], f"{r['ratio_at_target']:.2f}x" + ("" if r["bracketed"] else " (extrapolated)"),
                         f"{r['crf'][0]}-{r['crf'][1]}", f"{r['psnr_db'][0]:.2f}-{r['psnr_db'][1]:.2f}",
                         f"{r['decode_fps_cpu']:.0f}", f"{r['encode_fps_wall']:.0f}"])  # fmt: skip
        print(f"\nLossy families at equal PSNR ({args.psnr_target} dB per stream; {len(sub)} episodes; decode per core)")
        print(_table(erow))
    result["machine"]["load_average_end"] = os.getloadavg()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(_finite(result), f, indent=1, default=float)
    print(f"\nwrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
