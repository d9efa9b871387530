"""``knonik demo``'s table: cold, warm and overall batch fetch beside time to first batch.

The simulator stages (collection, conversion's input, evaluation) are stood in for; the
training runs are real (the Knonik loader on a cold mmap cache, a tiny policy).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import shutil
from pathlib import Path

import pytest
from test_trainers import TINY

from knonik_torchrl.format import DatasetWriter
from knonik_torchrl.trainers.demo import (
    DemoConfig,
    demo_legend,
    demo_row,
    format_demo_table,
    run_demo,
)
from knonik_torchrl.trainers.evaluate import EvalResult, RolloutResult

FETCH_COLUMNS = {"fetch ms all": "batch_fetch_s", "fetch ms cold": "batch_fetch_cold_s",
                 "fetch ms warm": "batch_fetch_warm_s"}


class _Report:
    def summary(self) -> str:
        return "stand-in"


def _pair(cell: str) -> tuple[float, float]:
    mean, p99 = cell.split("/")
    return float(mean), float(p99)


@pytest.fixture
def demo_run(tmp_path, episode_factory, monkeypatch):
    """``run_demo`` on 3 tiny task-0 episodes: 2 epochs x 2 steps per Knonik dataset."""
    # by module: the package ``knonik_torchrl.trainers`` re-exports a function ``evaluate``
    envs, convert, evaluate, offline = (importlib.import_module(f"knonik_torchrl.{m}") for m in (
        "envs", "envs.convert", "trainers.evaluate", "trainers.offline"))
    source = tmp_path / "source"
    with DatasetWriter(source) as w:
        for i in range(3):
            w.add_episode(episode_factory(12 + 3 * i, size=16, seed=i),
                          metadata={"task_id": 0, "demo_id": i})
    real_train = offline.train

    def tiny_train(cfg):  # each run its own (cold) cache
        cache = str(tmp_path / "cache" / Path(cfg.out).name)
        return real_train(dataclasses.replace(
            cfg, policy_overrides=TINY, batch_size=4, seq_len=5, num_threads=1,
            num_workers=0, loader_kwargs={"cache_dir": cache},
        ))

    def stand_in_convert(src, dst, **kw):
        shutil.copytree(source, dst)
        return _Report()

    def stand_in_evaluate(ckpt, task, *, rollouts, **kw):
        runs = [RolloutResult(i, i, i == 0, 5, 0.1) for i in range(rollouts)]
        return EvalResult(task_id=task, rollouts=runs)

    monkeypatch.setattr(envs, "collect_libero", lambda *a, **k: _Report())
    monkeypatch.setattr(convert, "convert", stand_in_convert)
    monkeypatch.setattr(evaluate, "evaluate", stand_in_evaluate)
    monkeypatch.setattr(offline, "train", tiny_train)
    config = DemoConfig(out=str(tmp_path / "demo"), tasks=(0,), epochs=2, steps_per_epoch=2,
                        loaders=("knonik",), progress=False)
    return config, run_demo(config)


def test_demo_table_shows_warm_fetch_beside_cold_and_first_batch(demo_run):
    config, rows = demo_run
    out = config.out
    assert [r["loader"] for r in rows] == ["knonik lossless", "knonik lossy"]
    for row, run in zip(rows, ("knonik-lossless", "knonik-lossy"), strict=True):
        m = json.loads(open(f"{out}/runs/{run}/metrics.json").read())
        cold, warm = m["batch_fetch_cold_s"], m["batch_fetch_warm_s"]
        assert (cold["count"], warm["count"]) == (2, 2) and m["steps"] == 4
        for column, key in FETCH_COLUMNS.items():
            mean, p99 = _pair(row[column])
            assert math.isfinite(mean) and math.isfinite(p99)
            assert mean == pytest.approx(1000 * m[key]["mean"], abs=0.051)
            assert p99 == pytest.approx(1000 * m[key]["p99"], abs=0.051)
        assert float(row["first batch s"]) == pytest.approx(m["time_to_first_batch_s"], abs=0.006)
    legend = demo_legend(config.steps_per_epoch, config.epochs)
    assert "all 4 steps" in legend and "cold 2 of epoch 1" in legend
    assert "warm 2 of epoch 2" in legend and "\n" not in legend
    lines = open(f"{out}/summary.md").read().splitlines()
    assert lines[-1] == legend and len(lines) == 2 + len(rows) + 1
    header = [c.strip() for c in lines[0].split(" | ")]
    assert header[4:8] == ["first batch s", "fetch ms all", "fetch ms cold", "fetch ms warm"]
    summary = json.loads(open(f"{out}/summary.json").read())
    assert summary["legend"] == legend and summary["rows"] == rows

    # a run trained before the split was recorded still gets its row
    m = json.loads(open(f"{out}/runs/knonik-lossless/metrics.json").read())
    del m["batch_fetch_cold_s"], m["batch_fetch_warm_s"]
    old = demo_row("old", m, {"successes": 1, "rollouts": 2, "wilson95": [0.1, 0.9]})
    assert old["fetch ms cold"] == old["fetch ms warm"] == "-/-"
    assert old["fetch ms all"] == rows[0]["fetch ms all"]
    assert format_demo_table([old], "legend").splitlines()[-1] == "legend"
