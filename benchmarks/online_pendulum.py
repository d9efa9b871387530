"""Online collection straight into the compressed format, then a TorchRL loss trained from it.

A TorchRL ``Collector`` with a random policy over ``GymEnv("Pendulum-v1", from_pixels=True,
pixels_only=False)`` (500 x 500 RGB frames, 200-step episodes) writes into a replay buffer,
once per storage, from the same seed and the same random actions:

- ``LazyMemmapStorage``: TorchRL's raw memory-mapped storage (the baseline);
- ``KnonikStorage(writable=True)`` with the ``lossless-fast`` and ``lossy-fast`` presets (one
  x264 ``veryfast`` candidate per camera, for online writers; ``--presets`` picks others):
  unfinished trajectories staged, each finished one encoded in a background thread and
  committed.

Both store every key the collector produces, ``pixels`` and ``("next", "pixels")`` alike.

Reported per arm: collector frames/s (the ``for batch in collector: rb.extend(batch)``
loop), the time ``flush()`` then needs to commit what is still encoding, frames/s with it,
bytes on disk, bytes per frame, and (Knonik) whether the stored frames are bit-exact
or their PSNR against the memmap copy. Then a DDPG loss
(``torchrl.objectives.DDPGLoss``, small MLPs on the 3-D state) trains from the last
preset's Knonik storage through ``TensorDictReplayBuffer`` + ``KnonikWindowSampler`` (state keys
only: no frame is decoded), and its loss curve is recorded.

Usage (run alone on the machine)::

    python benchmarks/online_pendulum.py                 # 1000 frames per arm
    python benchmarks/online_pendulum.py --quick         # 200 frames, a few train steps

Writes ``benchmarks/results/online_pendulum.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

STATE_KEYS = [
    "observation",
    "action",
    "next/observation",
    "next/reward",
    "next/done",
    "next/terminated",
]


def _env(seed: int) -> Any:
    from torchrl.envs import GymEnv

    env = GymEnv("Pendulum-v1", from_pixels=True, pixels_only=False)
    env.set_seed(seed)
    return env


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def collect(
    arm: str, root: Path, frames: int, per_batch: int, seed: int
) -> tuple[dict[str, Any], np.ndarray | None]:
    """One arm: collect ``frames`` into a fresh storage; time the loop and the flush."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
    from torchrl.envs.utils import RandomPolicy

    from knonik_torchrl.storages import KnonikStorage

    path = root / arm
    env = _env(seed)
    torch.manual_seed(seed)
    if arm == "memmap":  # the collector rounds total_frames up to whole batches
        size = -(-frames // per_batch) * per_batch
        storage: Any = LazyMemmapStorage(size, scratch_dir=path)
    else:
        storage = KnonikStorage(path, writable=True, preset=arm, cache="ram")
    rb = TensorDictReplayBuffer(storage=storage, batch_size=32)
    collector = Collector(
        env, RandomPolicy(env.action_spec), frames_per_batch=per_batch, total_frames=frames
    )
    t0 = time.perf_counter()
    for batch in collector:
        rb.extend(batch)
    loop_s = time.perf_counter() - t0
    collector.shutdown()
    t1 = time.perf_counter()
    if arm != "memmap":
        storage.flush()
    flush_s = time.perf_counter() - t1
    row = {
        "frames": frames,
        "loop_s": loop_s,
        "frames_per_s": frames / loop_s,
        "flush_s": flush_s,
        "frames_per_s_with_flush": frames / (loop_s + flush_s),
    }
    pixels = None
    if arm == "memmap":
        pixels = storage[: len(storage)]["pixels"].numpy().copy()
    else:
        row["episodes"] = storage.episode_lengths.tolist()
        row["staged_steps"] = storage.staged_steps
        storage.close()
    row["bytes_on_disk"] = _du(path)
    row["bytes_per_frame"] = row["bytes_on_disk"] / frames
    if arm != "memmap":  # committed episodes vs the raw steps still staged
        staged = _du(path / "staging") if (path / "staging").exists() else 0
        row["bytes_staged"] = staged
        row["bytes_committed"] = row["bytes_on_disk"] - staged
        committed = sum(row["episodes"])
        row["bytes_per_committed_frame"] = row["bytes_committed"] / max(committed, 1)
    return row, pixels


def compare_frames(root: Path, arm: str, raw: np.ndarray) -> dict[str, Any]:
    """The committed frames of ``arm`` against the memmap copy (same seed, same actions)."""
    from knonik_torchrl.storages import KnonikStorage

    stored = KnonikStorage(root / arm, keys=["pixels"], cache="ram")
    n = len(stored)
    got = stored[torch.arange(n)]["pixels"].numpy()
    stored.close()
    mse = float(((got.astype(np.float64) - raw[:n].astype(np.float64)) ** 2).mean())
    return {
        "compared_frames": int(n),
        "bit_exact": bool(np.array_equal(got, raw[:n])),
        "psnr_db": float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse)),
    }


def train_ddpg(root: Path, arm: str, steps: int, batch_size: int, seed: int) -> dict[str, Any]:
    """DDPG from the Knonik storage of ``arm``, state keys only."""
    from tensordict.nn import TensorDictModule
    from torchrl.data import TensorDictReplayBuffer
    from torchrl.modules import MLP, ValueOperator
    from torchrl.objectives import DDPGLoss, SoftUpdate

    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

    torch.manual_seed(seed)
    storage = KnonikStorage(root / arm, keys=STATE_KEYS, cache="ram")
    rb = TensorDictReplayBuffer(
        storage=storage, sampler=KnonikWindowSampler(1, seed=seed), batch_size=batch_size
    )
    actor_net = torch.nn.Sequential(MLP(in_features=3, out_features=1, num_cells=[64, 64]),
                                    torch.nn.Tanh())  # fmt: skip
    actor = TensorDictModule(actor_net, in_keys=["observation"], out_keys=["action"])
    critic = ValueOperator(
        MLP(in_features=4, out_features=1, num_cells=[64, 64]), in_keys=["observation", "action"]
    )
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, eps=0.995)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    curve, fetch = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        batch = rb.sample()[:, 0]  # windows of one step -> [B]
        batch["action"] = batch["action"] / 2.0  # Pendulum's torque range is [-2, 2]
        fetch.append(time.perf_counter() - t0)
        out = loss(batch)
        total = out["loss_actor"] + out["loss_value"]
        optim.zero_grad()
        total.backward()
        optim.step()
        updater.step()
        curve.append([out["loss_actor"].item(), out["loss_value"].item()])
    storage.close()
    tail = max(1, steps // 10)
    return {
        "storage": arm,
        "steps": steps,
        "batch_size": batch_size,
        "loss_value_first": float(np.mean([c[1] for c in curve[:tail]])),
        "loss_value_last": float(np.mean([c[1] for c in curve[-tail:]])),
        "loss_actor_last": float(np.mean([c[0] for c in curve[-tail:]])),
        "batch_fetch_ms_mean": 1e3 * float(np.mean(fetch)),
        "curve_every_10": curve[::10],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--per-batch", type=int, default=64)
    parser.add_argument("--train-steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--presets", default="lossless-fast,lossy-fast")
    parser.add_argument("--quick", action="store_true", help="200 frames, 20 train steps")
    parser.add_argument("--work", default=None, help="scratch directory (default: a temp dir)")
    parser.add_argument("--out", default="benchmarks/results/online_pendulum.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.frames, args.train_steps = 200, 20
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    torch.set_num_threads(1)

    from knonik_torchrl.machine import describe_machine

    root = Path(args.work or tempfile.mkdtemp(prefix="knonik-online-"))
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    arms = {}
    arms["memmap"], raw = collect("memmap", root, args.frames, args.per_batch, args.seed)
    assert raw is not None
    presets = args.presets.split(",")
    for arm in presets:
        arms[arm], _ = collect(arm, root, args.frames, args.per_batch, args.seed)
        arms[arm].update(compare_frames(root, arm, raw))
    base = arms["memmap"]
    for row in arms.values():
        row["frames_per_s_vs_memmap"] = row["frames_per_s"] / base["frames_per_s"]
        row["size_ratio_vs_memmap"] = base["bytes_on_disk"] / row["bytes_on_disk"]
        if "bytes_per_committed_frame" in row:  # episodes alone, per frame
            row["episode_ratio_vs_memmap"] = (
                base["bytes_per_frame"] / row["bytes_per_committed_frame"]
            )
    training = train_ddpg(root, presets[-1], args.train_steps, args.batch_size, args.seed)
    print(f"{'storage':<14} {'frames/s':>9} {'vs memmap':>9} {'flush s':>8} {'MB on disk':>11} "
          f"{'x smaller':>9} {'episodes x':>10} {'frames':>14}")  # fmt: skip
    for arm, r in arms.items():
        check = ""
        if "bit_exact" in r:
            check = "bit-exact" if r["bit_exact"] else f"{r['psnr_db']:.1f} dB"
        print(f"{arm:<14} {r['frames_per_s']:>9.1f} {r['frames_per_s_vs_memmap']:>9.2f} "
              f"{r['flush_s']:>8.2f} {r['bytes_on_disk'] / 1e6:>11.1f} "
              f"{r['size_ratio_vs_memmap']:>9.1f} {r.get('episode_ratio_vs_memmap', 1.0):>10.1f} "
              f"{check:>14}")  # fmt: skip
    print(f"DDPG from the {presets[-1]} storage: value loss {training['loss_value_first']:.3f} -> "
          f"{training['loss_value_last']:.3f} over {training['steps']} steps, batch fetch "
          f"{training['batch_fetch_ms_mean']:.2f} ms")  # fmt: skip
    result = {
        "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
        "machine": describe_machine(),
        "env": "GymEnv('Pendulum-v1', from_pixels=True, pixels_only=False), RandomPolicy",
        "frames_per_batch": args.per_batch,
        "arms": arms,
        "ddpg": training,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1, default=str))
    if args.work is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
