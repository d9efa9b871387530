# ruff: noqa: E501
"""Check ``export_lerobot`` / ``import_lerobot`` against LeRobot 0.4.4 itself (not run by the tests).

The test suite checks the importer against a dataset written from LeRobot's documented
layout; this script runs the real LeRobot, in its own venv (``make bench-lerobot``
creates ``benchmarks/.venv-lerobot``):

1. here: a tiny Knonik dataset (3 episodes, two 48x64 cameras, float64/float32/uint8/bool
   arrays, two tasks) is exported with ``export_lerobot`` (libsvtav1 and h264);
2. LeRobot's venv: ``LeRobotDataset(repo_id, root=DST)`` opens each export and every
   item is compared with the source: low-dim values exactly (as LeRobot's tensors),
   task strings, and camera frames against what ``import_lerobot`` decodes from the
   same mp4 files; a ``DataLoader`` (2 workers) with ``delta_timestamps`` makes
   10-step windows whose padding is checked at every episode end. LeRobot's own writer
   (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode``) then writes the same
   episodes, and its decoder's frames are saved;
3. here: ``import_lerobot`` reads LeRobot's dataset: low-dim values must equal the
   source, frames are compared with LeRobot's own decode.

Usage::

    python benchmarks/check_lerobot_export.py [--lerobot-python benchmarks/.venv-lerobot/bin/python]

Prints one line per check and exits 1 if any fails.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from typing import Any

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
FPS, H, W = 10, 48, 64
LENGTHS = (12, 9, 15)
CAMS = {"obs/front_rgb": "obs.front_rgb", "obs/wrist_rgb": "obs.wrist_rgb"}
LOW = {"actions": "actions", "obs/state": "obs.state", "rewards": "rewards", "dones": "dones"}
REPO = "knonik/check"


def frames(n: int, seed: int) -> np.ndarray:
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, 3)
    t = np.arange(n)[:, None, None]
    yy, xx = np.mgrid[0:H, 0:W]
    ch = [128 + 80 * np.sin(2 * np.pi * (xx + 0.7 * t) / W + p) * np.cos(2 * np.pi * (yy - 0.4 * t) / (2 * H) + p) for p in phase]
    return np.clip(np.stack(ch, -1), 0, 255).astype(np.uint8)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255**2 / mse))


# ----------------------------------------------------------------------- LeRobot side
def lerobot_side(work: str) -> list[tuple[bool, str]]:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.video_utils import decode_video_frames, get_safe_default_codec

    out: list[tuple[bool, str]] = []
    raw = np.load(os.path.join(work, "raw.npz"))
    starts = np.cumsum([0, *LENGTHS])
    for vcodec in ("libsvtav1", "h264"):
        root = os.path.join(work, f"export-{vcodec}")
        ours = np.load(os.path.join(work, f"imported-{vcodec}.npz"))
        ds = LeRobotDataset(REPO, root=root)
        out.append((ds.num_episodes == 3 and len(ds) == sum(LENGTHS),
                    f"{vcodec}: LeRobotDataset opened the export: {ds.num_episodes} episodes, {len(ds)} frames, backend {ds.video_backend}, features {list(ds.features)}"))
        worst, low_ok, task_ok = 0, True, True
        for i in range(len(ds)):
            item = ds[i]
            for name in LOW.values():
                want = torch.tensor(raw[name][i]).to(item[name].dtype)
                low_ok &= bool(torch.equal(item[name], want.reshape(item[name].shape)))
            task_ok &= item["task"] == str(raw["task"][i])
            for name in CAMS.values():
                got = (item[name] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
                worst = max(worst, int(np.abs(got.astype(int) - ours[name][i].astype(int)).max()))
        out.append((low_ok and task_ok, f"{vcodec}: every item's low-dim values equal the source (as LeRobot's tensors: {low_ok}) and its task string (per frame: {task_ok})"))
        out.append((worst <= 2, f"{vcodec}: LeRobot's frames vs import_lerobot's decode of the same mp4: max |diff| = {worst} (pixel levels; 0 = identical)"))
        window = [k / FPS for k in range(10)]
        dsw = LeRobotDataset(REPO, root=root, delta_timestamps={n: window for n in [*CAMS.values(), "actions"]})
        loader = torch.utils.data.DataLoader(dsw, batch_size=8, shuffle=False, num_workers=2)
        pad_ok, count = True, 0
        for batch in loader:
            for b, index in enumerate(batch["index"].tolist()):
                e = int(np.searchsorted(starts, index, side="right") - 1)
                k = index - starts[e]
                want = torch.tensor([k + d >= LENGTHS[e] for d in range(10)])
                pad_ok &= bool(torch.equal(batch["actions_is_pad"][b], want))
                pad_ok &= bool(torch.equal(batch[f"{next(iter(CAMS.values()))}_is_pad"][b], want))
                last = min(k + 9, LENGTHS[e] - 1) + starts[e]
                pad_ok &= bool(torch.equal(batch["actions"][b, -1], torch.tensor(raw["actions"][last]).float()))
                count += 1
        shape = tuple(batch[next(iter(CAMS.values()))].shape[1:])
        out.append((pad_ok and count == sum(LENGTHS) and shape == (10, 3, H, W),
                    f"{vcodec}: DataLoader(2 workers) + delta_timestamps: {count} windows of {shape}, padding and last action right at every episode end: {pad_ok}"))
    # LeRobot's own writer, same episodes
    made = os.path.join(work, "lerobot-made")
    shutil.rmtree(made, ignore_errors=True)
    features = {n: {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]} for n in CAMS.values()}
    features.update({n: {"dtype": str(raw[n].dtype), "shape": tuple(raw[n].shape[1:]) or (1,), "names": None} for n in LOW.values()})
    writer = LeRobotDataset.create(REPO, fps=FPS, features=features, root=made, use_videos=True)
    for e in range(3):
        for i in range(starts[e], starts[e + 1]):
            frame = {n: raw[n][i] if raw[n].ndim > 1 else raw[n][i:i + 1] for n in [*CAMS.values(), *LOW.values()]}
            writer.add_frame({**frame, "task": str(raw["task"][i])})
        writer.save_episode()
    writer.finalize()
    ds = LeRobotDataset(REPO, root=made)
    decoded = {}
    backend = get_safe_default_codec()
    for name in CAMS.values():
        parts = []
        for e in range(3):
            row = ds.meta.episodes[e]
            path = os.path.join(made, str(ds.meta.get_video_file_path(e, name)))
            ts = [row[f"videos/{name}/from_timestamp"] + float(t) for t in (np.arange(LENGTHS[e]) / FPS).astype(np.float32)]
            parts.append((decode_video_frames(path, ts, 1e-4, backend).numpy() * 255).round().astype(np.uint8).transpose(0, 2, 3, 1))
        decoded[name] = np.concatenate(parts)
    np.savez(os.path.join(work, "lerobot-made-frames.npz"), **decoded)
    out.append((True, f"LeRobot's writer wrote the same episodes to {made} ({ds.num_episodes} episodes)"))
    return out


# ----------------------------------------------------------------------------- here
def build(work: str) -> None:
    from knonik_torchrl.format import DatasetWriter

    rng = np.random.default_rng(0)
    raw: dict[str, list[Any]] = {n: [] for n in [*CAMS.values(), *LOW.values(), "task"]}
    with DatasetWriter(os.path.join(work, "knonik")) as w:
        for e, n in enumerate(LENGTHS):
            ep = {"obs/front_rgb": frames(n, e), "obs/wrist_rgb": frames(n, 10 + e),
                  "actions": rng.normal(size=(n, 7)), "obs/state": rng.normal(size=(n, 4)).astype(np.float32),
                  "rewards": (np.arange(n) == n - 1).astype(np.uint8), "dones": np.arange(n) == n - 1}
            task = f"task number {e % 2}"
            w.add_episode(ep, metadata={"language_instruction": task, "fps": FPS})
            for key, name in {**CAMS, **LOW}.items():
                raw[name].append(ep[key])
            raw["task"].append(np.array([task] * n))
    np.savez(os.path.join(work, "raw.npz"), **{k: np.concatenate(v) for k, v in raw.items()})


def here_side(work: str) -> None:
    from knonik_torchrl.envs.lerobot import export_lerobot, import_lerobot
    from knonik_torchrl.format import Dataset

    build(work)
    for vcodec in ("libsvtav1", "h264"):
        dst = os.path.join(work, f"export-{vcodec}")
        export_lerobot(os.path.join(work, "knonik"), dst, vcodec=vcodec, progress=False)
        back = os.path.join(work, f"imported-{vcodec}")
        import_lerobot(dst, back, progress=False)
        ds = Dataset(back)
        np.savez(os.path.join(work, f"imported-{vcodec}.npz"), **{
            name: np.concatenate([ds.read_episode(e)[key] for e in range(len(ds))]) for key, name in CAMS.items()})


def import_made(work: str) -> list[tuple[bool, str]]:
    from knonik_torchrl.envs.lerobot import import_lerobot
    from knonik_torchrl.format import Dataset

    raw = np.load(os.path.join(work, "raw.npz"))
    theirs = np.load(os.path.join(work, "lerobot-made-frames.npz"))
    import_lerobot(os.path.join(work, "lerobot-made"), os.path.join(work, "made-imported"), progress=False)
    ds = Dataset(os.path.join(work, "made-imported"))
    got = {key: np.concatenate([ds.read_episode(e)[key] for e in range(len(ds))]) for key in ds.schema}
    names = {"obs.front_rgb": "obs/front_rgb", "obs.wrist_rgb": "obs/wrist_rgb", "actions": "actions",
             "obs.state": "obs/state", "rewards": "rewards", "dones": "dones"}
    low = all(got[names[n]].dtype == raw[n].dtype and np.array_equal(got[names[n]], raw[n]) for n in LOW.values())
    diff = max(int(np.abs(got[names[n]].astype(int) - theirs[n].astype(int)).max()) for n in CAMS.values())
    quality = min(psnr(got[names[n]], raw[n]) for n in CAMS.values())
    tasks = [ds.episode(e).metadata["task"] for e in range(len(ds))]
    return [(low, f"import_lerobot of LeRobot's own dataset: low-dim arrays equal the source bit for bit ({low}); keys {sorted(ds.schema)}"),
            (diff <= 2, f"import_lerobot's frames vs LeRobot's own decode: max |diff| = {diff}; PSNR vs the raw frames {quality:.2f} dB"),
            (tasks == [f"task number {e % 2}" for e in range(3)], f"tasks from LeRobot's tasks.parquet: {tasks}")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lerobot-python", default=os.path.join(HERE, ".venv-lerobot", "bin", "python"))
    parser.add_argument("--work", default=None, help="scratch directory (default: a new temporary one)")
    parser.add_argument("--lerobot-side", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.lerobot_side:
        print("RESULT " + json.dumps(lerobot_side(args.lerobot_side)), flush=True)
        return
    work = args.work or tempfile.mkdtemp(prefix="knonik-lerobot-check-")
    here_side(work)
    env = dict(os.environ, HF_HOME=os.path.join(work, "hf"), HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    proc = subprocess.run([args.lerobot_python, __file__, "--lerobot-side", work], capture_output=True, text=True, env=env)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if line is None:
        print(proc.stdout[-3000:], proc.stderr[-5000:], sep="\n")
        raise SystemExit("the LeRobot side failed (above)")
    checks = [tuple(c) for c in json.loads(line[len("RESULT "):])] + import_made(work)
    for ok, text in checks:
        print(f"[{'OK' if ok else 'FAIL'}] {text}")
    print(f"work directory: {work}")
    sys.exit(0 if all(ok for ok, _ in checks) else 1)


if __name__ == "__main__":
    main()
