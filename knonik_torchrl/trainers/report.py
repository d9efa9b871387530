"""``metrics.json``: every field of the reference study, from one run's records."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from knonik_torchrl.metrics import HardwareMonitor, StepTimer
from knonik_torchrl.metrics.stats import (
    distribution,
    epochs_to_fraction_of_peak,
    estimated_cost,
    success_auc,
)
from knonik_torchrl.policies import PolicyConfig

__all__ = ["METRIC_FIELDS", "batch_fetch_phases", "build_metrics", "machine_description"]

#: Top-level keys every ``metrics.json`` carries (values may be ``None`` when not measured).
METRIC_FIELDS: tuple[str, ...] = (
    "success_rate",
    "success_wilson95",
    "max_online_success",
    "success_auc",
    "epochs_to_pct_of_peak",
    "success_curve",
    "throughput_samples_per_s",
    "total_wall_time_s",
    "train_time_s",
    "mean_epoch_time_s",
    "steps_per_s",
    "steps",
    "epochs",
    "batch_fetch_s",
    "batch_fetch_cold_s",
    "batch_fetch_warm_s",
    "inter_step_gap_s",
    "step_time_s",
    "stall_count",
    "stall_threshold_s",
    "time_to_first_batch_s",
    "compute_device",
    "compute_utilisation",
    "compute_idle",
    "data_wait_fraction",
    "gpu_utilisation",
    "gpu_idle",
    "utilisation_label",
    "nvml_gpu_util_mean_pct",
    "peak_rss_bytes",
    "peak_accelerator_memory_bytes",
    "accelerator_energy_j",
    "hourly_rate",
    "estimated_cost",
    "cost_per_epoch",
    "dataset_bytes",
    "raw_bytes",
    "compression_ratio",
    "loss_curve",
    "final_loss",
    "hardware",
    "loader",
    "config",
    "policy_config",
    "machine",
    "files",
    "complete",
)


def batch_fetch_phases(
    fetch_times: Sequence[float], history: Sequence[dict[str, Any]]
) -> dict[str, dict[str, float]]:
    """Batch-fetch distributions of the first epoch (cold) and of the steps after it (warm).

    The first epoch is when a loader opens its files, starts its workers and reads (a
    Knonik cache: decodes) each episode for the first time. Where it visits every episode
    (a full pass; the demo's 12 batches over 3 episodes) the later steps are the steady
    state: with an uncapped cache everything they read is resident, with a capped one they
    include its re-decodes. The split is at ``history[0]["steps"]`` (the first epoch's step
    count; every step is cold before an epoch has ended). A resumed run keeps its first
    process's split, so its reopened loader's cold start counts as warm.

    Args:
        fetch_times: per-step batch fetch seconds (``StepTimer.fetch_times``).
        history: the per-epoch records (``history.jsonl``), oldest first.

    Returns:
        ``{"batch_fetch_cold_s": ..., "batch_fetch_warm_s": ...}`` (``metrics.json``
        keys), each a :func:`~knonik_torchrl.metrics.stats.distribution` (``count`` the
        steps it covers; NaN figures where it covers none).

    Examples:
        >>> phases = batch_fetch_phases([0.5, 0.1, 0.2, 0.1], [{"steps": 2}, {"steps": 2}])
        >>> cold, warm = phases["batch_fetch_cold_s"], phases["batch_fetch_warm_s"]
        >>> cold["count"], cold["mean"], warm["count"], round(warm["mean"], 3)
        (2, 0.3, 2, 0.15)
        >>> batch_fetch_phases([0.5], [])["batch_fetch_warm_s"]["count"]
        0
    """
    first = int(history[0]["steps"]) if history else len(fetch_times)
    return {"batch_fetch_cold_s": distribution(fetch_times[:first]),
            "batch_fetch_warm_s": distribution(fetch_times[first:])}


def machine_description(device: torch.device) -> dict[str, Any]:
    from knonik_torchrl.machine import describe_machine

    desc = describe_machine(torch_threads=torch.get_num_threads(), device=str(device))
    if device.type == "cuda":
        desc["gpu"] = torch.cuda.get_device_name(device)
    return desc


def build_metrics(
    *,
    config: Any,
    policy_config: PolicyConfig,
    data: Any,
    device: torch.device,
    timer: StepTimer,
    monitor: HardwareMonitor,
    history: list[dict[str, Any]],
    evals: list[dict[str, Any]],
    step_losses: list[float],
    train_time_s: float,
    wall_time_s: float,
    time_to_first_batch_s: float | None,
    final: bool,
) -> dict[str, Any]:
    """Assemble ``metrics.json`` (see :data:`METRIC_FIELDS`)."""
    t = timer.summary()
    hw = monitor.summary()
    n_steps = len(timer.step_times)
    epochs_done = len(history)
    ev_epochs = [e["epoch"] for e in evals]
    ev_success = [e["success_rate"] for e in evals]
    last_eval = evals[-1] if evals else None
    peak_acc = hw["peak_gpu_mem_bytes"]
    if device.type == "cuda":
        peak_acc = max(peak_acc or 0, int(torch.cuda.max_memory_allocated(device)))
    cost = estimated_cost(wall_time_s, config.hourly_rate)
    is_gpu = device.type == "cuda"
    return {
        "success_rate": last_eval["success_rate"] if last_eval else None,
        "success_wilson95": last_eval["wilson95"] if last_eval else None,
        "max_online_success": max(ev_success) if ev_success else None,
        "success_auc": success_auc(ev_epochs, ev_success) if ev_success else None,
        "epochs_to_pct_of_peak": epochs_to_fraction_of_peak(ev_epochs, ev_success)
        if ev_success
        else {"50": None, "70": None, "90": None, "95": None},
        "success_curve": [
            {"epoch": e["epoch"], "train_time_s": e.get("train_time_s"),
             "success_rate": e["success_rate"], "wilson95": e["wilson95"],
             "rollouts": e["rollouts"]}
            for e in evals
        ],
        "throughput_samples_per_s": n_steps * config.batch_size / train_time_s
        if train_time_s > 0
        else None,
        "total_wall_time_s": wall_time_s,
        "train_time_s": train_time_s,
        "mean_epoch_time_s": float(np.mean([h["epoch_time_s"] for h in history]))
        if history
        else None,
        "steps_per_s": n_steps / train_time_s if train_time_s > 0 else None,
        "steps": n_steps,
        "epochs": epochs_done,
        "batch_fetch_s": t["batch_fetch_s"],
        **batch_fetch_phases(timer.fetch_times, history),  # cold epoch 1, warm after it
        "inter_step_gap_s": t["inter_step_gap_s"],
        "step_time_s": t["step_time_s"],
        "stall_count": t["stall_count"],
        "stall_threshold_s": t["stall_threshold_s"],
        "time_to_first_batch_s": time_to_first_batch_s,
        "compute_device": device.type,
        "compute_utilisation": t["compute_utilisation"],
        "compute_idle": t["compute_idle"],
        "data_wait_fraction": t["data_wait_fraction"],
        # The study's "GPU utilisation": step / (step + gap) on the compute device.
        "gpu_utilisation": t["compute_utilisation"],
        "gpu_idle": t["compute_idle"],
        "utilisation_label": (
            "computed GPU utilisation step/(step+gap)"
            if is_gpu
            else "computed compute-device (CPU) utilisation step/(step+gap); no GPU"
        ),
        "nvml_gpu_util_mean_pct": hw["mean_gpu_util_pct"],
        "peak_rss_bytes": hw["peak_rss_bytes"],
        "peak_accelerator_memory_bytes": peak_acc,
        "accelerator_energy_j": hw["gpu_energy_j"],
        "hourly_rate": config.hourly_rate,
        "estimated_cost": cost,
        "cost_per_epoch": cost / epochs_done if epochs_done else None,
        "dataset_bytes": data.dataset_bytes,
        "raw_bytes": data.raw_bytes,
        "compression_ratio": data.compression_ratio,
        "loss_curve": [{"epoch": h["epoch"], "loss": h["loss"], "lr": h["lr"]} for h in history],
        "final_loss": history[-1]["loss"] if history else None,
        "hardware": hw,
        "loader": {"kind": data.kind, "path": data.path, "windows": data.windows,
                   "num_workers": config.num_workers, **data.extra},
        "config": config.to_dict(),
        "policy_config": policy_config.to_dict(),
        "machine": machine_description(device),
        "files": {
            "hardware_log": "hardware.jsonl",
            "timings": "timings.npz",
            "history": "history.jsonl",
            "best_checkpoint": "best.pt",
            "latest_checkpoint": "latest.pt",
        },
        "complete": final,
    }
