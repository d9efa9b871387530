"""Metrics math: utilisation, stalls, distributions, AUC, epochs-to-x%, Wilson, timer, monitor."""

from __future__ import annotations

import math
import re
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
from knonik_torchrl.metrics.stats import fisher_exact_pvalue, newcombe_interval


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


# Newcombe (1998), Statistics in Medicine 17:873-890, Table II, method 10 (score, no CC).
NEWCOMBE_TABLE_II = [
    ((56, 70, 48, 80), (0.0524, 0.3339)), ((9, 10, 3, 10), (0.1705, 0.8090)),
    ((6, 7, 2, 7), (0.0582, 0.8062)), ((5, 56, 0, 29), (-0.0381, 0.1926)),
    ((0, 10, 0, 20), (-0.1611, 0.2775)), ((0, 10, 0, 10), (-0.2775, 0.2775)),
    ((10, 10, 0, 20), (0.6791, 1.0)), ((10, 10, 0, 10), (0.6075, 1.0)),
]


@pytest.mark.parametrize(("counts", "expected"), NEWCOMBE_TABLE_II,
                         ids=[f"{a}/{b}-{c}/{d}" for (a, b, c, d), _ in NEWCOMBE_TABLE_II])
def test_newcombe_interval_matches_the_paper(counts, expected):
    lo, hi = newcombe_interval(*counts)
    assert (round(lo, 4), round(hi, 4)) == expected
    k1, n1, k2, n2 = counts
    assert lo <= k1 / n1 - k2 / n2 <= hi
    # swapping the samples mirrors the interval
    lo2, hi2 = newcombe_interval(k2, n2, k1, n1)
    assert (lo2, hi2) == pytest.approx((-hi, -lo))


@pytest.mark.parametrize(("args", "message"), [
    ((3, 2, 1, 4), "successes_a = 3 exceeds n_a = 2"),
    ((1, 4, -1, 4), "successes_b must be >= 0, got -1"),
    ((1.5, 4, 1, 4), "successes_a must be a whole count, got 1.5"),
    ((0, 0, 1, 4), "newcombe_interval needs rollouts in both samples, got n_a = 0, n_b = 4"),
], ids=["k-over-n", "negative", "fraction", "empty"])
def test_newcombe_interval_rejects_bad_counts(args, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        newcombe_interval(*args)


def test_fisher_exact_known_values():
    # Fisher's lady tasting tea: 3 of 4 cups right, two-sided p = 34/70.
    assert fisher_exact_pvalue(3, 4, 1, 4) == 17 / 35
    # Wikipedia's worked example (1 of 10 vs 11 of 14 dieting): two-sided p = 0.002759.
    assert fisher_exact_pvalue(1, 10, 11, 14) == pytest.approx(0.002759, abs=5e-7)
    assert fisher_exact_pvalue(56, 70, 48, 80) == pytest.approx(0.012521, abs=5e-7)
    assert fisher_exact_pvalue(10, 20, 10, 20) == 1.0
    assert fisher_exact_pvalue(0, 0, 3, 5) == 1.0  # one table only
    assert fisher_exact_pvalue(20, 20, 0, 20) == pytest.approx(2 / math.comb(40, 20))
    # large counts: exact integers, no overflow
    assert 0.0 < fisher_exact_pvalue(600, 1000, 500, 1000) < 1e-5
    with pytest.raises(ValueError, match=re.escape("successes_b = 5 exceeds n_b = 4")):
        fisher_exact_pvalue(1, 4, 5, 4)


def test_fisher_exact_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for n1, n2 in ((5, 5), (7, 12), (20, 20)):
        for k1 in range(n1 + 1):
            for k2 in range(n2 + 1):
                ref = stats.fisher_exact([[k1, n1 - k1], [k2, n2 - k2]]).pvalue
                assert fisher_exact_pvalue(k1, n1, k2, n2) == pytest.approx(ref, rel=1e-9), (
                    k1, n1, k2, n2)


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
            clock.advance(30.0)  # e.g. an evaluation between epochs
            timer.exclude_until_now()
    assert timer.fetch_times == pytest.approx([0.1] * 4)
    assert timer.step_times == pytest.approx([1.0] * 4)
    # the first step has no gap; the one after the evaluation counts from its end, so
    # the next epoch's first fetch is still data wait (the whole gap was dropped)
    assert timer.gaps == pytest.approx([0.15, 0.15, 0.15])
    s = timer.summary()
    assert s["time_to_first_batch_s"] == pytest.approx(0.6)
    assert s["compute_utilisation"] == pytest.approx(4.0 / 4.45)
    assert s["data_wait_fraction"] == pytest.approx(0.45 / 4.45)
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
