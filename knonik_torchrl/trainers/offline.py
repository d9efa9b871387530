"""The offline BC trainer: one policy, one task, one loader, and where the wall time goes.

LIBERO's recipe: AdamW (lr 1e-4, betas 0.9/0.999, weight decay 1e-4), cosine
annealing over the epochs down to 1e-5 (per epoch, :func:`cosine_lr`), gradient clipping
at 100, batch 32 of 10-step windows, augmentation on. Every step is timed
(:class:`~knonik_torchrl.metrics.StepTimer`) and a 2 Hz hardware monitor runs
alongside; ``RUN_DIR`` receives ``metrics.json``, ``timings.npz``, ``hardware.jsonl``,
``history.jsonl`` and the ``best.pt`` / ``latest.pt`` checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from knonik_torchrl.metrics import HardwareMonitor, StepTimer
from knonik_torchrl.policies import BCTransformerPolicy, get_policy_config
from knonik_torchrl.trainers.checkpoint import (
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from knonik_torchrl.trainers.data import TrainData, open_training_data, policy_keys
from knonik_torchrl.trainers.report import build_metrics

__all__ = ["TrainConfig", "cosine_lr", "train"]


@dataclass
class TrainConfig:
    """Everything one training run depends on (stored in every checkpoint).

    Args:
        data: dataset path (Knonik dataset or LIBERO HDF5 file/folder).
        task: LIBERO task id (its episodes are trained on; its env is evaluated).
        out: run directory.
        policy: policy config name (``"paper"``, ``"cpu-small"``).
        policy_overrides: :class:`~knonik_torchrl.policies.PolicyConfig` fields to change.
        language: ``"learned"`` task embedding or ``"minilm"`` sentence embedding.
        seed: seeds torch, numpy, python and the sampler.
        loader: ``"knonik"``, ``"robomimic-hdf5"`` or ``"memmap"``.
        loader_kwargs: extra loader options (cache mode, ``max_active_episodes``, ...).
        num_workers: loader worker processes.
        epochs / batch_size / seq_len: LIBERO: 50 / 32 / 10.
        steps_per_epoch: batches per epoch (default: one pass of the loader).
        lr, betas, weight_decay, eta_min, grad_clip: LIBERO's optimizer and schedule.
        eval_every: evaluate every N epochs (0: never; the last epoch is evaluated when
            N > 0); ``eval_rollouts`` rollouts with ``eval_workers`` simulators,
            ``eval_max_steps`` steps each.
        max_train_time_s: stop after the epoch during which this much training time passed.
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``...
        num_threads: torch intra-op threads during the run (``None``: torch's default).
            On a shared, oversubscribed CPU, 1 thread can be several times faster.
        hourly_rate: price of the machine per hour, for the cost estimate.
        resume: checkpoint to continue from (``latest.pt`` of an earlier run).
        progress: progress bars.
    """

    data: str | None = None
    task: int = 0
    out: str = "runs/train"
    policy: str = "cpu-small"
    policy_overrides: dict[str, Any] = field(default_factory=dict)
    language: str = "learned"
    seed: int = 0
    loader: str = "knonik"
    loader_kwargs: dict[str, Any] = field(default_factory=dict)
    num_workers: int | None = None
    epochs: int = 50
    batch_size: int = 32
    seq_len: int = 10
    steps_per_epoch: int | None = None
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-4
    eta_min: float = 1e-5
    grad_clip: float = 100.0
    eval_every: int = 0
    eval_rollouts: int = 20
    eval_workers: int = 1
    eval_max_steps: int = 280
    suite: str = "libero_object"
    max_train_time_s: float | None = None
    device: str = "auto"
    num_threads: int | None = None
    hourly_rate: float = 2.0
    resume: str | None = None
    progress: bool = True

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d


def cosine_lr(epoch: int, epochs: int, base: float, eta_min: float) -> float:
    """LIBERO's schedule, ``CosineAnnealingLR(T_max=epochs, eta_min)`` stepped per epoch.

    In closed form, so a resumed (or extended) run follows the curve of its ``epochs``.

    Examples:
        >>> cosine_lr(0, 50, 1e-4, 1e-5)
        0.0001
        >>> round(cosine_lr(25, 50, 1e-4, 1e-5), 10)
        5.5e-05
    """
    t = max(1, epochs)
    return eta_min + (base - eta_min) * (1 + math.cos(math.pi * epoch / t)) / 2


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _task_instruction(task: int, suite: str) -> str | None:
    try:
        from knonik_torchrl.envs import task_info

        return str(task_info(task, suite=suite)["language_instruction"])
    except Exception:
        return None


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class _Batches:
    """An endless iterator over a loader that restarts finite loaders (epoch-style)."""

    def __init__(self, loader: Any) -> None:
        self.loader = loader
        self._it: Iterator[Any] | None = None

    def __next__(self) -> Any:
        # Loaders draw from torch's global RNG (a DataLoader seeds its workers from it on
        # every new iterator); fork it so the training stream (augmentation, dropout) is the
        # same whichever loader feeds the run.
        with torch.random.fork_rng(devices=[]):
            if self._it is None:
                self._it = iter(self.loader)
            try:
                return next(self._it)
            except StopIteration:
                self._it = iter(self.loader)
                return next(self._it)


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default))
    os.replace(tmp, path)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def train(config: TrainConfig, *, data: TrainData | None = None) -> dict[str, Any]:
    """Train a BC-Transformer on one task and write ``RUN_DIR/metrics.json``.

    Args:
        config: the run.

    Keyword Args:
        data: a ready :class:`TrainData` (e.g. a custom or synthetic loader); by default
            ``config.data`` is opened with ``config.loader``.

    Returns:
        The metrics dict written to ``metrics.json``.
    """
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    device = _device(config.device)
    threads_before = torch.get_num_threads()
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    try:
        return _train(config, data, out, device)
    finally:
        torch.set_num_threads(threads_before)


def _train(
    config: TrainConfig, data: TrainData | None, out: Path, device: torch.device
) -> dict[str, Any]:
    from tqdm.auto import tqdm

    _seed_all(config.seed)

    resume_ckpt = load_checkpoint(config.resume) if config.resume else None
    pcfg = get_policy_config(config.policy).replace(
        **{"language": config.language, "seq_len": config.seq_len, **config.policy_overrides}
    )
    if resume_ckpt is not None:
        from knonik_torchrl.policies import PolicyConfig

        pcfg = PolicyConfig.from_dict(resume_ckpt["policy_config"])

    wall_t0 = time.perf_counter()
    instructions = [""] * pcfg.num_tasks
    known = _task_instruction(config.task, config.suite)
    if known and 0 <= config.task < pcfg.num_tasks:
        instructions[config.task] = known
    # Reseed: looking the instruction up may import the simulator, which draws from the
    # global RNGs the first time only; the initial weights must not depend on that.
    _seed_all(config.seed)
    policy = BCTransformerPolicy(pcfg, instructions=instructions if known else None).to(device)
    # Time to first batch counts from opening the data.
    timer = StepTimer(sync=torch.cuda.synchronize if device.type == "cuda" else None)
    timer.start()
    owns_data = data is None
    if data is None:
        if config.data is None:
            raise ValueError("TrainConfig.data is None: pass a dataset path or data=TrainData(...)")
        data = open_training_data(
            config.loader, config.data, task=config.task, batch_size=config.batch_size,
            seq_len=config.seq_len, seed=config.seed, obs_keys=policy_keys(pcfg),
            num_workers=config.num_workers, suite=config.suite, **config.loader_kwargs,
        )
    if not known and data.instruction and 0 <= config.task < pcfg.num_tasks:
        instructions[config.task] = data.instruction
        policy.instructions = instructions
        policy.task_embedding.set_instructions(instructions)
    optimizer = torch.optim.AdamW(
        policy.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
    )
    if config.steps_per_epoch is not None:
        steps_per_epoch = int(config.steps_per_epoch)
    elif hasattr(data.loader, "__len__"):
        steps_per_epoch = len(data.loader)  # type: ignore[arg-type]
    elif data.windows:
        steps_per_epoch = math.ceil(data.windows / config.batch_size)
    else:
        raise ValueError("cannot tell the epoch length of this loader: set steps_per_epoch")

    history: list[dict[str, Any]] = []
    evals: list[dict[str, Any]] = []
    step_losses: list[float] = []
    start_epoch = 0
    best_success = -1.0
    prior_train_time = 0.0
    first_batch_s: float | None = None
    if resume_ckpt is not None:
        policy.load_state_dict(resume_ckpt["policy"])
        optimizer.load_state_dict(resume_ckpt["optimizer"])
        st = resume_ckpt["trainer"]
        start_epoch = int(st["epoch"]) + 1
        history, evals = list(st["history"]), list(st["evals"])
        step_losses = list(st["step_losses"])
        best_success = float(st["best_success"])
        prior_train_time = float(st["train_time_s"])
        first_batch_s = st.get("time_to_first_batch_s")
        timer.load_state_dict(st["timer"])
        data.load_state_dict(st.get("loader_state"))
        set_rng_state(st["rng"])

    monitor = HardwareMonitor(hz=2.0, log_path=out / "hardware.jsonl").start()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    batches = _Batches(data.loader)
    train_time = prior_train_time
    hist_fh = open(out / "history.jsonl", "a")  # noqa: SIM115

    def save(name: str, epoch: int) -> None:
        save_checkpoint(
            out / name, policy,
            train_config=config.to_dict(),
            optimizer=optimizer.state_dict(),
            trainer={
                "epoch": epoch, "history": history, "evals": evals, "step_losses": step_losses,
                "best_success": best_success, "train_time_s": train_time,
                "time_to_first_batch_s": first_batch_s, "timer": timer.state_dict(),
                "loader_state": data.state_dict(), "rng": rng_state(),
            },
        )

    def metrics(final: bool) -> dict[str, Any]:
        return build_metrics(
            config=config, policy_config=pcfg, data=data, device=device, timer=timer,
            monitor=monitor, history=history, evals=evals, step_losses=step_losses,
            train_time_s=train_time, wall_time_s=time.perf_counter() - wall_t0,
            time_to_first_batch_s=first_batch_s, final=final,
        )

    result: dict[str, Any] = {}
    try:
        for epoch in range(start_epoch, config.epochs):
            policy.train()
            for group in optimizer.param_groups:
                group["lr"] = cosine_lr(epoch, config.epochs, config.lr, config.eta_min)
            ep_t0 = time.perf_counter()
            losses: list[float] = []
            bar = tqdm(
                range(steps_per_epoch), desc=f"epoch {epoch + 1}/{config.epochs}",
                disable=not config.progress, leave=False,
            )
            for _ in bar:
                with timer.fetch():
                    batch: TensorDictBase = next(batches)
                    batch = batch.to(device, non_blocking=True)
                if first_batch_s is None:
                    first_batch_s = timer.time_to_first_batch
                with timer.step():
                    loss = policy.loss(batch, config.task)
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    if config.grad_clip:
                        torch.nn.utils.clip_grad_norm_(policy.parameters(), config.grad_clip)
                    optimizer.step()
                    value = float(loss.detach())
                losses.append(value)
                bar.set_postfix(loss=f"{value:.3f}")
            bar.close()
            step_losses.extend(losses)
            epoch_time = time.perf_counter() - ep_t0
            train_time += epoch_time
            lr = optimizer.param_groups[0]["lr"]
            rec: dict[str, Any] = {
                "epoch": epoch + 1, "loss": float(np.mean(losses)), "lr": lr,
                "epoch_time_s": epoch_time, "train_time_s": train_time,
                "wall_time_s": time.perf_counter() - wall_t0, "steps": len(losses),
            }
            last = epoch + 1 == config.epochs or (
                config.max_train_time_s is not None and train_time >= config.max_train_time_s
            )
            if config.eval_every > 0 and config.eval_rollouts > 0 and (
                (epoch + 1) % config.eval_every == 0 or last
            ):
                from knonik_torchrl.trainers.evaluate import evaluate

                res = evaluate(
                    policy, config.task, rollouts=config.eval_rollouts,
                    workers=config.eval_workers, seed=config.seed,
                    max_steps=config.eval_max_steps, suite=config.suite,
                    policy_task=config.task, progress=config.progress,
                )
                ev = res.to_dict()
                ev["epoch"] = epoch + 1
                ev["train_time_s"] = train_time
                evals.append(ev)
                rec["success_rate"] = ev["success_rate"]
                rec["wilson95"] = ev["wilson95"]
                if ev["success_rate"] > best_success:
                    best_success = ev["success_rate"]
                    save("best.pt", epoch)
            history.append(rec)
            msg = (f"epoch {epoch + 1}/{config.epochs}: loss {rec['loss']:.4f}, "
                   f"{epoch_time:.0f} s, training {train_time / 60:.1f} min")
            if "success_rate" in rec:
                msg += f", success {100 * rec['success_rate']:.0f}%"
            tqdm.write(msg)
            hist_fh.write(json.dumps(rec) + "\n")
            hist_fh.flush()
            save("latest.pt", epoch)
            if not evals and (epoch + 1 == config.epochs or last):
                save("best.pt", epoch)  # without evaluation the latest is the best we know
            _write_json(out / "metrics.json", metrics(final=False))
            timer.exclude_next_gap()
            if last:
                break
    finally:
        hist_fh.close()
        monitor.stop()
        arrays = {"loss": np.asarray(step_losses), **timer.arrays()}
        np.savez(out / "timings.npz", **arrays)  # type: ignore[arg-type]
        result = metrics(final=True)
        _write_json(out / "metrics.json", result)
        if owns_data:
            data.close()
    return result
