"""Score Agent end to end: clean episodes pass, every injected fault is caught with
the right reason, scores are stored and quarantined episodes listed in the manifest."""

from __future__ import annotations

import re

import numpy as np
import pytest
from curation_episodes import cached_episode, write_dataset

from knonik_torchrl.curation import ScoreThresholds, read_scores, score_dataset, score_episodes
from knonik_torchrl.curation.faults import FAULTS
from knonik_torchrl.format import Dataset

CLEAN = 12


@pytest.fixture(scope="module")
def clean():
    return [cached_episode(s) for s in range(CLEAN)]


def test_clean_episodes_are_not_flagged(clean):
    scores = score_episodes(clean)
    assert [s.flags for s in scores] == [set()] * CLEAN
    assert all(0.5 < s.score <= 1.0 and not s.quarantined for s in scores)
    assert all(set(s.subscores) == {"completion", "smoothness", "sensors", "uniqueness"}
               for s in scores)


@pytest.mark.parametrize("fault", sorted(FAULTS), ids=sorted(FAULTS))
def test_each_fault_is_caught_with_its_reason(clean, fault):
    inject, flag = FAULTS[fault]
    victim = 5
    eps = list(clean)
    if fault.endswith("duplicate"):
        eps.append(inject(clean[victim]))  # a copy added after its original
        bad = len(eps) - 1
    else:
        eps[victim] = inject(clean[victim])  # corrupted in place
        bad = victim
    scores = score_episodes(eps)
    assert scores[bad].flags == {flag}, scores[bad].reasons
    assert scores[bad].quarantined and scores[bad].score < 0.5
    assert all(not s.flags for i, s in enumerate(scores) if i != bad)
    if fault.endswith("duplicate"):
        assert scores[bad].duplicate_of == victim


def test_score_dataset_writes_metadata_and_quarantine(tmp_path, clean):
    eps = list(clean[:6])
    bad = {}
    for n, name in enumerate(sorted(FAULTS)):
        inject, flag = FAULTS[name]
        if name.endswith("duplicate"):
            eps.append(inject(clean[n]))
            bad[len(eps) - 1] = flag
        else:
            eps[n] = inject(clean[n])
            bad[n] = flag
    path = write_dataset(tmp_path / "ds", eps, preset="lossy")
    scores = score_dataset(path, write=True)
    assert {s.episode for s in scores if s.quarantined} == set(bad)
    for i, flag in bad.items():
        assert flag in scores[i].flags, (i, scores[i].reasons)
    ds = Dataset(path)
    assert ds.quarantined == frozenset(bad)
    stored = read_scores(path)
    assert sorted(stored) == list(range(len(eps)))
    assert stored[min(bad)]["quarantined"] is True
    assert stored[min(bad)]["flags"] == sorted(scores[min(bad)].flags)
    clean_ids = [i for i in range(len(eps)) if i not in bad]
    assert all(stored[i]["quarantined"] is False for i in clean_ids)
    # scoring again is deterministic and leaves the quarantine list as it is
    again = score_dataset(path, write=True)
    assert [(s.score, s.flags) for s in again] == [(s.score, s.flags) for s in scores]
    assert Dataset(path).quarantined == frozenset(bad)


def _no_cameras(ep):
    return {k: v for k, v in ep.items() if not k.endswith("_rgb")}


def test_workers_give_the_same_scores(tmp_path, clean):
    eps = [_no_cameras(e) for e in clean[:4]]
    eps.append(FAULTS["exact_duplicate"][0](eps[1]))
    path = write_dataset(tmp_path / "ds", eps)
    one = score_dataset(path)
    two = score_dataset(path, workers=2)
    assert [(s.score, s.flags, s.duplicate_of) for s in one] == [
        (s.score, s.flags, s.duplicate_of) for s in two]
    assert two[4].flags == {"exact_duplicate"} and two[4].duplicate_of == 1


def test_subset_of_episodes_keeps_other_quarantine(tmp_path, clean):
    eps = [FAULTS["failed_episode"][0](clean[0]), clean[1], clean[2]]
    path = write_dataset(tmp_path / "ds", [_no_cameras(e) for e in eps])
    score_dataset(path, write=True)
    assert Dataset(path).quarantined == {0}
    scores = score_dataset(path, write=True, episodes=[1, 2])
    assert [s.episode for s in scores] == [1, 2]
    assert Dataset(path).quarantined == {0}


def test_quarantine_only_chosen_flags(clean):
    eps = [clean[0], FAULTS["jittered_actions"][0](clean[1]), FAULTS["failed_episode"][0](clean[2])]
    th = ScoreThresholds(quarantine=frozenset({"task_failed"}))
    scores = score_episodes(eps, thresholds=th)
    assert [s.quarantined for s in scores] == [False, False, True]
    assert "jerky_actions" in scores[1].flags


def test_thresholds_are_configurable(clean):
    ep = FAULTS["jittered_actions"][0](clean[0], std=0.05)
    assert "jerky_actions" in score_episodes([ep])[0].flags
    loose = ScoreThresholds().replace(max_action_roughness=1.0)
    assert "jerky_actions" not in score_episodes([ep], thresholds=loose)[0].flags
    assert ScoreThresholds().replace(max_idle_steps=None).max_idle_steps == 60
    with pytest.raises(TypeError, match=re.escape("unknown threshold(s) ['max_jerk']")):
        ScoreThresholds().replace(max_jerk=1.0)


def test_failed_episode_allowed_when_success_not_required(clean):
    ep = FAULTS["failed_episode"][0](clean[0])
    th = ScoreThresholds(require_success=False)
    assert score_episodes([ep], thresholds=th)[0].flags == set()


def test_scores_are_deterministic_and_bounded(clean):
    eps = clean[:3] + [FAULTS["near_duplicate"][0](clean[0])]
    a, b = score_episodes(eps), score_episodes(eps)
    assert [(s.score, s.flags, s.subscores) for s in a] == [
        (s.score, s.flags, s.subscores) for s in b]
    assert all(0.0 <= s.score <= 1.0 for s in a)
    assert all(np.isfinite(v) for s in a for v in s.measures.values())


def test_quarantined_episodes_are_never_sampled(tmp_path, clean):
    pytest.importorskip("torchrl")
    from knonik_torchrl.storages import KnonikStorage

    eps = [_no_cameras(e) for e in clean[:3]]
    eps.insert(1, FAULTS["failed_episode"][0](eps[0]))
    path = write_dataset(tmp_path / "ds", eps)
    score_dataset(path, write=True)
    storage = KnonikStorage(path, cache="ram")
    assert storage.episode_lengths.tolist() == [len(eps[i]["actions"]) for i in (0, 2, 3)]
    everything = KnonikStorage(path, cache="ram", exclude_quarantined=False)
    assert len(everything.episode_lengths) == 4


def test_degenerate_episodes():
    assert score_episodes([]) == []
    one = {"actions": np.zeros((1, 7)), "obs/ee_pos": np.zeros((1, 3)), "rewards": np.ones(1)}
    flags = [s.flags for s in score_episodes([one, {k: v.copy() for k, v in one.items()}])]
    assert flags == [{"too_short"}, {"too_short", "exact_duplicate"}]
    dead = {"actions": np.full((12, 7), np.nan), "obs/ee_pos": np.full((12, 3), np.nan),
            "rewards": np.ones(12)}
    assert score_episodes([dead])[0].flags == {"nan_values"}
