"""Metrics math: utilisation, stalls, distributions, AUC, epochs-to-x%, Wilson, timer, monitor."""

from __future__ import annotations

import math
import time

import pytest

from knonik_torchrl.metrics import (
    HardwareMonitor,
    StepTimer,
    count_stalls,
    distribution,
    epochs_to_fraction_of_peak,
    estimated_cost,
    process_tree_rss,
    success_auc,
    utilisation,
    wilson_interval,
)


def test_utilisation_is_step_over_step_plus_gap():
    assert utilisation([3.0, 1.0], [1.0, 0.0]) == pytest.approx(0.8)
    assert utilisation([1.0], []) == 1.0
    assert utilisation([], []) == 0.0


def test_stalls_are_fetches_over_twice_the_mean():
    # mean = 2.0 -> threshold 4.0: only the 5.0 fetch stalls
    assert count_stalls([1.0, 1.0, 1.0, 5.0, 2.0]) == 1
    assert count_stalls([1.0, 1.0]) == 0
    assert count_stalls([]) == 0
    assert count_stalls([1.0, 1.0, 1.0, 2.5], factor=1.5) == 1


def test_distribution_fields():
    d = distribution([0.0, 1.0, 2.0, 3.0, 4.0])
    assert d["mean"] == 2.0 and d["p50"] == 2.0 and d["min"] == 0.0 and d["max"] == 4.0
    assert d["count"] == 5 and d["p99"] == pytest.approx(3.96)
    assert math.isnan(distribution([])["mean"])


def test_success_auc_is_the_normalised_trapezoid():
    assert success_auc([0, 10, 20], [0.0, 1.0, 1.0]) == pytest.approx(0.75)
    assert success_auc([10, 20, 40], [0.5, 0.5, 0.5]) == pytest.approx(0.5)
    assert success_auc([], []) == 0.0


def test_epochs_to_fraction_of_peak():
    out = epochs_to_fraction_of_peak([10, 20, 30, 40], [0.2, 0.5, 0.9, 1.0])
    assert out == {"50": 20.0, "70": 30.0, "90": 30.0, "95": 40.0}
    assert epochs_to_fraction_of_peak([10], [0.0]) == {"50": None, "70": None, "90": None,
                                                       "95": None}


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(10, 20)
    assert (round(lo, 4), round(hi, 4)) == (0.2993, 0.7007)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and lo == pytest.approx(0.8389, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_estimated_cost():
    assert estimated_cost(7200, 1.5) == pytest.approx(3.0)


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def advance(self, dt: float) -> None:
        self.now += dt


def test_step_timer_records_fetch_step_and_gap():
    clock = FakeClock()
    timer = StepTimer(clock=clock)
    timer.start()
    clock.advance(0.5)  # opening the data
    for i in range(4):
        with timer.fetch():
            clock.advance(0.1)
        clock.advance(0.05)  # host-side bookkeeping: idle device, not fetch
        with timer.step():
            clock.advance(1.0)
        if i == 1:
            timer.exclude_next_gap()  # e.g. an evaluation between epochs
            clock.advance(30.0)
    assert timer.fetch_times == pytest.approx([0.1] * 4)
    assert timer.step_times == pytest.approx([1.0] * 4)
    # the first step has no gap, the one after the evaluation is excluded
    assert timer.gaps == pytest.approx([0.15, 0.15])
    s = timer.summary()
    assert s["time_to_first_batch_s"] == pytest.approx(0.6)
    assert s["compute_utilisation"] == pytest.approx(4.0 / 4.3)
    assert s["data_wait_fraction"] == pytest.approx(0.3 / 4.3)
    assert s["stall_count"] == 0 and s["batch_fetch_s"]["mean"] == pytest.approx(0.1)
    other = StepTimer()
    other.load_state_dict(timer.state_dict())
    assert other.gaps == timer.gaps and other.step_times == timer.step_times


def test_step_timer_with_real_clock():
    timer = StepTimer()
    timer.start()
    for _ in range(2):
        with timer.fetch():
            time.sleep(0.01)
        with timer.step():
            time.sleep(0.01)
    assert len(timer.gaps) == 1 and timer.gaps[0] >= 0.01
    assert timer.arrays()["step_s"].shape == (2,)


def test_hardware_monitor_samples_at_its_rate(tmp_path):
    log = tmp_path / "hw.jsonl"
    with HardwareMonitor(hz=20, log_path=log) as mon:
        time.sleep(0.3)
    summary = mon.summary()
    assert summary["samples"] >= 3
    assert summary["peak_rss_bytes"] >= process_tree_rss() // 2
    assert len(log.read_text().splitlines()) == summary["samples"]
    if not summary["gpu_present"]:
        assert summary["gpu_energy_j"] is None and summary["peak_gpu_mem_bytes"] is None
