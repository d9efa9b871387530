"""Score Agent end to end: clean episodes pass, every injected fault is caught with
the right reason, scores are stored and quarantined episodes listed in the manifest."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from curation_episodes import cached_episode, write_dataset

from knonik_torchrl.curation import (
    ScoreThresholds,
    read_scores,
    score_dataset,
    score_episodes,
    write_scores,
)
from knonik_torchrl.curation.faults import FAULTS
from knonik_torchrl.curation.scores import quarantined_by_score
from knonik_torchrl.errors import CommitConflictError, InvalidArgumentError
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


def test_full_rescore_keeps_a_manual_quarantine(tmp_path, clean):
    eps = [_no_cameras(e) for e in clean[:3]] + [FAULTS["failed_episode"][0](clean[3])]
    path = write_dataset(tmp_path / "ds", [_no_cameras(e) for e in eps])
    score_dataset(path, write=True)
    ds = Dataset(path)
    assert ds.quarantined == {3}
    ds.set_quarantine(sorted(ds.quarantined | {1}))  # by hand: episode 1 is bad somehow
    score_dataset(path, write=True)
    assert Dataset(path).quarantined == {1, 3}
    # the scorer's own verdict is released when the thresholds change, the manual one kept
    score_dataset(path, write=True, thresholds=ScoreThresholds(require_success=False))
    assert Dataset(path).quarantined == {1}
    assert read_scores(path)[1]["quarantined"] is False


def test_a_hand_entry_the_scorer_agrees_with_stays_the_hands(tmp_path, clean):
    eps = [_no_cameras(e) for e in clean[:3]] + [FAULTS["failed_episode"][0](clean[3])]
    path = write_dataset(tmp_path / "ds", [_no_cameras(e) for e in eps])
    Dataset(path).update_quarantine(add=[3])  # by hand, before any score
    score_dataset(path, write=True)  # the scorer flags episode 3 too
    stored = read_scores(path)[3]
    assert stored["quarantined"] is True and stored["listed_by_score"] is False
    assert not quarantined_by_score(stored)
    score_dataset(path, write=True)  # a listed episode keeps whoever listed it
    assert read_scores(path)[3]["listed_by_score"] is False
    score_dataset(path, write=True, thresholds=ScoreThresholds(require_success=False))
    assert Dataset(path).quarantined == {3}  # a passing rescore releases only its own
    Dataset(path).update_quarantine(remove=[3])
    score_dataset(path, write=True)  # unlisted: the scorer puts it there, and owns it
    assert read_scores(path)[3]["listed_by_score"] is True
    score_dataset(path, write=True, thresholds=ScoreThresholds(require_success=False))
    assert Dataset(path).quarantined == frozenset()


def test_write_scores_reads_again_when_a_scored_entry_changes_before_its_commit(
    tmp_path, clean, monkeypatch
):
    eps = [_no_cameras(e) for e in clean[:3]] + [FAULTS["failed_episode"][0](clean[3])]
    path = write_dataset(tmp_path / "ds", [_no_cameras(e) for e in eps])
    scores = score_dataset(path)
    scorer = Dataset(path)
    real = Dataset.update_metadata_many
    calls = []

    def meddling(self, updates, *, quarantine=None):
        calls.append(updates[3]["curation"]["listed_by_score"])
        if len(calls) == 1:  # `knonik quarantine --add 3` between the read and the commit
            Dataset(path).update_quarantine(add=[3])
        return real(self, updates, quarantine=quarantine)

    monkeypatch.setattr(Dataset, "update_metadata_many", meddling)
    write_scores(scorer, scores)
    assert calls == [True, False]  # the first attempt's records were stale: not committed
    assert Dataset(path).quarantined == {3}
    assert read_scores(path)[3]["listed_by_score"] is False

    def always(self, updates, *, quarantine=None):  # the entry changes at every attempt
        ds = Dataset(path)
        ds.update_quarantine(remove=[3]) if 3 in ds.quarantined else ds.update_quarantine(add=[3])
        return real(self, updates, quarantine=quarantine)

    monkeypatch.setattr(Dataset, "update_metadata_many", always)
    with pytest.raises(CommitConflictError, match=re.escape(
            "during each of 8 attempts to store the scores; nothing was stored")):
        write_scores(scorer, scores)


def test_write_scores_keeps_an_entry_added_after_the_scorer_read_the_list(tmp_path, clean):
    eps = [_no_cameras(e) for e in clean[:3]] + [FAULTS["failed_episode"][0](clean[3])]
    path = write_dataset(tmp_path / "ds", [_no_cameras(e) for e in eps])
    scorer = Dataset(path)  # opened before the hand edit below: its list is empty
    scores = score_dataset(path)
    Dataset(path).update_quarantine(add=[1])  # `knonik quarantine --add 1` meanwhile
    generation = json.loads((tmp_path / "ds" / "manifest.json").read_text())["generation"]
    write_scores(scorer, scores)
    assert Dataset(path).quarantined == {1, 3}
    assert read_scores(path)[3]["quarantined"] is True
    assert json.loads((tmp_path / "ds" / "manifest.json").read_text())["generation"] == (
        generation + 1)  # metadata and list in one commit


def test_rescoring_a_duplicate_alone_keeps_its_verdict(tmp_path, clean):
    eps = [clean[0], clean[1], FAULTS["exact_duplicate"][0](clean[0])]  # with cameras
    path = write_dataset(tmp_path / "ds", eps)
    score_dataset(path, write=True)
    assert Dataset(path).quarantined == {2}
    (again,) = score_dataset(path, write=True, episodes=[2])
    assert again.flags == {"exact_duplicate"} and again.duplicate_of == 0
    assert again.reasons["exact_duplicate"] == "identical content to episode 0"
    assert Dataset(path).quarantined == {2}
    # positions in a subset are not episode ids: the reason names the dataset's episode
    (_, dup) = score_dataset(path, episodes=[1, 2])
    assert dup.duplicate_of == 0


def test_a_flag_on_every_episode_warns():
    from knonik_torchrl.curation import ScoreThresholdWarning

    failed = [{"actions": np.full((20, 7), 0.1 * k), "rewards": np.zeros(20)} for k in range(3)]
    with pytest.warns(ScoreThresholdWarning, match=re.escape(
            "'task_failed' flagged all 3 scored episodes (e.g. episode 0: the task was not "
            "completed (rewards never positive)): the thresholds most likely do not fit this "
            "dataset (other units, robot or task) rather than every episode being bad; adjust "
            "require_success (ScoreThresholds; knonik score --set NAME=VALUE), or leave "
            "task_failed out of ScoreThresholds.quarantine")):
        score_episodes(failed)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", ScoreThresholdWarning)
        score_episodes(failed[:2])  # two episodes are too few to tell


def test_default_ranges_apply_only_to_libero_shapes():
    T = 20
    r = np.r_[np.zeros(T - 1), 1.0]
    wide = {"actions": np.full((T, 4), 2.5), "rewards": r}  # another robot, other units
    libero = {"actions": np.full((T, 7), 2.5), "rewards": r}
    assert "out_of_range" not in score_episodes([wide])[0].flags
    assert "out_of_range" in score_episodes([libero])[0].flags
    th = ScoreThresholds(value_ranges={"actions": (-2.0, 2.0)})  # explicit: any shape
    assert "out_of_range" in score_episodes([wide], thresholds=th)[0].flags


def test_scores_record_the_checks_that_ran(tmp_path, clean):
    from knonik_torchrl.curation import CHECKS

    full = score_episodes([clean[0]])[0]
    assert full.checked == sorted(set(CHECKS) - {"timestamps"})
    bare = score_episodes([{"action": np.zeros((20, 4)), "reward": np.ones(20)}])[0]
    assert "idle" not in bare.checked and "success" not in bare.checked
    assert bare.checked == ["exact_duplicates", "finite_values", "length"]
    path = write_dataset(tmp_path / "ds", [_no_cameras(clean[0])])
    score_dataset(path, write=True)
    assert "cameras" not in read_scores(path)[0]["checked"]
    assert "idle" in read_scores(path)[0]["checked"]


def test_empty_episodes_and_mixed_layouts_do_not_crash():
    empty = {"actions": np.zeros((0, 7)), "obs/ee_pos": np.zeros((0, 3)), "rewards": np.zeros(0)}
    assert score_episodes([empty])[0].flags == {"too_short", "task_failed"}
    with_path = {"actions": np.zeros((30, 7)), "obs/ee_pos": np.zeros((30, 3)),
                 "rewards": np.ones(30)}
    no_path = {"actions": np.zeros((30, 7)), "rewards": np.ones(30)}
    scores = score_episodes([with_path, no_path, {k: v.copy() for k, v in no_path.items()}])
    assert [s.flags for s in scores] == [set(), set(), {"exact_duplicate"}]
    assert scores[2].duplicate_of == 1


def test_repeated_flag_keeps_every_reason():
    ep = {"actions": np.zeros((20, 7)), "obs/ee_pos": np.zeros((20, 3)), "rewards": np.ones(20)}
    ep["actions"][3] = np.nan
    ep["obs/ee_pos"][5:7] = np.inf
    (s,) = score_episodes([ep])
    assert s.reasons["nan_values"] == (
        "actions: 1 steps with NaN/inf values (longest run steps 3-4); "
        "obs/ee_pos: 2 steps with NaN/inf values (longest run steps 5-7)")


@pytest.mark.parametrize(
    "field, value, error, message",
    [("max_idle_steps", -1, InvalidArgumentError,
      "ScoreThresholds.max_idle_steps=-1: expected a finite number >= 0"),
     ("jump_factor", float("nan"), InvalidArgumentError,
      "ScoreThresholds.jump_factor=nan: expected a finite number >= 0"),
     ("max_path_jerk", float("inf"), InvalidArgumentError,
      "ScoreThresholds.max_path_jerk=inf: expected a finite number >= 0"),
     ("min_length", "10", TypeError, "ScoreThresholds.min_length='10': expected int, got str"),
     ("value_ranges", {"actions": (1.0, -1.0)}, InvalidArgumentError,
      "ScoreThresholds.value_ranges['actions']=(1.0, -1.0): expected (low, high) with "
      "low <= high")],
    ids=["negative", "nan", "inf", "not-a-number", "reversed-range"],
)
def test_thresholds_refuse_bad_values(field, value, error, message):
    with pytest.raises(error, match=re.escape(message)):
        ScoreThresholds(**{field: value})


def test_hash_frames_is_gone():
    with pytest.raises(TypeError, match="hash_frames"):
        ScoreThresholds(hash_frames=16)  # documented but never used: removed


def test_a_read_only_dataset_fails_before_scoring(tmp_path, clean, monkeypatch):
    import errno
    import os

    from knonik_torchrl.curation import scores as scores_mod
    from knonik_torchrl.errors import ReadOnlyDatasetError

    path = write_dataset(tmp_path / "ds", [_no_cameras(clean[0])])
    real_open = os.open

    def refuse(file, flags, *args, **kwargs):  # what a read-only mount or another owner does
        if str(file).endswith(".manifest.lock"):
            raise PermissionError(errno.EROFS, "Read-only file system", str(file))
        return real_open(file, flags, *args, **kwargs)

    def never(*args):
        raise AssertionError("scored before the write check")

    monkeypatch.setattr(os, "open", refuse)
    monkeypatch.setattr(scores_mod, "_analyze_stored", never)
    lock = os.path.join(path, ".manifest.lock")
    with pytest.raises(ReadOnlyDatasetError, match=re.escape(
            f"{lock}: cannot open the manifest lock for writing (Read-only file system), so "
            f"the dataset {path} cannot be changed")):
        score_dataset(path, write=True)
    with pytest.raises(ReadOnlyDatasetError):
        Dataset(path).set_quarantine([0])
    monkeypatch.undo()
    assert len(score_dataset(path)) == 1  # a dry run needs no write access


@pytest.mark.parametrize(
    "ids, error, message",
    [([1.5], TypeError, "quarantine id 1.5 is a float, not an int; pass integer episode "
      "indices"),
     ([True], TypeError, "quarantine id True is a bool, not an int"),
     ([-1], IndexError, "quarantine id -1 out of range; the dataset has 2 episodes (ids 0..1)"),
     ([2], IndexError, "quarantine id 2 out of range")],
    ids=["float", "bool", "negative", "too-large"],
)
def test_set_quarantine_refuses_what_is_not_an_episode_id(tmp_path, clean, ids, error, message):
    path = write_dataset(tmp_path / "ds", [_no_cameras(clean[0])] * 2)
    ds = Dataset(path)
    ds.set_quarantine([np.int64(1)])
    with pytest.raises(error, match=re.escape(f"{path}: {message}")):
        ds.set_quarantine(ids)
    assert Dataset(path).quarantined == {1}
    with pytest.raises(TypeError, match=re.escape(f"{path}: episode 0.5 is a float, not an int")):
        ds.update_metadata(0.5, {"x": 1})  # type: ignore[arg-type]


def test_read_scores_of_a_url(clean):
    pytest.importorskip("fsspec")
    url = "memory://curation-read-scores/ds"
    write_dataset(url, [_no_cameras(clean[0]), _no_cameras(clean[1])])
    score_dataset(url, write=True, storage_options={})
    assert sorted(read_scores(url, storage_options={})) == [0, 1]
