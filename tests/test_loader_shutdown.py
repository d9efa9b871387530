"""Closing a loader whose DataLoader workers (spawn-started) still have batches in flight.

Both tests run in a subprocess started like ``benchmarks/bench_loader.py``'s workers: with
``torchrl`` imported (it makes ``spawn`` the start method), and check that the process
exits 0 without a worker dying of SIGABRT (``terminate called without an active
exception``, ``DataLoader worker ... killed by signal: Aborted``).
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap

import pytest

HAS_ROBOMIMIC = importlib.util.find_spec("robomimic") is not None
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A batch whose pickling runs a torch op (which releases the GIL): while a worker's queue
# feeder thread is inside it, a worker told to exit runs interpreter finalisation, and the
# feeder's next GIL take inside torch's C++ aborts the worker. Without the drain in
# stop_dataloader_workers this script's workers die of SIGABRT on every run measured
# (4 of 4 on 2 busy cores); with it, never.
BUSY_PICKLE = """
import sys
import time

import torch
import torch.utils.data


class Busy:
    def __reduce__(self):
        a = torch.ones(1000, 1000)
        for _ in range(3):
            a = a @ a / 1000.0
        return (Busy, ())


class Items(torch.utils.data.Dataset):
    def __len__(self):
        return 64

    def __getitem__(self, i):
        time.sleep(0.2)  # the workers are busy when the loader is stopped
        return (torch.zeros(8), Busy())


def first(batch):
    return batch[0]


if __name__ == "__main__":
    import torch.multiprocessing as mp

    from knonik_torchrl.loaders.base import stop_dataloader_workers  # not in the workers

    mp.set_start_method("spawn")
    loader = torch.utils.data.DataLoader(
        Items(), batch_size=1, num_workers=1, persistent_workers=True, collate_fn=first
    )
    it = iter(loader)
    next(it)
    drained = stop_dataloader_workers(it)
    print("drained", drained, "exitcodes", [w.exitcode for w in it._workers], flush=True)
"""

ROBOMIMIC_CLOSE = """
import sys

import h5py
import numpy as np


def write(path):
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        for i in range(2):
            n = 30
            g = f.create_group(f"data/demo_{i}")
            g.attrs["num_samples"] = n
            g["actions"] = rng.normal(size=(n, 7))
            for cam in ("agentview_rgb", "eye_in_hand_rgb"):
                g[f"obs/{cam}"] = rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)
            g["obs/gripper_states"] = rng.normal(size=(n, 2))
            g["obs/joint_states"] = rng.normal(size=(n, 7))


if __name__ == "__main__":
    import torchrl  # noqa: F401  (sets the start method to spawn, as in bench_loader)

    from knonik_torchrl.loaders import make_loader

    write(sys.argv[1])
    loader = make_loader("robomimic-hdf5", sys.argv[1], batch_size=8, seq_len=5, num_workers=2)
    it = iter(loader)
    for _ in range(2):
        next(it)
    loader.close()  # right after a batch, while the workers prefetch the next ones
    print("closed", flush=True)
"""


def run_script(tmp_path, source, *args):
    script = tmp_path / "script.py"
    script.write_text(textwrap.dedent(source))
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, str(script), *map(str, args)], capture_output=True, text=True,
        timeout=120, cwd=tmp_path, env=env,
    )  # fmt: skip


def assert_clean(proc):
    output = proc.stdout + proc.stderr
    assert "terminate called" not in output, output[-3000:]
    assert "killed by signal" not in output, output[-3000:]
    assert proc.returncode == 0, output[-3000:]


def test_stop_dataloader_workers_receives_the_batches_in_flight_first(tmp_path):
    proc = run_script(tmp_path, BUSY_PICKLE)
    assert_clean(proc)
    words = proc.stdout.split()
    assert int(words[words.index("drained") + 1]) >= 1  # batches were in flight
    assert proc.stdout.strip().endswith("exitcodes [0]")


@pytest.mark.skipif(not HAS_ROBOMIMIC, reason="robomimic is not installed "
                    "(pip install --no-deps robomimic==0.3.0 termcolor)")
def test_robomimic_loader_closes_cleanly_with_spawned_workers(tmp_path):
    proc = run_script(tmp_path, ROBOMIMIC_CLOSE, tmp_path / "task.hdf5")
    assert_clean(proc)
    assert proc.stdout.strip().endswith("closed")
