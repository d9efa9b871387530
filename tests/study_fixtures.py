"""A small but real study directory, built once per test session.

The study runs through :func:`knonik_torchrl.study.runner.run_study` exactly as
``benchmarks/study.py`` does: synthetic LIBERO-layout HDF5 files are staged, converted
to Knonik lossless and lossy, the loader / cache / Zarr ablations run, every cell
trains (two tiny epochs of the cpu-small BC-Transformer) and is evaluated. Only the
simulator is replaced: the post-hoc evaluator loads each checkpoint, runs the policy on
one synthetic observation and scores rollouts by a fixed rule, so the tables have
non-trivial success values. The resolution ablation converts synthetic files at two
sizes (no collection).

Import into a test module: ``from study_fixtures import tiny_study``.
"""

from __future__ import annotations

import importlib.util
import zlib
from pathlib import Path

import pytest
from conftest import make_episode

HAS_ROBOMIMIC = importlib.util.find_spec("robomimic") is not None
TASKS = (0, 1)
SEEDS = (0, 1)


def write_task_file(path: Path, task: int, *, demos: int = 3, size: int = 32,
                    length: int = 24) -> Path:
    from knonik_torchrl.envs.hdf5 import write_demos

    eps = {f"demo_{i}": (make_episode(length + 3 * i, size=size, seed=10 * task + i),
                         {"num_samples": length + 3 * i}) for i in range(demos)}
    return write_demos(path, eps, file_attrs={
        "task_id": task, "task_name": f"synthetic_task_{task}", "suite": "libero_object",
        "language_instruction": f"do synthetic task {task}"})


def stand_in_evaluate(checkpoint, task, *, rollouts, workers, seed, max_steps, progress, **_):
    """The simulator's stand-in: a real checkpoint and policy, a fixed success rule."""
    import torch
    from tensordict import TensorDict

    from knonik_torchrl.trainers import EvalResult, RolloutResult, load_policy

    policy, _ = load_policy(checkpoint)
    cfg = policy.config
    obs = TensorDict({
        **{k: torch.zeros(1, 32, 32, 3, dtype=torch.uint8) for k in cfg.image_keys},
        **{k: torch.zeros(1, d) for k, d in cfg.proprio_keys}}, batch_size=[1])
    policy.reset()
    action = policy.act(obs, task)
    assert action.shape[-1] == cfg.action_dim
    res = EvalResult(task_id=task, workers=workers)
    salt = zlib.crc32(str(checkpoint).encode())  # differs by mode, task and seed
    res.rollouts = [RolloutResult(k, k % 50, (k + salt) % 3 == 0 or (salt >> k) % 5 == 0,
                                  max_steps, 0.0) for k in range(rollouts)]
    return res


def build_tiny_study(base: Path) -> Path:
    """Run the study pipeline on synthetic data into ``base/study`` (once)."""
    from knonik_torchrl.study import Protocol
    from knonik_torchrl.study.ablations import resolution_ablation, write_ablation
    from knonik_torchrl.study.figures import save_figures
    from knonik_torchrl.study.runner import StudyConfig, run_study

    out = base / "study"
    if (out / "tables" / "README.md").is_file() and (out / ".done").is_file():
        return out
    src = base / "source"
    for t in TASKS:
        write_task_file(src / f"synthetic_task_{t}_demo.hdf5", t)
    protocol = Protocol(
        name="test", demos=3, policy="cpu-small", epochs=2, steps_per_epoch=1, batch_size=2,
        seq_len=4, eval_every=0, eval_rollouts=0, posthoc_rollouts=6, max_steps=3,
        num_workers=0, num_threads=1, bench_batches=4, resolutions=(16, 32),
        resolution_demos=1,
    )
    modes = ["hdf5" if HAS_ROBOMIMIC else "hdf5-knonik", "lossless", "lossy"]
    cfg = StudyConfig(
        protocol=protocol, modes=modes, tasks=list(TASKS), seeds=list(SEEDS), source=str(src),
        out=str(out), stages=("prepare", "ablations", "train", "eval", "tables"),
        command="tests/study_fixtures.py", evaluate_fn=stand_in_evaluate,
    )
    run_study(cfg)
    res_work = base / "resolution"
    for size in protocol.resolutions:
        write_task_file(res_work / f"res_{size}" / "hdf5" / "task.hdf5", 0, demos=1, size=size)
    write_ablation(cfg.layout.ablation("resolution"), resolution_ablation(
        str(res_work), sizes=protocol.resolutions, demos=1, collect=False))
    from knonik_torchrl.study import write_study_tables

    write_study_tables(out)
    save_figures(out)
    (out / ".done").write_text("ok")
    return out


@pytest.fixture(scope="session")
def tiny_study(tmp_path_factory) -> Path:
    """Path of the session's tiny study directory."""
    return build_tiny_study(tmp_path_factory.getbasetemp() / "tiny_study")
