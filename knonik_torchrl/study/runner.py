"""The study matrix: prepare each format once, train every task x seed x mode, evaluate.

Resumable at every level: a converted dataset is extended, not rebuilt; a cell whose
``metrics.json`` says ``complete`` is skipped (an interrupted one resumes from its
``latest.pt``); a cell with ``posthoc.json`` is not evaluated again; an ablation whose
JSON exists is not rerun. ``benchmarks/study.py`` is the command-line driver.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from knonik_torchrl.format.io import write_atomic
from knonik_torchrl.study.protocol import MODES, Protocol, StudyLayout
from knonik_torchrl.study.results import read_json

__all__ = ["StudyConfig", "run_study", "prepare_datasets", "run_cell", "posthoc_eval",
           "run_ablations", "task_files", "STAGES"]

STAGES = ("prepare", "train", "eval", "ablations", "resolution", "tables", "figures")


def _log(msg: str) -> None:
    print(f"[study {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _write_json(path: Path, obj: Any) -> None:
    write_atomic(path, json.dumps(obj, indent=1, default=str).encode("utf-8"))


@dataclass
class StudyConfig:
    """One study: its protocol, the matrix, the data and where the outputs go.

    Args:
        protocol: the scale (:func:`~knonik_torchrl.study.get_protocol`).
        modes: names of :data:`~knonik_torchrl.study.MODES`.
        tasks / seeds: the matrix.
        source: directory of LIBERO HDF5 files, one per task (``knonik collect-libero``).
        out: study directory (light outputs; committed).
        work: heavy outputs (converted datasets, caches); default ``<out>/work``.
        stages: which of :data:`STAGES` to run.
        command: the command line, recorded in ``study.json``.
        convert_workers: processes for ``knonik convert``.
        progress: progress bars in training and evaluation.
        evaluate_fn: the post-hoc evaluator, ``fn(checkpoint, task, *, rollouts, workers,
            seed, max_steps, progress) -> EvalResult`` (default
            :func:`knonik_torchrl.trainers.evaluate`, the LIBERO simulator).
    """

    protocol: Protocol
    modes: list[str]
    tasks: list[int]
    seeds: list[int]
    source: str
    out: str
    work: str | None = None
    stages: Sequence[str] = STAGES
    command: str = ""
    convert_workers: int = 1
    progress: bool = False
    evaluate_fn: Callable[..., Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def layout(self) -> StudyLayout:
        return StudyLayout(self.out, self.work)


def task_files(source: str | os.PathLike[str], tasks: Sequence[int]) -> dict[int, Path]:
    """``{task_id: HDF5 file}`` of a collector output directory (by the files' ``task_id``)."""
    import h5py

    from knonik_torchrl.envs.hdf5 import iter_hdf5_files

    found: dict[int, Path] = {}
    for f in iter_hdf5_files(source):
        with h5py.File(f, "r") as h:
            tid = h["data"].attrs.get("task_id")
        if tid is not None and int(tid) in tasks:
            found[int(tid)] = Path(f)
    missing = [t for t in tasks if t not in found]
    if missing:
        raise FileNotFoundError(
            f"{source}: no HDF5 file for task(s) {missing}; collect them with `knonik "
            f"collect-libero --tasks {','.join(map(str, missing))} --out {source}`"
        )
    return found


def _machine() -> dict[str, Any]:
    from knonik_torchrl.machine import describe_machine

    return describe_machine()


def _stage_demos(cfg: StudyConfig, files: dict[int, Path]) -> dict[int, Path]:
    """The first ``protocol.demos`` demos of each task file, as the study's HDF5 source."""
    import h5py

    dst_dir = cfg.layout.dataset_dir("hdf5")
    dst_dir.mkdir(parents=True, exist_ok=True)
    out: dict[int, Path] = {}
    for task, src in sorted(files.items()):
        dst = dst_dir / src.name
        out[task] = dst
        with h5py.File(src, "r") as f:
            demos = sorted((d for d in f["data"] if d.startswith("demo_")),
                           key=lambda d: int(d.split("_")[1]))
        if len(demos) <= cfg.protocol.demos:
            if not dst.exists():
                try:
                    os.symlink(os.path.abspath(src), dst)
                except OSError:
                    import shutil

                    shutil.copy2(src, dst)
            continue
        if dst.exists():
            continue
        tmp = dst.with_name(dst.name + ".tmp")
        with h5py.File(src, "r") as f, h5py.File(tmp, "w") as g:
            data = g.create_group("data")
            for k, v in f["data"].attrs.items():
                data.attrs[k] = v
            for d in demos[: cfg.protocol.demos]:
                f.copy(f"data/{d}", data, name=d)
            data.attrs["num_demos"] = cfg.protocol.demos
        os.replace(tmp, dst)
    return out


def prepare_datasets(cfg: StudyConfig) -> dict[str, Any]:
    """Stage the HDF5 source, convert it once per Knonik preset, record footprints."""
    from knonik_torchrl.envs.convert import convert
    from knonik_torchrl.study.footprint import hdf5_footprint, knonik_footprint

    layout = cfg.layout
    files = _stage_demos(cfg, task_files(cfg.source, cfg.tasks))
    formats: dict[str, Any] = {"hdf5": hdf5_footprint([str(files[t]) for t in sorted(files)])}
    presets = sorted({MODES[m].format for m in cfg.modes} - {"hdf5"})
    if "ablations" in cfg.stages:
        presets = sorted(set(presets) | {"lossless"})  # the format-vs-loader control
    before = {}
    if layout.datasets_json.exists():
        before = json.loads(layout.datasets_json.read_text()).get("formats", {})
    for preset in presets:
        dst = layout.dataset_dir(preset)
        t0 = time.perf_counter()
        converted = 0
        for task in sorted(files):  # one file at a time: convert appends and resumes
            rep = convert(files[task], dst, preset=preset, workers=cfg.convert_workers,
                          progress=cfg.progress)
            if rep.episodes:
                converted += rep.episodes
                _log(f"convert {preset} task {task}: {rep.summary().splitlines()[0]}")
        formats[preset] = knonik_footprint(dst)
        seconds = time.perf_counter() - t0
        if not converted:  # all resumed: keep the time of the run that converted them
            seconds = before.get(preset, {}).get("convert_s_last_run", seconds)
        formats[preset]["convert_s_last_run"] = seconds
    info = {"formats": formats, "task_files": {str(t): str(p) for t, p in files.items()},
            "modes": {m: MODES[m].format for m in cfg.modes}}
    _write_json(layout.datasets_json, info)
    return info


def _instruction(file: Path) -> str | None:
    import h5py

    with h5py.File(file, "r") as f:
        v = f["data"].attrs.get("language_instruction")
    return v.decode() if isinstance(v, bytes) else (None if v is None else str(v))


def _source_of(cfg: StudyConfig, mode: str, task: int, info: dict[str, Any]) -> str:
    m = MODES[mode]
    if m.format == "hdf5":
        return info["task_files"][str(task)]
    return str(cfg.layout.dataset_dir(m.format))


def _obs_keys(policy: str) -> tuple[str, ...]:
    from knonik_torchrl.policies import get_policy_config

    pc = get_policy_config(policy)
    return (*pc.image_keys, *(k for k, _ in pc.proprio_keys))


def run_cell(cfg: StudyConfig, mode: str, task: int, seed: int, info: dict[str, Any]) -> bool:
    """Train one cell (skipped when complete; resumed from ``latest.pt`` when interrupted)."""
    from knonik_torchrl.study.data import open_mode_data
    from knonik_torchrl.trainers import TrainConfig, train

    p = cfg.protocol
    run_dir = cfg.layout.run_dir(mode, task, seed)
    metrics = read_json(run_dir / "metrics.json")
    if isinstance(metrics, dict) and metrics.get("complete"):
        return False
    resume = run_dir / "latest.pt"
    resume_ok = resume.is_file() and isinstance(metrics, dict)
    if not resume_ok and run_dir.exists():
        for f in ("history.jsonl", "hardware.jsonl"):
            (run_dir / f).unlink(missing_ok=True)
    source = _source_of(cfg, mode, task, info)
    fmt = MODES[mode].format
    steps = _task_steps(info, task)
    data = open_mode_data(
        MODES[mode].loader, source, task=task, steps=steps,
        footprint=info["formats"].get(fmt, {}), instruction=_instruction(
            Path(info["task_files"][str(task)])),
        batch_size=p.batch_size, seq_len=p.seq_len, obs_keys=_obs_keys(p.policy), seed=seed,
        num_workers=p.num_workers, cache_dir=str(cfg.layout.work_dir / "cache"),
        cache=MODES[mode].cache, max_active_episodes=MODES[mode].max_active_episodes,
    )
    tc = TrainConfig(
        data=source, task=task, out=str(run_dir), policy=p.policy, seed=seed,
        loader=MODES[mode].loader if MODES[mode].loader in ("knonik", "robomimic-hdf5")
        else "knonik", num_workers=p.num_workers if MODES[mode].loader == "robomimic-hdf5" else 0,
        epochs=p.epochs, batch_size=p.batch_size, seq_len=p.seq_len, lr=p.lr,
        steps_per_epoch=p.steps_per_epoch, eval_every=p.eval_every,
        eval_rollouts=p.eval_rollouts, eval_workers=p.eval_workers, eval_max_steps=p.max_steps,
        max_train_time_s=p.max_train_time_s, num_threads=p.num_threads,
        resume=str(resume) if resume_ok else None, progress=cfg.progress,
    )
    _log(f"train {mode} task {task} seed {seed}" + (" (resuming)" if resume_ok else ""))
    t0 = time.perf_counter()
    try:
        m = train(tc, data=data)
    finally:
        close = getattr(data.loader, "close", None)
        if callable(close):
            close()
    _log(f"  done in {time.perf_counter() - t0:.0f} s: loss {m.get('final_loss'):.3f}, "
         f"{m.get('throughput_samples_per_s') or 0:.1f} samples/s")
    return True


def _task_steps(info: dict[str, Any], task: int) -> int:
    import h5py

    with h5py.File(info["task_files"][str(task)], "r") as f:
        return int(sum(f["data"][d]["actions"].shape[0] for d in f["data"]
                       if d.startswith("demo_")))


def posthoc_eval(cfg: StudyConfig, mode: str, task: int, seed: int) -> bool:
    """Evaluate ``latest.pt`` (the final checkpoint: the headline) and ``best.pt``.

    ``best.pt`` is evaluated too only when online evaluation picked another epoch.
    """
    from knonik_torchrl.trainers import evaluate, load_checkpoint

    evaluate = cfg.evaluate_fn or evaluate
    p = cfg.protocol
    run_dir = cfg.layout.run_dir(mode, task, seed)
    out = cfg.layout.posthoc_json(mode, task, seed)
    metrics = read_json(run_dir / "metrics.json")
    if out.is_file() or not (isinstance(metrics, dict) and metrics.get("complete")):
        return False
    if p.posthoc_rollouts <= 0:
        return False
    best, latest = run_dir / "best.pt", run_dir / "latest.pt"
    epochs = {}
    for name, f in (("best", best), ("latest", latest)):
        ck = load_checkpoint(f)
        epochs[name] = int(ck["trainer"]["epoch"])
        del ck
    same = epochs["best"] == epochs["latest"]
    result: dict[str, Any] = {"rollouts": p.posthoc_rollouts, "max_steps": p.max_steps,
                              "same_checkpoint": same, "epochs": epochs}
    _log(f"eval {mode} task {task} seed {seed}: {p.posthoc_rollouts} rollouts x "
         f"{1 if same else 2} checkpoint(s)")
    for name, f in (("latest", latest), ("best", best)):
        if name == "best" and same:
            result["best"] = result["latest"]
            break
        t0 = time.perf_counter()
        res = evaluate(str(f), task, rollouts=p.posthoc_rollouts, workers=p.eval_workers,
                       seed=seed, max_steps=p.max_steps, progress=cfg.progress)
        result[name] = res.to_dict()
        _log(f"  {name} (epoch {epochs[name] + 1}): {res.successes}/{res.n} in "
             f"{time.perf_counter() - t0:.0f} s")
    _write_json(out, result)
    return True


def run_ablations(cfg: StudyConfig, info: dict[str, Any]) -> None:
    """Loader latency + format-vs-loader identity, cache mode, Zarr (each skipped if done)."""
    from knonik_torchrl.study.ablations import (
        cache_ablation,
        loader_ablation,
        write_ablation,
        zarr_ablation,
    )

    p = cfg.protocol
    layout = cfg.layout
    task = cfg.tasks[0]
    keys = _obs_keys(p.policy)
    kw = dict(batches=p.bench_batches, batch_size=p.batch_size, seq_len=p.seq_len,
              obs_keys=keys, seed=0)
    if not layout.ablation("loaders").is_file():
        arms: dict[str, dict[str, Any]] = {}
        for mode in ("hdf5", "hdf5-knonik", "lossless", "lossy"):
            fmt = MODES[mode].format
            if fmt != "hdf5" and fmt not in info["formats"]:
                continue
            arms[mode] = {"loader": MODES[mode].loader, "format": fmt, "task": task,
                          "source": _source_of(cfg, mode, task, info),
                          "num_workers": p.num_workers if MODES[mode].loader == "robomimic-hdf5"
                          else None}
        _log(f"ablation: loaders {list(arms)} on task {task}")
        res = loader_ablation(arms, cache_dir=str(layout.work_dir), **kw)  # type: ignore[arg-type]
        res["task"] = task
        write_ablation(layout.ablation("loaders"), res)
    if not layout.ablation("control_training").is_file() and "lossless" in info["formats"]:
        _log("ablation: control-arm training check (same process)")
        write_ablation(layout.ablation("control_training"), control_training_check(cfg, info))
    if not layout.ablation("cache").is_file():
        _log("ablation: cache mode")
        res = cache_ablation(str(layout.dataset_dir("lossless")), task=task,
                             cache_dir=str(layout.work_dir), **kw)  # type: ignore[arg-type]
        write_ablation(layout.ablation("cache"), res)
    if not layout.ablation("zarr").is_file():
        _log("ablation: zarr v3")
        res = zarr_ablation(str(layout.dataset_dir("lossless")), str(layout.work_dir), task=task,
                            workers=2, knonik_dataset=str(layout.dataset_dir("lossless")),
                            **kw)  # type: ignore[arg-type]
        write_ablation(layout.ablation("zarr"), res)


def control_training_check(cfg: StudyConfig, info: dict[str, Any], *, steps: int = 2) -> dict:
    """Train the control arm and Knonik lossless for ``steps`` steps in this one process.

    Same task, seed, policy and sampler; the per-step losses should agree exactly when
    the batches are bit-identical (comparing runs from different processes also
    compares process state: e.g. a robomimic DataLoader run earlier in a process shifts
    the RNG streams of later runs).
    """
    import dataclasses

    import numpy as np

    sub = dataclasses.replace(
        cfg, protocol=cfg.protocol.replace(epochs=1, steps_per_epoch=steps),
        out=str(cfg.layout.work_dir / "control_check"), work=str(cfg.layout.work_dir))
    import shutil

    shutil.rmtree(sub.out, ignore_errors=True)
    task, seed = cfg.tasks[0], cfg.seeds[0]
    losses = {}
    for mode in ("hdf5-knonik", "lossless"):
        run_cell(sub, mode, task, seed, info)
        with np.load(sub.layout.run_dir(mode, task, seed) / "timings.npz") as z:
            losses[mode] = [float(v) for v in z["loss"]]
    diff = max(abs(a - b) for a, b in zip(losses["hdf5-knonik"], losses["lossless"],
                                          strict=True))
    return {"task": task, "seed": seed, "steps": steps, "losses": losses,
            "max_abs_diff": diff, "identical": diff == 0.0}


def _study_json(cfg: StudyConfig) -> None:
    layout = cfg.layout
    old = read_json(layout.study_json, {}) or {}
    data = {
        "scale": cfg.protocol.name, "protocol": cfg.protocol.to_dict(), "modes": cfg.modes,
        "mode_formats": {m: MODES[m].format for m in cfg.modes},
        "mode_labels": {m: MODES[m].label for m in cfg.modes},
        "tasks": cfg.tasks, "seeds": cfg.seeds, "source": cfg.source,
        "work": str(layout.work_dir), "command": cfg.command or " ".join(sys.argv),
        "machine": _machine(), "started": old.get("started") or time.strftime(
            "%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "history": [*old.get("history", []), {"command": cfg.command, "stages": list(cfg.stages),
                                              "at": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                  time.gmtime())}],
    }
    _write_json(layout.study_json, data)


def run_study(cfg: StudyConfig) -> Path:
    """Run the stages of ``cfg`` and (re)write the tables; returns the tables' README."""
    from knonik_torchrl.study.aggregate import write_study_tables

    layout = cfg.layout
    layout.path.mkdir(parents=True, exist_ok=True)
    _study_json(cfg)
    info = read_json(layout.datasets_json)
    if "prepare" in cfg.stages or info is None:
        _log("prepare datasets")
        info = prepare_datasets(cfg)
    cells = [(m, t, s) for t in cfg.tasks for s in cfg.seeds for m in cfg.modes]
    for mode, task, seed in cells:
        if "train" in cfg.stages:
            run_cell(cfg, mode, task, seed, info)
        if "eval" in cfg.stages:
            posthoc_eval(cfg, mode, task, seed)
        write_study_tables(layout.path)
    if "ablations" in cfg.stages:
        run_ablations(cfg, info)
        write_study_tables(layout.path)
    if "resolution" in cfg.stages and not layout.ablation("resolution").is_file():
        from knonik_torchrl.study.ablations import resolution_ablation, write_ablation

        _log(f"ablation: resolution {cfg.protocol.resolutions}")
        res = resolution_ablation(str(layout.work_dir / "resolution"),
                                  sizes=cfg.protocol.resolutions,
                                  demos=cfg.protocol.resolution_demos, task=cfg.tasks[0])
        write_ablation(layout.ablation("resolution"), res)
    readme = write_study_tables(layout.path)
    if "figures" in cfg.stages:
        from knonik_torchrl.study.figures import save_figures

        save_figures(layout.path)
    _log(f"tables: {readme}")
    return readme
