"""The quarantine benchmark's data: clean demos plus corrupted copies, and the two arms.

Torch-free. :func:`build_corrupted` copies a dataset's clean episodes and appends
corrupted copies of some of them (:mod:`knonik_torchrl.curation.faults`);
:func:`make_arms` scores that dataset (``score_dataset(..., write=True)``) and gives
two dataset directories that differ only in their quarantine list: arm ``A`` (a copy
with the quarantine list cleared: every episode is trained on) and arm ``B`` (the
scored dataset itself: ``KnonikStorage`` hides the quarantined episodes by default).

Examples:
    >>> [kind for kind, _ in CORRUPTION_PLAN]  # doctest: +NORMALIZE_WHITESPACE
    ['failed_episode', 'failed_episode', 'jittered_actions', 'jittered_actions',
     'frozen_camera', 'dropped_sensor']
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["CORRUPTION_PLAN", "Arms", "build_corrupted", "make_arms"]

#: (fault kind, injector keyword arguments): one corrupted copy each. Six copies of 20
#: demos is the ~30% the benchmark adds. Every fault reaches what the policy reads
#: (actions, cameras, joint states); a failed episode stops before the grasp.
CORRUPTION_PLAN: list[tuple[str, dict[str, Any]]] = [
    ("failed_episode", {"keep": 0.25}),
    ("failed_episode", {"keep": 0.3}),
    ("jittered_actions", {"std": 0.3, "seed": 1}),
    ("jittered_actions", {"std": 0.15, "seed": 2}),
    ("frozen_camera", {"key": "obs/agentview_rgb", "start": 0.3, "span": 0.4}),
    ("dropped_sensor", {"key": "obs/joint_states", "start": 0.4, "span": 0.1}),
]


def build_corrupted(
    clean: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    plan: Sequence[tuple[str, dict[str, Any]]] = CORRUPTION_PLAN,
    episodes: Sequence[int] | None = None,
    seed: int = 0,
    preset: str | None = None,
) -> list[dict[str, Any]]:
    """Write ``dst``: the ``episodes`` of ``clean`` (all by default), unchanged, then one
    corrupted copy of a distinct, seeded choice of them per ``plan`` entry.

    With every episode and the clean preset, the clean files are copied as they are
    (their quarantine list cleared) and only the corrupted copies are encoded.

    Returns:
        The truth per episode of ``dst``: ``{"episode", "source_episode", "fault"}``
        (``fault`` ``None`` for clean ones) plus ``expected_flag``/``kwargs`` for faults.

    Raises:
        ValueError: more plan entries than clean episodes; an unknown fault kind.
    """
    from knonik_torchrl.curation.faults import FAULTS
    from knonik_torchrl.format import Dataset, DatasetWriter

    ds = Dataset(clean)
    ids = list(range(len(ds))) if episodes is None else [int(i) for i in episodes]
    if len(plan) > len(ids):
        raise ValueError(f"{len(plan)} corruptions need as many clean episodes, but "
                         f"{os.fspath(clean)!r} gives {len(ids)}; pass a shorter plan")
    unknown = [k for k, _ in plan if k not in FAULTS]
    if unknown:
        raise ValueError(f"unknown fault kinds {unknown}; expected some of {sorted(FAULTS)}")
    victims = [ids[int(j)] for j in np.random.default_rng(seed).permutation(len(ids))[:len(plan)]]
    if os.path.exists(dst):
        shutil.rmtree(dst)
    truth: list[dict[str, Any]] = []
    if episodes is None and preset is None:
        # every clean episode, unchanged: copy the files instead of re-encoding them
        shutil.copytree(clean, dst)
        Dataset(dst).set_quarantine([])
        truth = [{"episode": i, "source_episode": i, "fault": None} for i in ids]
        writer = DatasetWriter(dst, append=True)
    else:
        writer = DatasetWriter(dst, preset=preset or ds.preset or "lossless")
    with writer as w:
        for i in ids[len(truth):]:
            idx = w.add_episode(ds.read_episode(i), metadata=dict(ds.episode(i).metadata))
            truth.append({"episode": idx, "source_episode": i, "fault": None})
        for src, (kind, kwargs) in zip(victims, plan, strict=True):
            inject, flag = FAULTS[kind]
            meta = {**ds.episode(src).metadata, "injected_fault": kind}
            bad: dict[str, np.ndarray] = inject(ds.read_episode(src), **kwargs)  # type: ignore[operator]
            idx = w.add_episode(bad, metadata=meta)
            truth.append({"episode": idx, "source_episode": src, "fault": kind,
                          "expected_flag": flag, "kwargs": dict(kwargs)})
    return truth


@dataclass(frozen=True)
class Arms:
    """The two arms' dataset directories and what scoring found.

    Attributes:
        without: arm A, every episode visible (quarantine list cleared).
        with_quarantine: arm B, the scored dataset (quarantined episodes hidden).
        quarantined: the episodes scoring quarantined.
        scores: ``{episode: (score, sorted flags)}``.
    """

    without: str
    with_quarantine: str
    quarantined: tuple[int, ...]
    scores: dict[int, tuple[float, list[str]]]


def make_arms(corrupted: str | os.PathLike[str], without_dir: str | os.PathLike[str], *,
              workers: int = 1) -> Arms:
    """Score ``corrupted`` in place (``write=True``), then copy it to ``without_dir``
    with an empty quarantine list."""
    from knonik_torchrl.curation import score_dataset
    from knonik_torchrl.format import Dataset

    scores = score_dataset(corrupted, write=True, workers=workers)
    if os.path.exists(without_dir):
        shutil.rmtree(without_dir)
    shutil.copytree(corrupted, without_dir)
    Dataset(without_dir).set_quarantine([])
    return Arms(
        without=os.fspath(without_dir),
        with_quarantine=os.fspath(corrupted),
        quarantined=tuple(sorted(Dataset(corrupted).quarantined)),
        scores={s.episode: (float(s.score), sorted(s.flags)) for s in scores},
    )
