"""The Score Agent: rate every episode of a dataset and quarantine the bad ones.

:func:`score_episodes` works on in-memory episodes (dicts of arrays);
:func:`score_dataset` reads a Knonik dataset, optionally in worker processes, and with
``write=True`` stores each score in the episode metadata (``metadata["curation"]``)
and the quarantine list in the manifest, which ``KnonikStorage(...,
exclude_quarantined=True)`` honours.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from knonik_torchrl.curation.completion import completion_score
from knonik_torchrl.curation.duplicates import Fingerprint, fingerprint, uniqueness_scores
from knonik_torchrl.curation.report import EpisodeScore, SubScore, selected_episodes
from knonik_torchrl.curation.sensors import camera_stats, sensor_score
from knonik_torchrl.curation.smoothness import smoothness_score
from knonik_torchrl.curation.thresholds import (
    FLAG_THRESHOLDS,
    ScoreThresholds,
    ScoreThresholdWarning,
)
from knonik_torchrl.errors import CommitConflictError

__all__ = ["analyze_episode", "score_episodes", "score_dataset", "write_scores", "read_scores",
           "quarantined_by_score", "check_writable", "update_quarantine_by_hand"]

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
    return parts, _fingerprint(arrays, stats)


def _fingerprint(arrays: Mapping[str, np.ndarray],
                 stats: Mapping[str, Any] | None = None) -> Fingerprint:
    """The fingerprint of ``arrays`` made from the checks' grey thumbnails, as every
    fingerprint compared in one search must be."""
    stats = camera_stats(arrays) if stats is None else stats
    return fingerprint(arrays, gray={k: s.gray for k, s in stats.items()})


#: a flag on every one of at least this many scored episodes raises ScoreThresholdWarning
UNIFORM_FLAG_EPISODES = 3


def _combine(
    analyses: Sequence[tuple[list[SubScore], Fingerprint]], th: ScoreThresholds,
    indices: Sequence[int] | None = None, *, others: Mapping[int, Fingerprint] | None = None,
) -> list[EpisodeScore]:
    """Add the uniqueness sub-score and combine. ``others``: fingerprints of episodes not
    scored here that the scored ones are compared with too (they get no score)."""
    idx = list(range(len(analyses))) if indices is None else [int(i) for i in indices]
    prints = {i: fp for i, (_, fp) in zip(idx, analyses, strict=True)}
    prints.update({i: fp for i, fp in (others or {}).items() if i not in prints})
    order = sorted(prints)
    uniq = dict(zip(order, uniqueness_scores([prints[i] for i in order], th, episodes=order),
                    strict=True))
    out = []
    for i, (parts, _) in zip(idx, analyses, strict=True):
        u = uniq[i]
        dup = u.measures.get("duplicate_of")
        out.append(EpisodeScore.combine(i, [*parts, u], quarantine=th.quarantine,
                                        duplicate_of=None if dup is None else int(dup)))
    return out


def _warn_uniform_flags(scores: Sequence[EpisodeScore], *, stacklevel: int) -> None:
    """:class:`ScoreThresholdWarning` for each flag raised on every scored episode."""
    if len(scores) < UNIFORM_FLAG_EPISODES:
        return
    for flag in sorted(set.intersection(*(s.flags for s in scores))):
        fields = FLAG_THRESHOLDS.get(flag, ())
        setting = "--set value_ranges.KEY=LO,HI" if fields == ("value_ranges",) else (
            "--set NAME=VALUE")
        fix = (f"adjust {' or '.join(fields)} (ScoreThresholds; knonik score {setting}), or "
               if fields else "no threshold decides it: ")
        warnings.warn(
            f"{flag!r} flagged all {len(scores)} scored episodes (e.g. episode "
            f"{scores[0].episode}: {scores[0].reasons.get(flag, '')}): the thresholds most "
            "likely do not fit this dataset (other units, robot or task) rather than every "
            f"episode being bad; {fix}leave {flag} out of ScoreThresholds.quarantine "
            "(knonik score --quarantine FLAGS)",
            ScoreThresholdWarning, stacklevel=stacklevel + 1,
        )


def score_episodes(
    episodes: Iterable[Mapping[str, np.ndarray]],
    *,
    metadata: Sequence[Mapping[str, Any] | None] | None = None,
    thresholds: ScoreThresholds | None = None,
) -> list[EpisodeScore]:
    """Score in-memory episodes (each a dict of arrays keyed like a stored episode).

    Warns:
        ScoreThresholdWarning: one flag hit every episode (of at least three).

    Examples:
        >>> ep = {"actions": np.zeros((30, 7)), "rewards": np.r_[np.zeros(29), 1]}
        >>> [s.flags for s in score_episodes([ep, {k: v.copy() for k, v in ep.items()}])]
        [set(), {'exact_duplicate'}]
    """
    th = thresholds or ScoreThresholds()
    eps = list(episodes)
    metas = list(metadata) if metadata is not None else [None] * len(eps)
    scores = _combine([analyze_episode(e, m, th) for e, m in zip(eps, metas, strict=True)], th)
    _warn_uniform_flags(scores, stacklevel=2)
    return scores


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
        write: store ``metadata["curation"]`` per episode and update the manifest's
            quarantine list (see :func:`write_scores`: entries set by hand are kept).
            Checked before anything is scored: a dataset that cannot be written raises
            at once.
        workers: processes decoding and checking episodes in parallel (1 = in process).
        episodes: score only these indices. Duplicates are searched among them and,
            for an episode whose stored score names an earlier ``duplicate_of`` not
            among them, that episode too (re-read and compared with the current
            thresholds), so a partial re-score keeps a duplicate's verdict; duplicates
            of episodes outside ``episodes`` are not searched for otherwise (that would
            read every episode).
        progress: wraps the per-episode iterator, e.g. ``lambda it, n: tqdm(it, total=n)``.
        storage_options: options of the filesystem of a dataset URL (``s3://``...).

    Returns:
        One :class:`EpisodeScore` per scored episode, in index order.

    Raises:
        EpisodeNotFoundError: ``path`` is not a dataset.
        ReadOnlyDatasetError: ``write=True`` on a dataset that cannot be written.

    Warns:
        ScoreThresholdWarning: one flag hit every scored episode (of at least three).
    """
    from knonik_torchrl.format import Dataset

    th = thresholds or ScoreThresholds()
    root = os.fspath(path)
    ds = Dataset(root, storage_options=storage_options)
    idx = selected_episodes(episodes, len(ds), repr(root))
    if write:
        check_writable(root, storage_options)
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
    others = {j: _fingerprint(ds.read_episode(j)) for j in _unscored_originals(ds, idx)}
    scores = _combine(analyses, th, idx, others=others)
    _warn_uniform_flags(scores, stacklevel=2)
    if write:
        write_scores(ds, scores)
    return scores


def _curation(metadata: Mapping[str, Any]) -> Mapping[str, Any]:
    meta = metadata.get(METADATA_KEY)
    return meta if isinstance(meta, Mapping) else {}


def _stored(ds: Any, i: int) -> Mapping[str, Any]:
    return _curation(ds.episode(i).metadata)


def _unscored_originals(ds: Any, idx: Sequence[int]) -> list[int]:
    """Earlier episodes that the stored scores of ``idx`` name as ``duplicate_of``, and
    that are not among ``idx``."""
    chosen = set(idx)
    out = set()
    for i in idx:
        of = _stored(ds, i).get("duplicate_of")
        if isinstance(of, int) and not isinstance(of, bool) and 0 <= of < i and of not in chosen:
            out.add(of)
    return sorted(out)


def check_writable(path: str | os.PathLike[str],
                   storage_options: Mapping[str, Any] | None = None) -> None:
    """Fail early when a commit to the local dataset ``path`` could not be written.

    Takes the manifest lock as every commit does, and checks that the directories a
    commit writes (the dataset's and its ``segments/``) are writable. On an object store
    nothing is probed: a refused write there names the URL (``ObjectStoreAccessError``).

    Raises:
        ReadOnlyDatasetError: the lock file cannot be opened for writing, or a directory
            is not writable (names the path and the fix).
    """
    from knonik_torchrl.errors import ReadOnlyDatasetError
    from knonik_torchrl.format.dataset import _manifest_lock
    from knonik_torchrl.format.io import get_filesystem
    from knonik_torchrl.format.manifest import SEGMENTS_DIR

    fs, root = get_filesystem(path, storage_options)
    local = fs.local_path(root)
    if local is None:
        return
    with _manifest_lock(fs, root):
        for d in (local, os.path.join(local, SEGMENTS_DIR)):
            if os.path.isdir(d) and not os.access(d, os.W_OK):
                raise ReadOnlyDatasetError(
                    f"{d}: not writable by this user, so the dataset {local} cannot be "
                    "changed (scores, annotations and the quarantine list are commits to it): "
                    "make it writable, or copy the dataset somewhere writable and use the copy"
                )


#: Commits ``write_scores`` attempts when other writers keep changing the scored
#: episodes' place on the quarantine list between its read and its commit.
_SCORE_ATTEMPTS = 8


class _StaleView(Exception):
    """A scored episode's place on the list changed between the read and the commit."""


def quarantined_by_score(curation: Mapping[str, Any]) -> bool:
    """Whether the scorer put the episode on the quarantine list (its stored
    ``metadata["curation"]``): ``listed_by_score``, or, in records written before that
    field existed, ``quarantined``.

    Examples:
        >>> quarantined_by_score({"quarantined": True, "listed_by_score": False})
        False
        >>> quarantined_by_score({"quarantined": True}), quarantined_by_score({})
        (True, False)
    """
    by = curation.get("listed_by_score")
    return curation.get("quarantined") is True if by is None else by is True


def _listed_by_score(listed: bool, verdict: bool, stored: Mapping[str, Any]) -> bool:
    """Whether the scorer owns the episode's place on the list after its commit: it puts
    an unlisted episode there; a listed one keeps whoever listed it."""
    return verdict and (not listed or quarantined_by_score(stored))


def write_scores(ds: Any, scores: Sequence[EpisodeScore]) -> None:
    """Store scores in episode metadata and the quarantine list in the manifest of ``ds``.

    Episodes not in ``scores`` keep their metadata and quarantine state. The new list
    holds every episode the scores quarantine, plus each listed episode the scores do
    not quarantine that the scorer did not put there. Each record says whether it did
    (``metadata["curation"]["listed_by_score"]``: True when the episode was not listed
    before the scorer quarantined it; an episode listed by hand, with
    :func:`update_quarantine_by_hand` or ``knonik quarantine --add``, stays the hand's
    even when a score agrees, also one the scorer had listed first). Only the scorer's
    own earlier verdicts are released; take a manual entry out with
    ``Dataset.update_quarantine(remove=...)``.

    One commit, derived from the manifest as it is when the commit is made, so an entry
    another writer added meanwhile is kept; if another writer changed a scored episode's
    place on the list since this call read it (which the records depend on), it reads
    again and retries.

    Raises:
        CommitConflictError: other writers changed the scored episodes' entries at every
            one of a few attempts.
    """
    scored = {s.episode for s in scores}
    verdicts = {s.episode for s in scores if s.quarantined}

    def owners(listed: frozenset[int], stored: Callable[[int], Mapping[str, Any]]) -> dict:
        return {s.episode: _listed_by_score(s.episode in listed, s.quarantined,
                                            stored(s.episode)) for s in scores}  # fmt: skip

    for _ in range(_SCORE_ATTEMPTS):
        # from this object's view; a stale one fails the rule's check, and the retry
        # sees the manifest update_metadata_many read again
        owned = owners(ds.quarantined, lambda i: _stored(ds, i))

        def rule(current: frozenset[int], episodes: Sequence[Any],
                 owned: dict = owned) -> frozenset[int]:  # fmt: skip
            if owners(current, lambda i: _curation(episodes[i].metadata)) != owned:
                raise _StaleView  # nothing committed: read again
            by_scorer = {i for i in current & scored
                         if quarantined_by_score(_curation(episodes[i].metadata))}
            return (current - by_scorer) | verdicts

        records = {s.episode: {METADATA_KEY: {**s.to_metadata(),
                                              "listed_by_score": owned[s.episode]}}
                   for s in scores}  # fmt: skip
        try:
            ds.update_metadata_many(records, quarantine=rule)
            return
        except _StaleView:
            continue
    raise CommitConflictError(
        f"{ds.path}: other writers changed the quarantine entries of the scored episodes "
        f"during each of {_SCORE_ATTEMPTS} attempts to store the scores; nothing was "
        "stored: run the scoring again when they are done"
    )


def update_quarantine_by_hand(
    ds: Any, add: Iterable[int] = (), remove: Iterable[int] = ()
) -> frozenset[int]:
    """:meth:`Dataset.update_quarantine <knonik_torchrl.format.Dataset.update_quarantine>`
    by hand (``knonik quarantine --add/--remove``): an added episode the scorer had
    listed already becomes the hand's entry (``listed_by_score`` False in its record), so
    a later :func:`write_scores` keeps it even when the scores no longer flag it.

    ``Dataset.update_quarantine`` alone leaves such an entry the scorer's (the format
    layer knows no curation records). Returns the new list.

    Raises:
        TypeError / IndexError / InvalidArgumentError: as ``Dataset.update_quarantine``.
        CommitConflictError: other writers changed those episodes' records at every one of
            a few attempts (the list change itself is committed).
    """
    adding = list(add)
    ds.update_quarantine(add=adding, remove=remove)  # checks the ids; commits a change
    wanted = {int(i) for i in adding}
    for _ in range(_SCORE_ATTEMPTS):
        ds.refresh()
        owned = {i: dict(_stored(ds, i)) for i in sorted(wanted)
                 if i in ds.quarantined and quarantined_by_score(_stored(ds, i))}
        if not owned:
            return ds.quarantined

        def rule(current: frozenset[int], episodes: Sequence[Any],
                 owned: dict = owned) -> frozenset[int]:  # fmt: skip
            if any(dict(_curation(episodes[i].metadata)) != c for i, c in owned.items()):
                raise _StaleView  # a record changed since the read: read again
            return current | set(owned)  # listed again if released meanwhile

        records = {i: {METADATA_KEY: {**c, "listed_by_score": False}} for i, c in owned.items()}
        try:
            ds.update_metadata_many(records, quarantine=rule)
            return ds.quarantined
        except _StaleView:
            continue
    raise CommitConflictError(
        f"{ds.path}: other writers changed the curation records of episodes "
        f"{sorted(wanted)} during each of {_SCORE_ATTEMPTS} attempts to make them hand "
        "entries; the quarantine list holds them, still marked as the scorer's: run the "
        "command again"
    )


def read_scores(
    path: str | os.PathLike[str], *, storage_options: Mapping[str, Any] | None = None
) -> dict[int, dict[str, Any]]:
    """The stored ``metadata["curation"]`` of every scored episode of a dataset.

    ``storage_options`` configure the filesystem of a dataset URL (``s3://``...).
    """
    from knonik_torchrl.format import Dataset

    ds = Dataset(os.fspath(path), storage_options=storage_options)
    out = {}
    for i in range(len(ds)):
        meta = ds.episode(i).metadata.get(METADATA_KEY)
        if meta is not None:
            out[i] = meta
    return out
