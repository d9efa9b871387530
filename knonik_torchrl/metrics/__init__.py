"""Training instrumentation: step timing, data wait, hardware monitor, summary statistics."""

from __future__ import annotations

from knonik_torchrl.metrics.hardware import (
    HardwareMonitor,
    peak_rss,
    process_tree_rss,
    reset_peak_rss,
)
from knonik_torchrl.metrics.stats import (
    count_stalls,
    distribution,
    epochs_to_fraction_of_peak,
    estimated_cost,
    success_auc,
    utilisation,
    wilson_interval,
)
from knonik_torchrl.metrics.timer import StepTimer

__all__ = [
    "HardwareMonitor",
    "StepTimer",
    "count_stalls",
    "distribution",
    "epochs_to_fraction_of_peak",
    "estimated_cost",
    "peak_rss",
    "process_tree_rss",
    "reset_peak_rss",
    "success_auc",
    "utilisation",
    "wilson_interval",
]
