"""The Score Agent: rate every episode of a dataset and quarantine the bad ones.

:func:`score_episodes` works on in-memory episodes (dicts of arrays);
:func:`score_dataset` reads a Knonik dataset, optionally in worker processes, and with
``write=True`` stores each score in the episode metadata (``metadata["curation"]``)
and the quarantine list in the manifest, which ``KnonikStorage(...,
exclude_quarantined=True)`` honours.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from knonik_torchrl.curation.completion import completion_score
from knonik_torchrl.curation.duplicates import Fingerprint, fingerprint, uniqueness_scores
from knonik_torchrl.curation.report import EpisodeScore, SubScore, selected_episodes
from knonik_torchrl.curation.sensors import camera_stats, sensor_score
from knonik_torchrl.curation.smoothness import smoothness_score
from knonik_torchrl.curation.thresholds import ScoreThresholds

__all__ = ["analyze_episode", "score_episodes", "score_dataset", "write_scores", "read_scores"]

METADATA_KEY = "curation"


def analyze_episode(
    arrays: Mapping[str, np.ndarray],
    metadata: Mapping[str, Any] | None = None,
    thresholds: ScoreThresholds | None = None,
) -> tuple[list[SubScore], Fingerprint]:
    """Every per-episode check, plus the fingerprint the duplicate search needs.

    Pure and picklable: this is what worker processes run.
    """
    th = thresholds or ScoreThresholds()
    stats = camera_stats(arrays)
    parts = [
        completion_score(arrays, metadata, th),
        smoothness_score(arrays, th),
        sensor_score(arrays, th, stats=stats),
    ]
    return parts, fingerprint(arrays, gray={k: s.gray for k, s in stats.items()})


def _combine(
    analyses: Sequence[tuple[list[SubScore], Fingerprint]], th: ScoreThresholds,
    indices: Sequence[int] | None = None,
) -> list[EpisodeScore]:
    uniq = uniqueness_scores([fp for _, fp in analyses], th)
    out = []
    for n, ((parts, _), u) in enumerate(zip(analyses, uniq, strict=True)):
        dup = u.measures.get("duplicate_of")
        idx = n if indices is None else indices[n]
        of = None if dup is None else (int(dup) if indices is None else indices[int(dup)])
        out.append(EpisodeScore.combine(idx, [*parts, u], quarantine=th.quarantine,
                                        duplicate_of=of))
    return out


def score_episodes(
    episodes: Iterable[Mapping[str, np.ndarray]],
    *,
    metadata: Sequence[Mapping[str, Any] | None] | None = None,
    thresholds: ScoreThresholds | None = None,
) -> list[EpisodeScore]:
    """Score in-memory episodes (each a dict of arrays keyed like a stored episode).

    Examples:
        >>> ep = {"actions": np.zeros((30, 7)), "rewards": np.r_[np.zeros(29), 1]}
        >>> [s.flags for s in score_episodes([ep, {k: v.copy() for k, v in ep.items()}])]
        [set(), {'exact_duplicate'}]
    """
    th = thresholds or ScoreThresholds()
    eps = list(episodes)
    metas = list(metadata) if metadata is not None else [None] * len(eps)
    return _combine([analyze_episode(e, m, th) for e, m in zip(eps, metas, strict=True)], th)


def _analyze_stored(
    args: tuple[str, int, ScoreThresholds, Mapping[str, Any] | None],
) -> tuple[list[SubScore], Fingerprint]:
    from functools import partial

    from knonik_torchrl.format import Dataset

    path, i, th, storage_options = args
    ds = _open(path, partial(Dataset, storage_options=storage_options))
    return analyze_episode(ds.read_episode(i), ds.episode(i).metadata, th)


_OPEN: dict[str, Any] = {}


def _open(path: str, cls: Any) -> Any:
    """One Dataset per worker process (reopening the manifest per episode is wasteful)."""
    ds = _OPEN.get(path)
    if ds is None:
        ds = _OPEN[path] = cls(path)
    return ds


def score_dataset(
    path: str | os.PathLike[str],
    *,
    thresholds: ScoreThresholds | None = None,
    write: bool = False,
    workers: int = 1,
    episodes: Sequence[int] | None = None,
    progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
    storage_options: Mapping[str, Any] | None = None,
) -> list[EpisodeScore]:
    """Score every episode of a Knonik dataset.

    Args:
        path: the dataset directory.

    Keyword Args:
        thresholds: the checks' thresholds (defaults: :class:`ScoreThresholds`).
        write: store ``metadata["curation"]`` per episode and replace the manifest's
            quarantine list with the quarantined episodes.
        workers: processes decoding and checking episodes in parallel (1 = in process).
        episodes: score only these indices (duplicates are then searched among them only).
        progress: wraps the per-episode iterator, e.g. ``lambda it, n: tqdm(it, total=n)``.
        storage_options: options of the filesystem of a dataset URL (``s3://``...).

    Returns:
        One :class:`EpisodeScore` per scored episode, in index order.

    Raises:
        EpisodeNotFoundError: ``path`` is not a dataset.
        ReadOnlyDatasetError: ``write=True`` on a dataset that cannot be written.
    """
    from knonik_torchrl.format import Dataset

    th = thresholds or ScoreThresholds()
    root = os.fspath(path)
    ds = Dataset(root, storage_options=storage_options)
    idx = selected_episodes(episodes, len(ds), repr(root))
    jobs = [(root, i, th, storage_options) for i in idx]
    wrap = progress or (lambda it, n: it)
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            analyses = list(wrap(pool.map(_analyze_stored, jobs, chunksize=4), len(jobs)))
    else:
        _OPEN[root] = ds
        try:
            analyses = [_analyze_stored(j) for j in wrap(jobs, len(jobs))]
        finally:
            _OPEN.pop(root, None)
    scores = _combine(analyses, th, idx)
    if write:
        write_scores(ds, scores)
    return scores


def write_scores(ds: Any, scores: Sequence[EpisodeScore]) -> None:
    """Store scores in episode metadata and the quarantine list in the manifest of ``ds``.

    Episodes not in ``scores`` keep their metadata and quarantine state.
    """
    ds.update_metadata_many({s.episode: {METADATA_KEY: s.to_metadata()} for s in scores})
    scored = {s.episode for s in scores}
    keep = {i for i in ds.quarantined if i not in scored}
    ds.set_quarantine(sorted(keep | {s.episode for s in scores if s.quarantined}))


def read_scores(path: str | os.PathLike[str]) -> dict[int, dict[str, Any]]:
    """The stored ``metadata["curation"]`` of every scored episode of a dataset."""
    from knonik_torchrl.format import Dataset

    ds = Dataset(os.fspath(path))
    out = {}
    for i in range(len(ds)):
        meta = ds.episode(i).metadata.get(METADATA_KEY)
        if meta is not None:
            out[i] = meta
    return out
