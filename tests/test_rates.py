"""Rate allocation across camera streams (format/rates.py): exact, measured, per key."""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest

from knonik_torchrl.errors import CodecError
from knonik_torchrl.format.codecs import FFV1, SVTAV1, X264, Zstd
from knonik_torchrl.format.rates import (
    PSNR_CAP,
    RatePoint,
    allocate,
    crf_bounds,
    crf_of,
    crf_step,
    measure_point,
    model_points,
    rate_codec,
    search_rates,
    stream_psnr,
    with_crf,
)


def _brute(tables, target, floor=None):
    """The fewest bytes of every combination reaching ``target`` (else the best PSNR)."""
    keys = list(tables)
    combos = []
    for choice in itertools.product(*(tables[k] for k in keys)):
        if floor is not None and any(p.psnr < floor for p in choice):
            continue
        combos.append(choice)
    n = sum(tables[k][0].streams for k in keys)
    ok = [c for c in combos if sum(p.psnr_sum for p in c) >= target * n - 1e-9]
    if ok:
        return min(sum(p.nbytes for p in c) for c in ok)
    return None


def test_allocate_is_exact_against_every_combination():
    rng = np.random.default_rng(0)
    for trial in range(40):
        tables = {}
        for k in range(3):
            streams = int(rng.integers(1, 4))
            crfs = np.sort(rng.choice(np.arange(15.0, 35.0, 0.5), 6, replace=False))
            nbytes = np.sort(rng.integers(1_000, 100_000, 6))[::-1]  # fewer bytes at higher crf
            psnr = np.sort(rng.uniform(30, 46, 6))[::-1] * streams
            tables[f"k{k}"] = [
                RatePoint(float(c), int(b), float(p), streams)
                for c, b, p in zip(crfs, nbytes, psnr, strict=True)
            ]
        target = float(rng.uniform(32, 44))
        floor = 33.0 if trial % 2 else None
        got = allocate(tables, target, floor=floor)
        want = _brute(tables, target, floor)
        if want is None:
            continue  # checked below: the highest PSNR when nothing reaches the target
        assert sum(p.nbytes for p in got.values()) == want, trial
        assert list(got) == list(tables)


def test_allocate_without_a_feasible_choice_takes_the_highest_psnr_and_keeps_the_floor():
    a = [RatePoint(20.0, 100, 40.0, 1), RatePoint(24.0, 60, 38.0, 1)]
    b = [RatePoint(20.0, 200, 36.0, 1), RatePoint(24.0, 120, 33.0, 1)]
    best = allocate({"a": a, "b": b}, 45.0)
    assert (best["a"].crf, best["b"].crf) == (20.0, 20.0)
    # without a floor the cheap answer starves b; with one, b keeps 36 dB
    assert {k: p.crf for k, p in allocate({"a": a, "b": b}, 36.5).items()} == {"a": 20.0, "b": 24.0}
    floored = allocate({"a": a, "b": b}, 36.5, floor=35.0)
    assert {k: p.crf for k, p in floored.items()} == {"a": 24.0, "b": 20.0}
    with pytest.raises(
        CodecError,
        match=re.escape("rate allocation: key 'a' has points over [1, 2] streams; measure"),
    ):
        allocate({"a": [a[0], RatePoint(22.0, 80, 78.0, 2)]}, 39.0)
    with pytest.raises(CodecError, match=re.escape("rate allocation: key 'a' has no measured")):
        allocate({"a": []}, 39.0)


def test_model_interpolates_log_bytes_and_psnr_and_extrapolates_the_end_segments():
    pts = [RatePoint(20.0, 1000, 84.0, 2), RatePoint(24.0, 500, 76.0, 2)]
    at = {p.crf: p for p in model_points(pts, [16.0, 20.0, 22.0, 28.0])}
    assert at[20.0] == pts[0]
    assert at[22.0].nbytes == round(1000 / math.sqrt(2)) and at[22.0].psnr == 40.0
    assert (at[16.0].nbytes, at[16.0].psnr) == (2000, 46.0)
    assert (at[28.0].nbytes, at[28.0].psnr) == (250, 34.0)
    assert model_points(pts[:1], [30.0])[0] == RatePoint(30.0, 1000, 84.0, 2)


def _loglinear(streams):
    """Two streams with log(bytes) and PSNR exactly linear in the crf (LIBERO-like slopes)."""
    params = {"agent": (45_000, 41.2, 0.084, 0.78), "eye": (90_000, 37.3, 0.107, 0.74)}
    calls = []

    def point(key, crf):
        b0, p0, r, s = params[key]
        nbytes = round(streams * b0 * math.exp(-r * (crf - 23.5)))
        return RatePoint(crf, nbytes, streams * (p0 - s * (crf - 23.5)), streams)

    def measure(todo):
        calls.append({k: list(v) for k, v in todo.items()})
        return {k: [point(k, c) for c in crfs] for k, crfs in todo.items()}

    return point, measure, calls


def test_search_finds_the_grid_optimum_with_few_measurements():
    point, measure, calls = _loglinear(3)
    base = {"agent": 23.5, "eye": 23.5}
    found = search_rates(measure, base, 39.25)
    grid = np.arange(15.5, 31.5 + 1e-9, 0.25)
    truth = allocate({k: [point(k, float(c)) for c in grid] for k in base}, 39.25)
    assert {k: p.crf for k, p in found.chosen.items()} == {k: p.crf for k, p in truth.items()}
    assert found.chosen["agent"].crf < 23.5 < found.chosen["eye"].crf  # not one crf for all
    assert found.psnr >= 39.25 and found.nbytes < sum(point(k, 23.5).nbytes for k in base)
    assert calls[0] == {"agent": [21.5, 25.5], "eye": [21.5, 25.5]}
    assert found.rounds == len(calls) == 2  # the model is exact here: one more round
    record = found.to_json()
    assert record["keys"]["eye"]["crf"] == found.chosen["eye"].crf
    assert record["mean_psnr_db"] == found.psnr and record["target_psnr_db"] == 39.25
    assert [c for c, _, _ in record["keys"]["agent"]["measured"]] == sorted(
        {21.5, 25.5, found.chosen["agent"].crf}
    )


def test_search_respects_the_floor_bounds_and_round_limit():
    point, measure, calls = _loglinear(1)
    floored = search_rates(measure, {"agent": 23.5, "eye": 23.5}, 39.25, floor=36.5)
    assert floored.chosen["eye"].psnr >= 36.5 and floored.psnr >= 39.25
    calls.clear()
    one = search_rates(measure, {"agent": 23.5, "eye": 23.5}, 39.25, rounds=1)
    assert one.rounds == len(calls) == 1  # the first round's points only
    assert {p.crf for p in one.chosen.values()} <= {21.5, 25.5}
    near = search_rates(measure, {"agent": 2.0, "eye": 50.0}, 39.25, step=1.0, span=3.0)
    crfs = [p.crf for pts in near.measured.values() for p in pts]
    assert min(crfs) >= 0.0 and max(crfs) <= 51.0


def test_rate_codecs_and_chains():
    x264 = (X264(crf=23.5, pix_fmt_name="yuv444p10le"),)
    assert rate_codec(x264) == 0 and crf_of(x264) == 23.5 and crf_step(x264) == 0.25
    assert with_crf(x264, 21.75) == (X264(crf=21.75, pix_fmt_name="yuv444p10le"),)
    av1 = (SVTAV1(crf=45),)
    assert crf_step(av1) == 1.0 and crf_bounds(av1) == (1.0, 63.0)
    assert with_crf(av1, 44.0)[0].crf == 44 and isinstance(with_crf(av1, 44.0)[0].crf, int)
    assert crf_bounds(x264) == (0.0, 51.0)
    assert rate_codec((FFV1(),)) is None and rate_codec((Zstd(3),)) is None
    with pytest.raises(
        CodecError,
        match=re.escape("codec chain ffv1(level=3) has no single lossy codec with a 'crf'"),
    ):
        with_crf((FFV1(),), 20.0)


def test_measure_point_is_what_the_decoder_returns():
    rng = np.random.default_rng(3)
    frames = np.clip(
        rng.normal(128, 20, (6, 32, 32, 3)).cumsum(axis=0) / 3, 0, 255
    ).astype(np.uint8)
    chain = (X264(crf=30.0, preset="ultrafast"),)
    data, psnr = measure_point(chain, frames)
    from knonik_torchrl.format import ArraySpec, decode_chain

    back = decode_chain(chain, data, ArraySpec.of(frames))
    mse = np.mean((frames.astype(float) - back) ** 2)
    assert psnr == pytest.approx(10 * math.log10(255**2 / mse))
    assert stream_psnr(frames, frames) == PSNR_CAP
