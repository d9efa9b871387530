"""Training instrumentation: step timing, data wait, hardware monitor, summary statistics."""

from __future__ import annotations

from knonik_torchrl.metrics.hardware import HardwareMonitor, process_tree_rss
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
    "process_tree_rss",
    "success_auc",
    "utilisation",
    "wilson_interval",
]
