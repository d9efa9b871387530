"""Duplicates: perceptual hashes, exact copies, near copies, distinct demos kept apart."""

from __future__ import annotations

import numpy as np
import pytest
from curation_episodes import cached_episode

from knonik_torchrl.curation.duplicates import (
    dhash,
    find_duplicates,
    fingerprint,
    uniqueness_scores,
)
from knonik_torchrl.curation.faults import exact_duplicate, near_duplicate
from knonik_torchrl.curation.thresholds import ScoreThresholds


def _bits(x):
    return int(bin(int(x)).count("1"))


def test_dhash_is_robust_to_noise_but_not_to_layout():
    frames = cached_episode(0)["obs/agentview_rgb"]
    rng = np.random.default_rng(0)
    noisy = np.clip(frames + rng.normal(0, 3, frames.shape) + 4, 0, 255).astype(np.uint8)
    h, hn = dhash(frames), dhash(noisy)
    assert h.dtype == np.uint64 and h.shape == (len(frames),)
    assert np.mean([_bits(a ^ b) for a, b in zip(h, hn, strict=True)]) < 4
    flipped = dhash(frames[:, :, ::-1])
    assert np.mean([_bits(a ^ b) for a, b in zip(h, flipped, strict=True)]) > 16


@pytest.mark.parametrize("kind", ["exact", "near"])
def test_the_later_copy_is_flagged(kind):
    eps = [cached_episode(s) for s in range(4)]
    copy = exact_duplicate(eps[2]) if kind == "exact" else near_duplicate(eps[2], seed=3)
    eps.insert(3, copy)
    matches, nearest = find_duplicates([fingerprint(e) for e in eps])
    assert list(matches) == [3]
    assert matches[3].of == 2 and matches[3].exact is (kind == "exact")
    scores = uniqueness_scores([fingerprint(e) for e in eps])
    assert f"{kind}_duplicate" in scores[3].reasons
    assert scores[3].value < 0.5
    assert all(not s.reasons for i, s in enumerate(scores) if i != 3)


def test_near_duplicate_with_time_shift():
    ep = cached_episode(1)
    shifted = near_duplicate(ep, trim=5)
    m, _ = find_duplicates([fingerprint(ep), fingerprint(shifted)])
    assert m[1].offset == -5 or m[1].offset == 5
    assert m[1].path_rms < 0.001


def test_distinct_demos_are_far_apart():
    prints = [fingerprint(cached_episode(s)) for s in range(16)]
    matches, nearest = find_duplicates(prints)
    assert matches == {}
    assert all(d > 2.0 for d in nearest.values())


def test_same_trajectory_with_other_frames_is_not_exact():
    ep = cached_episode(1)
    other = dict(ep, **{"obs/agentview_rgb": ep["obs/agentview_rgb"][::-1].copy()})
    m, _ = find_duplicates([fingerprint(ep), fingerprint(other)])
    assert 1 not in m or not m[1].exact


@pytest.mark.parametrize("shared", [["rewards"], ["rewards", "actions", "obs/ee_pos"]],
                         ids=["cameras-only", "same-lowdim"])
def test_a_copy_of_any_episode_sharing_its_arrays_is_exact(shared):
    """Episodes whose non-image arrays agree share one digest: a copy was compared only
    with the digest's first episode, so a copy of the second went unflagged (cameras
    only) or came out a near duplicate (same low-dim arrays)."""
    base = cached_episode(1)
    rng = np.random.default_rng(0)
    eps = []
    for _ in range(3):
        ep = {k: base[k] for k in shared}
        ep["obs/agentview_rgb"] = rng.integers(0, 256, base["obs/agentview_rgb"].shape,
                                               dtype=np.uint8)
        eps.append(ep)
    eps.append(exact_duplicate(eps[1]))
    matches, _ = find_duplicates([fingerprint(e) for e in eps])
    assert list(matches) == [3] and matches[3].of == 1 and matches[3].exact


def test_thresholds_control_near_duplicates():
    ep = cached_episode(1)
    copy = near_duplicate(ep, action_noise=0.002)
    prints = [fingerprint(ep), fingerprint(copy)]
    assert 1 in find_duplicates(prints)[0]
    strict = ScoreThresholds(near_duplicate_action=0.002)
    assert 1 not in find_duplicates(prints, strict)[0]


def test_fingerprints_of_other_layouts_are_not_compared():
    ep = cached_episode(0)
    lowdim = {k: v for k, v in ep.items() if not k.endswith("_rgb")}
    no_path = {k: v for k, v in lowdim.items() if k != "obs/ee_pos"}
    prints = [fingerprint(e) for e in (lowdim, no_path, near_duplicate(no_path), lowdim)]
    assert [fp.layout for fp in prints] == [("path", 3), ("actions", 7), ("actions", 7),
                                            ("path", 3)]
    matches, _ = find_duplicates(prints)
    assert sorted((i, m.of, m.exact) for i, m in matches.items()) == [
        (2, 1, False), (3, 0, True)]


def test_infinite_values_never_match_and_raise_no_numpy_warning():
    import warnings

    ep = {k: v for k, v in cached_episode(1).items() if not k.endswith("_rgb")}
    a = {k: v.copy() for k, v in ep.items()}
    a["obs/ee_pos"][20:23] = np.inf
    b = {k: v.copy() for k, v in ep.items()}
    b["obs/ee_pos"][20:23] = -np.inf
    b["actions"][5] = np.inf
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        matches, nearest = find_duplicates([fingerprint(ep), fingerprint(a), fingerprint(b)])
        scores = uniqueness_scores([fingerprint(ep), fingerprint(a), fingerprint(b)])
    assert 2 not in matches
    assert all(np.isfinite(v) for s in scores for v in s.measures.values())
