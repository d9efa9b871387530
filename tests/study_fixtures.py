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
import warnings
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
    from knonik_torchrl.trainers import InstructionWarning

    # the synthetic files carry their own instruction, not LIBERO's for the task id (the
    # trainer says so where LIBERO is installed; tests/test_trainers_checks.py checks it)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InstructionWarning)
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


#: Bytes on disk of each dataset in :func:`write_synthetic_study` (roughly the cpu study's).
SYNTHETIC_FOOTPRINTS = {"hdf5": 510_000_000, "lossless": 71_000_000, "lossy": 10_500_000,
                        "ultra": 3_600_000}


def _posthoc(task, latest, best, *, max_steps=280):
    """``posthoc.json`` as :func:`knonik_torchrl.study.runner.posthoc_eval` writes it."""
    from knonik_torchrl.trainers import EvalResult, RolloutResult

    def result(k, n):
        res = EvalResult(task_id=task, workers=2, wall_time_s=1.0)
        res.rollouts = [RolloutResult(i, i % 50, i < k, 120 if i < k else max_steps, 0.1)
                        for i in range(n)]
        return res.to_dict()

    same = best is None
    out = {"rollouts": latest[1], "max_steps": max_steps, "same_checkpoint": same,
           "epochs": {"best": 19 if same else 9, "latest": 19}, "latest": result(*latest)}
    out["best"] = out["latest"] if same else result(*best)
    return out


def write_synthetic_study(root, cells, *, modes, tasks=(0, 1, 2), seeds=(0,),
                          footprints=SYNTHETIC_FOOTPRINTS):
    """A study directory in the layout ``benchmarks/study.py`` writes, with chosen results.

    Args:
        root: the study directory (created).
        cells: ``{(mode, task, seed): spec}``; a spec is ``(k, n)`` (complete, evaluated,
            no online evaluation: best = final), ``{"latest": (k, n), "best": (k, n)}``
            (another checkpoint picked as best), ``"training"`` (``metrics.json`` not
            complete), ``"not evaluated"`` (complete, no ``posthoc.json``) or
            ``"half-written"`` (``posthoc.json`` cut short). Cells not listed are not run.
        modes / tasks / seeds: the study's matrix (``study.json``).
        footprints: ``{format: bytes}`` for ``datasets.json`` (a missing format: none).
    """
    import json

    from knonik_torchrl.study import MODES, StudyLayout
    from knonik_torchrl.trainers import METRIC_FIELDS

    layout = StudyLayout(root)
    layout.path.mkdir(parents=True, exist_ok=True)
    mode_formats = {m: MODES[m].format for m in modes}
    layout.study_json.write_text(json.dumps({
        "scale": "cpu", "modes": list(modes), "mode_formats": mode_formats,
        "tasks": list(tasks), "seeds": list(seeds), "command": "synthetic"}))
    formats = {f: {"format": f, "bytes": b, "raw_bytes": 1_700_000_000, "episodes": 60}
               for f, b in footprints.items()}
    layout.datasets_json.write_text(json.dumps({"formats": formats, "modes": mode_formats}))
    for (mode, task, seed), spec in cells.items():
        run = layout.run_dir(mode, task, seed)
        run.mkdir(parents=True, exist_ok=True)
        metrics = dict.fromkeys(METRIC_FIELDS)
        metrics.update(complete=spec != "training", epochs=20, final_loss=-1.5 - task,
                       throughput_samples_per_s=50.0 + task, mean_epoch_time_s=60.0,
                       batch_fetch_s={"mean": 0.01, "p99": 0.05}, compute_utilisation=0.9,
                       data_wait_fraction=0.1, peak_rss_bytes=2_000_000_000,
                       hardware={"mean_cpu_pct": 95.0}, success_curve=[],
                       epochs_to_pct_of_peak=dict.fromkeys(("50", "70", "90", "95")),
                       loss_curve=[{"epoch": e, "loss": 1.0 - 0.1 * e, "lr": 1e-3}
                                   for e in range(20)],
                       utilisation_label="computed compute-device (CPU) utilisation "
                                         "step/(step+gap); no GPU")
        (run / "metrics.json").write_text(json.dumps(metrics))
        if spec in ("training", "not evaluated"):
            continue
        if spec == "half-written":
            (run / "posthoc.json").write_text('{"rollouts": 20, "latest": {"succ')
            continue
        latest, best = (spec["latest"], spec["best"]) if isinstance(spec, dict) else (spec, None)
        (run / "posthoc.json").write_text(json.dumps(_posthoc(task, latest, best)))
    return layout.path
