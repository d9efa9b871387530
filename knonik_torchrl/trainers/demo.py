"""``knonik demo``: the whole pipeline on a small default, end to end, with a comparison table.

1. collect scripted demonstrations for 2 LIBERO-Object tasks in the simulator (HDF5);
2. convert them to Knonik ``lossless`` and ``lossy`` datasets;
3. train ``cpu-small`` briefly on the first task with each loader (robomimic HDF5,
   TorchRL memmap, Knonik lossless, Knonik lossy), same seed and sampler settings;
4. evaluate a few rollouts of each policy;
5. print and save a table: size, throughput, time to first batch, batch fetch over all
   steps, over the first epoch (cold: each episode read and decoded for the first time)
   and over the later epochs (warm: the steady state), inter-step gap, data wait,
   success; a legend line under it says what each column covers.

Every stage resumes: a rerun skips collected demos, converted episodes and finished
training runs.
"""

from __future__ import annotations

import importlib.util
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from knonik_torchrl.trainers.data import LOADER_KINDS
from knonik_torchrl.trainers.summary import format_table

__all__ = ["DemoConfig", "demo_legend", "demo_row", "format_demo_table", "run_demo"]


@dataclass
class DemoConfig:
    """Sizes of the demo (the defaults finish in well under 20 minutes on 2 cores).

    Args:
        out: output folder (``hdf5/``, ``lossless/``, ``lossy/``, ``runs/``, ``summary.*``).
        tasks: LIBERO-Object task ids to collect; the first is trained and evaluated.
        demos: scripted demonstrations per task.
        epochs / steps_per_epoch: training length per loader.
        rollouts / max_steps: evaluation per trained policy.
        workers: simulator processes for collection and evaluation.
        seed: one seed for everything.
        loaders: which loaders to compare.
    """

    out: str = "runs/demo"
    tasks: Sequence[int] = (0, 1)
    demos: int = 3
    epochs: int = 2
    steps_per_epoch: int = 12
    rollouts: int = 2
    max_steps: int = 150
    workers: int = 2
    seed: int = 0
    loaders: Sequence[str] = LOADER_KINDS
    policy: str = "cpu-small"
    progress: bool = True
    extra: dict[str, Any] = field(default_factory=dict)


def _say(step: int, total: int, text: str) -> None:
    print(f"[demo {step}/{total}] {text}", flush=True)


def _mb(n: int | None) -> str:
    return "-" if not n else f"{n / 1e6:.1f} MB"


def _ms(x: float | None) -> str:
    return "-" if x is None or x != x else f"{1000 * x:.1f}"


def _fetch(m: dict[str, Any], key: str) -> str:
    """``mean/p99`` in ms of the distribution ``m[key]`` (``-`` where a run lacks it)."""
    d = m.get(key) or {}
    return f"{_ms(d.get('mean'))}/{_ms(d.get('p99'))}"


def demo_row(name: str, m: dict[str, Any], ev: dict[str, Any]) -> dict[str, str]:
    """The table row of one loader: its run's ``metrics.json`` and its ``eval.json``.

    The fetch columns are ``mean/p99`` in ms over every step (``batch_fetch_s``), the
    first epoch (``batch_fetch_cold_s``) and the later epochs (``batch_fetch_warm_s``);
    a run trained before the split was recorded shows ``-/-`` in the last two.
    """
    lo, hi = ev["wilson95"]
    return {
        "loader": name,
        "dataset": _mb(m["dataset_bytes"]),
        "ratio": f"{m['compression_ratio']:.1f}x" if m.get("compression_ratio") else "-",
        "samples/s": f"{m['throughput_samples_per_s']:.1f}",
        "first batch s": f"{m['time_to_first_batch_s']:.2f}"
                         if m.get("time_to_first_batch_s") is not None else "-",
        "fetch ms all": _fetch(m, "batch_fetch_s"),
        "fetch ms cold": _fetch(m, "batch_fetch_cold_s"),
        "fetch ms warm": _fetch(m, "batch_fetch_warm_s"),
        "gap ms": _ms(m["inter_step_gap_s"]["mean"]),
        "data wait": f"{100 * m['data_wait_fraction']:.2f}%",
        "loss": f"{m['loss_curve'][0]['loss']:.2f}->{m['final_loss']:.2f}",
        "success": f"{ev['successes']}/{ev['rollouts']} [{100 * lo:.0f}-{100 * hi:.0f}%]",
    }


def demo_legend(steps_per_epoch: int, epochs: int) -> str:
    """The line under the table: what each timing column covers.

    Examples:
        >>> print(demo_legend(12, 2))  # doctest: +NORMALIZE_WHITESPACE
        fetch ms = batch fetch mean/p99 over all 24 steps, the cold 12 of epoch 1 (each
        episode read and decoded for the first time, loader start-up) and the warm 12 of
        epoch 2 (the steady state); first batch s = opening the data to the first batch;
        samples/s, gap and data wait cover all steps.
        >>> demo_legend(12, 1).split("; ")[0].split(") and ")[1]
        'no warm step'
    """
    warm = steps_per_epoch * max(epochs - 1, 0)
    later = "epoch 2" if epochs == 2 else f"epochs 2-{epochs}"
    steady = f"the warm {warm} of {later} (the steady state)" if warm else "no warm step"
    return (
        f"fetch ms = batch fetch mean/p99 over all {steps_per_epoch + warm} steps, the cold "
        f"{steps_per_epoch} of epoch 1 (each episode read and decoded for the first time, "
        f"loader start-up) and {steady}; "
        "first batch s = opening the data to the first batch; samples/s, gap and data wait "
        "cover all steps."
    )


def format_demo_table(rows: list[dict[str, str]], legend: str) -> str:
    """The demo's table (the columns of its first row) with ``legend`` on a line under it."""
    return format_table(rows, list(rows[0]) if rows else []) + "\n" + legend


def run_demo(config: DemoConfig) -> list[dict[str, Any]]:
    """Run the demo pipeline; returns the table rows (also in ``OUT/summary.json``)."""
    from knonik_torchrl.envs import collect_libero
    from knonik_torchrl.envs.convert import convert
    from knonik_torchrl.trainers.evaluate import evaluate
    from knonik_torchrl.trainers.offline import TrainConfig, train

    t0 = time.perf_counter()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = list(config.tasks)
    task = tasks[0]
    total = 5

    _say(1, total, f"collecting {config.demos} scripted demos for tasks {tasks} in LIBERO")
    report = collect_libero(
        tasks, config.demos, out / "hdf5", workers=config.workers, seed=config.seed,
        progress=config.progress,
    )
    print(report.summary(), flush=True)

    _say(2, total, "converting to Knonik lossless and lossy")
    for preset in ("lossless", "lossy"):
        rep = convert(out / "hdf5", out / preset, preset=preset, workers=config.workers,
                      progress=config.progress)
        print(f"{preset}: {rep.summary()}", flush=True)

    runs: list[tuple[str, str, Path]] = []
    for kind in config.loaders:
        if kind == "robomimic-hdf5" and importlib.util.find_spec("robomimic") is None:
            print("skipping robomimic-hdf5: robomimic is not installed "
                  "(pip install --no-deps robomimic==0.3.0 termcolor)", flush=True)
            continue
        if kind == "knonik":
            runs += [("knonik lossless", kind, out / "lossless"),
                     ("knonik lossy", kind, out / "lossy")]
        else:
            runs.append((f"{kind} (HDF5)", kind, out / "hdf5"))

    _say(3, total, f"training {config.policy} on task {task} with {len(runs)} loaders "
         f"({config.epochs} epochs x {config.steps_per_epoch} steps each)")
    results: list[tuple[str, Path, dict[str, Any]]] = []
    for name, kind, data in runs:
        run_dir = out / "runs" / name.split(" (")[0].replace(" ", "-")
        done = run_dir / "metrics.json"
        if done.is_file() and json.loads(done.read_text()).get("complete"):
            metrics = json.loads(done.read_text())
            print(f"  {name}: already trained ({run_dir})", flush=True)
        else:
            print(f"  {name}: training -> {run_dir}", flush=True)
            metrics = train(TrainConfig(
                data=str(data), task=task, out=str(run_dir), policy=config.policy,
                seed=config.seed, loader=kind, epochs=config.epochs,
                steps_per_epoch=config.steps_per_epoch, progress=config.progress,
            ))
        results.append((name, run_dir, metrics))

    _say(4, total, f"evaluating {config.rollouts} rollouts per policy (max {config.max_steps} "
         "steps, from LIBERO's fixed init states)")
    rows: list[dict[str, str]] = []
    for name, run_dir, m in results:
        ev_path = run_dir / "eval.json"
        if ev_path.is_file():
            ev = json.loads(ev_path.read_text())
        else:
            ev = evaluate(
                run_dir / "best.pt", task, rollouts=config.rollouts, workers=config.workers,
                seed=config.seed, max_steps=config.max_steps, out=ev_path,
                progress=config.progress,
            ).to_dict()
        rows.append(demo_row(name, m, ev))

    _say(5, total, f"done in {time.perf_counter() - t0:.0f} s")
    legend = demo_legend(config.steps_per_epoch, config.epochs)
    table = format_demo_table(rows, legend)
    print(table, flush=True)
    (out / "summary.md").write_text(table + "\n")
    (out / "summary.json").write_text(json.dumps(
        {"config": {**asdict(config), "tasks": tasks, "loaders": list(config.loaders)},
         "rows": rows, "legend": legend, "wall_time_s": time.perf_counter() - t0}, indent=2))
    return rows
