"""Reading a study directory: runs (``metrics.json`` + ``posthoc.json``), datasets, ablations.

Torch-free (numpy + json). Everything the tables, figures and notebooks show comes
from :func:`load_study`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.study.protocol import MODES, StudyLayout

__all__ = ["RunRecord", "Study", "load_study", "read_json"]


def read_json(path: str | os.PathLike[str], default: Any = None) -> Any:
    """JSON content of ``path``, or ``default`` when it is missing or half-written."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return default


@dataclass
class RunRecord:
    """One cell of the matrix: a training run of ``mode`` on ``task`` with ``seed``."""

    mode: str
    task: int
    seed: int
    run_dir: Path
    metrics: dict[str, Any]
    posthoc: dict[str, Any] | None = None

    @property
    def complete(self) -> bool:
        return bool(self.metrics.get("complete"))

    def evaluation(self, which: str) -> dict[str, Any] | None:
        """Post-hoc result of the ``"best"`` or ``"latest"`` checkpoint (``None`` if absent)."""
        if not self.posthoc:
            return None
        return self.posthoc.get(which)

    def successes(self, which: str) -> tuple[int, int]:
        """``(successes, rollouts)`` of the post-hoc evaluation (``(0, 0)`` if absent)."""
        ev = self.evaluation(which)
        if not ev:
            return 0, 0
        return int(ev["successes"]), int(ev["rollouts"])

    def success_rate(self, which: str) -> float | None:
        k, n = self.successes(which)
        return k / n if n else None

    def timings(self) -> dict[str, np.ndarray]:
        """Per-step ``fetch_s``, ``step_s``, ``gap_s``, ``loss`` from ``timings.npz``."""
        f = self.run_dir / "timings.npz"
        if not f.is_file():
            return {}
        with np.load(f) as z:
            return {k: np.asarray(z[k]) for k in z.files}

    def hardware(self) -> list[dict[str, Any]]:
        """The 2 Hz hardware samples (``hardware.jsonl``)."""
        f = self.run_dir / "hardware.jsonl"
        if not f.is_file():
            return []
        out = []
        for line in f.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue
        return out


@dataclass
class Study:
    """A loaded study directory."""

    layout: StudyLayout
    config: dict[str, Any] = field(default_factory=dict)
    datasets: dict[str, Any] = field(default_factory=dict)
    runs: list[RunRecord] = field(default_factory=list)
    ablations: dict[str, Any] = field(default_factory=dict)

    @property
    def root(self) -> Path:
        return self.layout.path

    @property
    def modes(self) -> list[str]:
        """Modes in the study's order (config first, then any others found)."""
        order = list(self.config.get("modes", []))
        for r in self.runs:
            if r.mode not in order:
                order.append(r.mode)
        for m in self.datasets.get("modes", {}):
            if m not in order:
                order.append(m)
        return order

    @property
    def tasks(self) -> list[int]:
        return sorted({r.task for r in self.runs} | set(self.config.get("tasks", [])))

    @property
    def seeds(self) -> list[int]:
        return sorted({r.seed for r in self.runs} | set(self.config.get("seeds", [])))

    def runs_of(self, mode: str, *, complete: bool = True) -> list[RunRecord]:
        return [r for r in self.runs if r.mode == mode and (r.complete or not complete)]

    def run(self, mode: str, task: int, seed: int) -> RunRecord | None:
        for r in self.runs:
            if (r.mode, r.task, r.seed) == (mode, task, seed):
                return r
        return None

    def label(self, mode: str) -> str:
        m = MODES.get(mode)
        return m.label if m else mode


def _parse_run_dir(name: str) -> tuple[int, int] | None:
    # taskTT_seedS
    try:
        t, s = name.split("_", 1)
        return int(t.removeprefix("task")), int(s.removeprefix("seed"))
    except ValueError:
        return None


def load_study(root: str | os.PathLike[str]) -> Study:
    """Read everything a study directory holds (missing parts are simply absent).

    Args:
        root: the ``--out`` directory of ``benchmarks/study.py``.
    """
    layout = StudyLayout(root)
    config = read_json(layout.study_json, {}) or {}
    if config.get("work"):
        layout = StudyLayout(root, config["work"])
    study = Study(layout=layout, config=config, datasets=read_json(layout.datasets_json, {}) or {})
    runs_root = layout.path / "runs"
    if runs_root.is_dir():
        for mode_dir in sorted(p for p in runs_root.iterdir() if p.is_dir()):
            for run_dir in sorted(p for p in mode_dir.iterdir() if p.is_dir()):
                ids = _parse_run_dir(run_dir.name)
                metrics = read_json(run_dir / "metrics.json")
                if ids is None or not isinstance(metrics, dict):
                    continue
                study.runs.append(RunRecord(
                    mode=mode_dir.name, task=ids[0], seed=ids[1], run_dir=run_dir,
                    metrics=metrics, posthoc=read_json(run_dir / "posthoc.json"),
                ))
    if layout.ablations_dir.is_dir():
        for f in sorted(layout.ablations_dir.glob("*.json")):
            data = read_json(f)
            if data is not None:
                study.ablations[f.stem] = data
    return study
