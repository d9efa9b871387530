"""Duplicate episodes: exact copies (same content digest) and near duplicates (aligned
end-effector paths, action sequences and perceptual frame hashes all within a threshold).

Each episode is reduced once to a small :class:`Fingerprint` (a digest, 64-bit
difference hashes of its frames, its path and actions as float32); the comparison of
all pairs then touches only fingerprints, so a 500-episode dataset compares in seconds.
Of two duplicates the later episode is flagged and the earlier one is kept. Episodes
are compared only with episodes of the same key layout (the same series, end-effector
path or actions, of the same width): a dataset mixing layouts compares each group
within itself. NaN/inf values (flagged ``nan_values`` by the sensor check) never match.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from knonik_torchrl.curation._signals import flat2d, resample, to_gray
from knonik_torchrl.curation.report import EXACT_DUPLICATE, NEAR_DUPLICATE, SubScore
from knonik_torchrl.curation.thresholds import ScoreThresholds, soft_score

__all__ = ["dhash", "Fingerprint", "fingerprint", "DuplicateMatch", "find_duplicates",
           "uniqueness_scores"]

_BITS = np.uint64(1) << np.arange(64, dtype=np.uint64)
_COARSE_POINTS = 32
#: mean hash distance (fraction of bits) of frames that differ only by codec noise
EXACT_FRAME_DISTANCE = 0.03


def dhash(frames: np.ndarray) -> np.ndarray:
    """64-bit difference hash per frame: (T, H, W[, C]) uint8 or (T, h, w) grey -> (T,) uint64.

    Each frame is averaged down to 8 x 9 grey cells; bit ``8 * r + c`` is set where cell
    ``(r, c)`` is brighter than its right neighbour. Robust to noise, brightness and
    codec artefacts; changes when the scene's layout does.

    Examples:
        >>> f = np.zeros((2, 16, 18), np.uint8); f[:, :, :9] = 200
        >>> [bin(int(h)).count("1") for h in dhash(f)]
        [16, 16]
    """
    g = to_gray(frames) if np.asarray(frames).ndim == 4 else np.asarray(frames, np.float32)
    t, h, w = g.shape
    rows = np.array_split(np.arange(h), 8)
    cols = np.array_split(np.arange(w), 9)
    cells = np.stack(
        [np.stack([g[:, r][:, :, c].mean(axis=(1, 2)) for c in cols], axis=1) for r in rows],
        axis=1,
    )  # (T, 8, 9)
    bits = (cells[:, :, :-1] > cells[:, :, 1:]).reshape(t, 64)
    return (bits.astype(np.uint64) * _BITS).sum(axis=1, dtype=np.uint64)


def _popcount(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.uint64)
    return np.unpackbits(x.view(np.uint8).reshape(*x.shape, 8), axis=-1).sum(axis=-1)


@dataclass
class Fingerprint:
    """What duplicate search keeps of one episode."""

    length: int
    digest: str
    hashes: dict[str, np.ndarray]  # camera key -> (T,) uint64, every frame
    path: np.ndarray | None  # (T, 3) float32 end-effector positions
    actions: np.ndarray | None  # (T, A) float32

    @property
    def coarse(self) -> np.ndarray | None:
        """The path (the actions without one) resampled to a fixed number of points, for
        the cheap first pass."""
        series = self.path if self.path is not None else self.actions
        if series is None or self.length == 0 or series.shape[1] == 0:
            return None
        with np.errstate(over="ignore", invalid="ignore"):  # inf: a huge, finite distance
            return resample(np.nan_to_num(series), _COARSE_POINTS).astype(np.float32).ravel()

    @property
    def layout(self) -> tuple[str, int]:
        """What :attr:`coarse` is made of: ``("path" | "actions" | "", width)``; only
        fingerprints of one layout are compared."""
        if self.path is not None:
            return ("path", int(self.path.shape[1]))
        if self.actions is not None:
            return ("actions", int(self.actions.shape[1]))
        return ("", 0)


def fingerprint(
    arrays: Mapping[str, np.ndarray], *, gray: Mapping[str, np.ndarray] | None = None
) -> Fingerprint:
    """Reduce an episode to its :class:`Fingerprint`.

    Args:
        arrays: the episode.

    Keyword Args:
        gray: already computed grey frames per camera key (saves a conversion).
    """
    from knonik_torchrl.curation.sensors import camera_keys

    cams = camera_keys(arrays)
    hashes = {k: dhash(gray[k] if gray is not None and k in gray else arrays[k]) for k in cams}
    # the digest covers every non-image array: lossy video decodes two encodings of the
    # same frames differently, so images are compared by hash distance instead
    h = hashlib.sha256()
    for k in sorted(arrays):
        if k not in cams:
            v = np.ascontiguousarray(arrays[k])
            h.update(k.encode() + str(v.dtype).encode() + str(v.shape).encode() + v.tobytes())
    length = len(next(iter(arrays.values()))) if arrays else 0
    path = arrays.get("obs/ee_pos")
    act = arrays.get("actions")
    return Fingerprint(
        length=length,
        digest=h.hexdigest(),
        hashes=hashes,
        path=None if path is None else flat2d(np.asarray(path, np.float32)),
        actions=None if act is None else flat2d(np.asarray(act, np.float32)),
    )


@dataclass(frozen=True)
class DuplicateMatch:
    """Episode ``episode`` duplicates the earlier episode ``of``.

    ``exact``: every non-image array is identical and the frames differ by at most
    codec noise (a lossy video codec does not decode two encodings of the same frames
    to the same pixels).
    """

    episode: int
    of: int
    exact: bool
    offset: int = 0
    path_rms: float = 0.0
    action_rms: float = 0.0
    frame_distance: float = 0.0
    distance: float = 0.0  # max of the three, each divided by its threshold


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    # inf - inf is NaN (set to 0), inf - x overflows to a huge distance: both handled
    with np.errstate(over="ignore", invalid="ignore"):
        d = np.nan_to_num(a.astype(np.float64) - b.astype(np.float64))
        return float(np.sqrt((d**2).sum(axis=1).mean())) if d.size else 0.0


def _ratio(value: float, limit: float) -> float:
    """``value / limit``; a limit of 0 matches only a distance of exactly 0."""
    if limit > 0:
        return value / limit
    return 0.0 if value <= 0 else math.inf


def _compare(a: Fingerprint, b: Fingerprint, th: ScoreThresholds) -> DuplicateMatch | None:
    """Best alignment of ``b`` against ``a`` within ``duplicate_shift`` steps."""
    best = None
    shortest = min(a.length, b.length)
    for off in sorted(range(-th.duplicate_shift, th.duplicate_shift + 1), key=abs):
        sa, sb = max(0, off), max(0, -off)
        n = min(a.length - sa, b.length - sb)
        if n < max(1, int(0.8 * shortest)):
            continue
        if a.path is not None and b.path is not None:
            path = _rms(a.path[sa : sa + n], b.path[sb : sb + n])
            key = path
        else:  # no end-effector path: align on the actions
            path = 0.0
            key = _rms(a.actions[sa : sa + n], b.actions[sb : sb + n]) if (
                a.actions is not None and b.actions is not None
                and a.actions.shape[1] == b.actions.shape[1]) else 0.0
        if best is None or key < best[5]:
            best = (off, path, sa, sb, n, key)
    if best is None:
        return None
    off, path, sa, sb, n, _ = best
    act = 0.0
    if a.actions is not None and b.actions is not None and a.actions.shape[1] == b.actions.shape[1]:
        act = _rms(a.actions[sa : sa + n], b.actions[sb : sb + n])
    frame = 0.0
    common = sorted(set(a.hashes) & set(b.hashes))
    if common:
        frame = float(np.mean([
            _popcount(a.hashes[k][sa : sa + n] ^ b.hashes[k][sb : sb + n]).mean() / 64.0
            for k in common
        ]))
    dist = max(_ratio(path, th.near_duplicate_path), _ratio(act, th.near_duplicate_action),
               _ratio(frame, th.near_duplicate_frame))
    return DuplicateMatch(-1, -1, False, off, path, act, frame, dist)


def _first_frames(fp: Fingerprint) -> tuple[Any, ...]:
    """``(digest, first frame hash per camera)``: episodes that may be exact copies."""
    return (fp.digest, *(int(fp.hashes[k][0]) if len(fp.hashes[k]) else -1
                         for k in sorted(fp.hashes)))


def find_duplicates(
    prints: Sequence[Fingerprint], thresholds: ScoreThresholds | None = None
) -> tuple[dict[int, DuplicateMatch], dict[int, float]]:
    """Compare every pair of fingerprints.

    Returns:
        ``(matches, nearest)``: ``matches[i]`` is the duplicate match of episode ``i``
        against an earlier episode (exact ones first, then the nearest near duplicate);
        ``nearest[i]`` is the smallest normalised distance of ``i`` to any earlier episode
        (1.0 is the near-duplicate threshold), for episodes that reached the fine pass.
    """
    th = thresholds or ScoreThresholds()
    matches: dict[int, DuplicateMatch] = {}
    nearest: dict[int, float] = {}
    # Same trajectory data (digest): exact when the frames agree up to codec noise. Many
    # episodes may share a digest (cameras only, or identical low-dim arrays), so each is
    # compared with the earlier ones whose first frames hash alike, then with the
    # digest's first episode (frames that differ by codec noise only).
    first_by_digest: dict[str, int] = {}
    by_frames: dict[tuple[Any, ...], list[int]] = {}
    for i, fp in enumerate(prints):
        j = first_by_digest.setdefault(fp.digest, i)
        bucket = by_frames.setdefault(_first_frames(fp), [])
        for k in dict.fromkeys([*bucket, j]):
            if k == i:
                continue
            m = _compare(prints[k], fp, th)
            if m is not None and m.offset == 0 and m.frame_distance <= EXACT_FRAME_DISTANCE:
                matches[i] = DuplicateMatch(i, k, True, frame_distance=m.frame_distance)
                nearest[i] = 0.0
                break
        bucket.append(i)
    coarse = [fp.coarse for fp in prints]
    groups: dict[tuple[str, int], tuple[list[int], list[np.ndarray]]] = {}
    for i, c in enumerate(coarse):
        if c is not None:
            have, rows = groups.setdefault(prints[i].layout, ([], []))
            have.append(i)
            rows.append(c)
    for (kind, _), (have, rows) in groups.items():
        _near_pass(prints, rows, have, kind == "path", th, matches, nearest)
    return matches, nearest


def _near_pass(prints: Sequence[Fingerprint], coarse: Sequence[np.ndarray],
               have: list[int], with_path: bool, th: ScoreThresholds,
               matches: dict[int, DuplicateMatch], nearest: dict[int, float]) -> None:
    """The near-duplicate search among fingerprints ``have`` of one layout (in place)."""
    lengths = np.array([fp.length for fp in prints])
    mat = np.stack(coarse).reshape(len(have), _COARSE_POINTS, -1)
    # cheap pass: paths resampled to a fixed length within 5 cm (what a shift of
    # duplicate_shift steps can add at a few cm per step), or actions within 10x threshold
    loose = max(0.05, 10 * th.near_duplicate_path) if with_path else max(
        0.5, 10 * th.near_duplicate_action)
    for row, i in enumerate(have):
        if i in matches or row == 0:
            continue
        with np.errstate(over="ignore", invalid="ignore"):  # inf/NaN: never below loose
            d = np.sqrt(((mat[:row] - mat[row]) ** 2).sum(axis=2).mean(axis=1))
        cand = [have[c] for c in np.flatnonzero(d < loose)
                if abs(int(lengths[have[c]]) - int(lengths[i])) <= 2 * th.duplicate_shift]
        for j in cand:
            m = _compare(prints[j], prints[i], th)
            if m is None:
                continue
            nearest[i] = min(nearest.get(i, np.inf), m.distance)
            if m.distance < 1.0 and (i not in matches or m.distance < matches[i].distance):
                matches[i] = DuplicateMatch(i, j, False, m.offset, m.path_rms, m.action_rms,
                                            m.frame_distance, m.distance)


def uniqueness_scores(
    prints: Sequence[Fingerprint], thresholds: ScoreThresholds | None = None,
    *, episodes: Sequence[int] | None = None,
) -> list[SubScore]:
    """Sub-score ``uniqueness`` per episode: 0 for an exact copy, below 0.5 (with
    ``near_duplicate``) for a near one, 1 for an episode far from every earlier one.

    ``episodes`` (increasing) are the episode ids of ``prints``, used in the reasons and
    in ``measures["duplicate_of"]`` (default: the positions)."""
    ids = list(range(len(prints))) if episodes is None else [int(e) for e in episodes]
    matches, nearest = find_duplicates(prints, thresholds)
    out = []
    for i in range(len(prints)):
        s = SubScore("uniqueness")
        s.ran("exact_duplicates")
        if prints[i].coarse is not None:
            s.ran("near_duplicates")
        if i in nearest and math.isfinite(nearest[i]):
            s.measure("nearest_distance", nearest[i])
            s.value = 1.0 - soft_score(nearest[i], 1.0) if nearest[i] > 0 else 0.0
        m = matches.get(i)
        if m is not None:
            of = ids[m.of]
            s.measure("duplicate_of", of)
            if m.exact:
                s.flag(EXACT_DUPLICATE, f"identical content to episode {of}")
            else:
                s.flag(NEAR_DUPLICATE, f"near duplicate of episode {of} (offset {m.offset} "
                       f"steps: path RMS {m.path_rms * 1000:.2f} mm, action RMS "
                       f"{m.action_rms:.4f}, frame hashes {m.frame_distance:.3f} of bits)",
                       value=s.value)
        out.append(s)
    return out
