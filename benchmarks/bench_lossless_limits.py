"""Why ``lossless`` stops at ~7.4x: the designs around x264 qp 0 that were measured.

The README's lossless section rests on three measurements made here, on the episodes
``bench_codecs.py`` benches (``--episodes``, round-robin over the HDF5 files):

1. **B-frames at qp 0.** The first eye-in-hand stream is coded as ``lossless`` codes it
   (YCoCg-R, x264 qp 0 veryslow) and with ``bframes=3:b-adapt=0:pbratio=1:ipratio=1``;
   both give the same bytes and no reordered packet, while the same options at qp 1 do
   reorder (so the options are read): x264 has no B-frames in a lossless stream.
2. **Dataset-level reference frames.** Every camera stream is coded after the first
   frames of the plan's sample episodes (the episodes ``knonik convert`` plans on:
   ``--plan-episodes`` at ``sample_indices``), which would be stored once per dataset and
   decoded before each episode; the episode's share is the packets after the bank's.
   Gross saving, the bank's own bytes, and the dataset ratio this would give (from the
   ``lossless`` row of ``--codecs-json``, when it benched the same episodes). Each
   stream's bank-coded packets are decoded and checked bit for bit.
3. **JPEG XL on frame differences** (only with ``imagecodecs`` installed; not a project
   dependency): per frame, the smaller of JPEG XL lossless of the frame and of its
   difference from the previous frame (mod 256, centred), on the first ``--jxl-streams``
   eye-in-hand streams, against x264's bytes for the same streams.

Usage::

    python benchmarks/bench_lossless_limits.py --data data/libero_object --episodes 10
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from fractions import Fraction
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_codecs import iter_libero_episodes, machine  # noqa: E402

from knonik_torchrl.envs import hdf5  # noqa: E402
from knonik_torchrl.envs.codec_plan import sample_indices  # noqa: E402
from knonik_torchrl.format.codecs import YCOCGX264  # noqa: E402
from knonik_torchrl.format.codecs.video import _av, _pad_even, _YCoCgWriter  # noqa: E402

CODEC = YCOCGX264()
B_FRAMES = "bframes=3:b-adapt=0:pbratio=1:ipratio=1"


def _cameras(arrays: dict[str, np.ndarray]) -> list[str]:
    return sorted(k for k, a in arrays.items()
                  if a.dtype == np.uint8 and a.ndim == 4 and a.shape[3] == 3)  # fmt: skip


def encode_packets(
    frames: np.ndarray, *, qp: int = 0, params: str = ""
) -> tuple[list[bytes], bytes, int]:
    """Packets, extradata and reordered packets (B-frames) of ``frames`` coded as
    ``lossless`` codes a camera (YCoCg-R 10-bit 4:4:4, x264 qp 0 veryslow, one thread),
    with ``params`` added."""
    av = _av()
    frames = _pad_even(frames)
    height, width = frames.shape[1], frames.shape[2]
    cc = av.CodecContext.create(CODEC.encoder, "w")
    cc.width, cc.height, cc.pix_fmt = width, height, "yuv444p10le"
    cc.time_base, cc.framerate, cc.thread_count = Fraction(1, 20), Fraction(20, 1), 1
    cc.options = {**CODEC.options(), "qp": str(qp), **({"x264-params": params} if params else {})}
    packets: list[Any] = []
    for i, frame in enumerate(CODEC.to_frames(frames, "yuv444p10le")):
        frame.pts = i
        packets.extend(cc.encode(frame))
    packets.extend(cc.encode(None))
    reordered = sum(1 for p in packets if p.dts is not None and p.pts != p.dts)
    return [bytes(p) for p in packets], bytes(cc.extradata or b""), reordered


def decode_packets(packets: Sequence[bytes], shape: tuple[int, ...]) -> np.ndarray:
    av = _av()
    out = np.empty(shape, dtype=np.uint8)
    writer = _YCoCgWriter(out, shape[1], shape[2])
    dc = av.CodecContext.create(CODEC.decoder, "r")
    dc.thread_count = 1
    count = 0
    for packet in [*packets, None]:
        for frame in dc.decode(None if packet is None else av.Packet(packet)):
            writer.write(count, frame)
            count += 1
    writer.flush()
    if count != shape[0]:
        raise RuntimeError(f"decoded {count} frames, expected {shape[0]}")
    return out


def bench_b_frames(stream: np.ndarray) -> dict[str, Any]:
    rows = {}
    for name, qp, params in [("qp 0", 0, ""), (f"qp 0 {B_FRAMES}", 0, B_FRAMES),
                             (f"qp 1 {B_FRAMES}", 1, B_FRAMES)]:  # fmt: skip
        packets, extra, reordered = encode_packets(stream, qp=qp, params=params)
        rows[name] = {"bytes": sum(map(len, packets)) + len(extra), "reordered_packets": reordered}
    return rows


def bench_reference_bank(
    episodes: Sequence[dict[str, np.ndarray]], banks: dict[str, np.ndarray]
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, bank in banks.items():
        alone = with_bank = 0
        for ep in episodes:
            stream = ep[key]
            packets, extra, _ = encode_packets(stream)
            alone += sum(map(len, packets)) + len(extra)
            joined, _, _ = encode_packets(np.concatenate([bank, stream]))
            own = joined[len(bank):]  # one packet per frame: x264 qp 0 has no B-frames
            with_bank += sum(map(len, own))
            coded = _pad_even(stream).shape[1:]
            decoded = decode_packets(joined, (len(bank) + len(stream), *coded))
            own_frames = decoded[len(bank) :, : stream.shape[1], : stream.shape[2]]
            if not np.array_equal(own_frames, stream):
                raise AssertionError(f"{key}: the bank-coded stream does not decode bit-exact")
        bank_packets, bank_extra, _ = encode_packets(bank)
        out[key] = {"bank_frames": len(bank), "alone_bytes": alone, "with_bank_bytes": with_bank,
                    "bank_bytes": sum(map(len, bank_packets)) + len(bank_extra),
                    "gross_saving": 1 - with_bank / alone}  # fmt: skip
    return out


def bench_jxl(streams: Sequence[np.ndarray]) -> dict[str, Any]:
    if not streams:
        return {"skipped": "--jxl-streams 0"}
    try:
        import imagecodecs
    except ImportError:
        return {"skipped": "imagecodecs is not installed (pip install imagecodecs)"}

    def jxl(frame: np.ndarray) -> int:
        return len(imagecodecs.jpegxl_encode(np.ascontiguousarray(frame), lossless=True, effort=7))

    x264 = intra = best = 0
    for stream in streams:
        packets, extra, _ = encode_packets(stream)
        x264 += sum(map(len, packets)) + len(extra)
        prev = None
        for frame in stream:
            size = jxl(frame)
            intra += size
            if prev is not None:
                size = min(size, jxl((frame.astype(np.int16) - prev + 128).astype(np.uint8)))
            best += size
            prev = frame.astype(np.int16)
    return {"streams": len(streams), "x264_bytes": x264, "jxl_intra_bytes": intra,
            "jxl_best_of_intra_or_difference_bytes": best, "vs_x264": best / x264,
            "effort": 7, "imagecodecs": imagecodecs.__version__}  # fmt: skip


def _projection(codecs_json: str, episodes: int, steps: int, saving: int) -> dict[str, Any] | None:
    """The dataset ratio with ``saving`` fewer bytes, from bench_codecs' lossless row."""
    if not os.path.exists(codecs_json):
        return None
    with open(codecs_json) as f:
        rows = [p for p in json.load(f)["presets"] if p["preset"] == "lossless"]
    if not rows or (rows[0]["episodes"], rows[0]["steps"]) != (episodes, steps):
        return None
    row = rows[0]
    return {"codecs_json": codecs_json, "lossless_ratio": row["ratio_overall"],
            "with_reference_bank": row["raw_nbytes"] / (row["disk_nbytes"] - saving)}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/libero_object")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--plan-episodes", type=int, default=3)
    ap.add_argument("--jxl-streams", type=int, default=3)
    ap.add_argument("--codecs-json", default="benchmarks/results/bench_codecs.json")
    ap.add_argument("--out", default="benchmarks/results/bench_lossless_limits.json")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    named = list(iter_libero_episodes(args.data, args.episodes))
    episodes = [arrays for _, arrays in named]
    cameras = _cameras(episodes[0])
    demos = [(f, d) for f in hdf5.iter_hdf5_files(args.data) for d in hdf5.list_demos(f)]
    picks = [demos[i] for i in sample_indices(len(demos), args.plan_episodes)]
    banks = {k: np.concatenate([hdf5.read_demo(f, d, keys=[k])[k][:1] for f, d in picks])
             for k in cameras}  # fmt: skip
    eye = next((k for k in cameras if "eye_in_hand" in k), cameras[-1])
    report: dict[str, Any] = {
        "machine": machine(), "data": args.data, "episodes": [n for n, _ in named],
        "bank_from": [f"{f.name}:{d}" for f, d in picks], "eye_in_hand_key": eye,
    }  # fmt: skip
    report["b_frames"] = bench_b_frames(episodes[0][eye])
    report["reference_bank"] = bank = bench_reference_bank(episodes, banks)
    gross = sum(v["alone_bytes"] - v["with_bank_bytes"] for v in bank.values())
    cost = sum(v["bank_bytes"] for v in bank.values())
    steps = sum(len(ep[cameras[0]]) for ep in episodes)
    projection = _projection(args.codecs_json, len(episodes), steps, gross - cost)
    report["reference_bank_total"] = {"gross_saving_bytes": gross, "bank_bytes": cost,
                                      "net_saving_bytes": gross - cost, "projection": projection}
    report["jpeg_xl_differences"] = bench_jxl([ep[eye] for ep in episodes[: args.jxl_streams]])
    report["wall_s"] = time.perf_counter() - t0

    print(f"{len(episodes)} episodes of {args.data}; bank: first frames of {report['bank_from']}")
    for name, row in report["b_frames"].items():
        print(f"  {eye} {name:48s} {row['bytes']:>9d} B  reordered packets "
              f"{row['reordered_packets']}")
    for key, row in bank.items():
        print(f"  {key:28s} alone {row['alone_bytes']:>9d} B  after a {row['bank_frames']}-frame "
              f"bank {row['with_bank_bytes']:>9d} B ({row['gross_saving']:.2%} less); bank "
              f"{row['bank_bytes']} B")  # fmt: skip
    print(f"  bank total: gross {gross} B, bank {cost} B, net {gross - cost} B")
    if projection:
        print(f"  lossless {projection['lossless_ratio']:.3f}x -> with the bank "
              f"{projection['with_reference_bank']:.3f}x")
    jx = report["jpeg_xl_differences"]
    if "skipped" in jx:
        print(f"  JPEG XL: skipped ({jx['skipped']})")
    else:
        print(f"  JPEG XL best of frame/difference on {jx['streams']} streams: "
              f"{jx['jxl_best_of_intra_or_difference_bytes']} B vs x264 {jx['x264_bytes']} B "
              f"({jx['vs_x264']:.3f}x)")  # fmt: skip
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {args.out} ({report['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
