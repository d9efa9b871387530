"""The Processing Agent: annotations of episodes and datasets."""

from __future__ import annotations

import json

import pytest
from curation_episodes import cached_episode, write_dataset
from test_curation_bddl import TEXT

from knonik_torchrl.curation import annotate_dataset, annotate_episode
from knonik_torchrl.curation.faults import fail_episode
from knonik_torchrl.format import Dataset


def _lowdim(ep):
    return {k: v for k, v in ep.items() if not k.endswith("_rgb")}


def test_annotation_of_a_scripted_episode():
    ann = annotate_episode(cached_episode(0), {"bddl_file_content": TEXT})
    assert [p["phase"] for p in ann["phases"]] == [
        "approach", "grasp", "transport", "release", "retreat"]
    assert ann["language_instruction"] == "Pick the alphabet soup and place it in the basket"
    assert ann["target_object"] == "alphabet soup" and ann["destination"] == "basket"
    assert "milk" in ann["objects"]
    assert ann["success"] is True and ann["tags"] == ["success"]
    assert ann["phase_log_agreement"]["matched"] == ann["phase_log_agreement"]["total"] == 4
    assert "grasps the alphabet soup" in ann["description"]
    json.dumps(ann)  # storable as metadata


def test_metadata_language_wins_and_failure_is_tagged():
    ann = annotate_episode(fail_episode(cached_episode(0), keep=0.4),
                           {"language_instruction": "put it away"}, bddl=TEXT)
    assert ann["language_instruction"] == "put it away"
    assert ann["success"] is False and "failure" in ann["tags"]
    assert "not_released" in ann["tags"]


def test_without_bddl():
    ann = annotate_episode(_lowdim(cached_episode(1)))
    assert ann["objects"] == [] and ann["target_object"] is None
    assert ann["language_instruction"] == ""


def test_annotate_dataset_stores_and_reads_only_what_it_needs(tmp_path, monkeypatch):
    eps = [_lowdim(cached_episode(s)) for s in range(3)]
    path = write_dataset(tmp_path / "ds", eps, metadata={"bddl_file_content": TEXT})
    seen = []
    original = Dataset.read_episode

    def spy(self, i, keys=None):
        seen.append(None if keys is None else tuple(keys))
        return original(self, i, keys)

    monkeypatch.setattr(Dataset, "read_episode", spy)
    anns = annotate_dataset(path)
    assert [a["episode"] for a in anns] == [0, 1, 2]
    assert all(k is not None and "states" not in k and "obs/joint_states" not in k for k in seen)
    stored = Dataset(path).episode(1).metadata["annotation"]
    assert stored["target_object"] == "alphabet soup"
    assert stored["phases"] == anns[1]["phases"]


def test_dry_run_stores_nothing(tmp_path):
    path = write_dataset(tmp_path / "ds", [_lowdim(cached_episode(0))])
    annotate_dataset(path, write=False, episodes=[0])
    assert "annotation" not in Dataset(path).episode(0).metadata


class _Echo:
    name = "echo"

    def __init__(self):
        self.calls = []

    def describe(self, frames, annotation):
        self.calls.append(len(frames))
        return f"{len(frames)} frames of {annotation['target_object']}"


def test_a_vision_language_describer_gets_key_frames(tmp_path):
    d = _Echo()
    ann = annotate_episode(cached_episode(0), bddl=TEXT, describer=d, key_frames=3)
    assert ann["description"] == "3 frames of alphabet soup" and ann["describer"] == "echo"


@pytest.mark.parametrize("keep", [0.1], ids=["before-grasp"])
def test_no_grasp_tag(keep):
    ann = annotate_episode(fail_episode(cached_episode(0), keep=keep))
    assert "no_grasp" in ann["tags"]


def test_bddl_from_the_first_episode_of_the_same_source_file(tmp_path):
    eps = [_lowdim(cached_episode(s)) for s in range(3)]
    metas = [{"source_file": "a.hdf5", "hdf5_file_attrs": {"bddl_file_content": TEXT}},
             {"source_file": "a.hdf5"}, {"source_file": "b.hdf5"}]
    path = write_dataset(tmp_path / "ds", eps, metadata=metas)
    anns = annotate_dataset(path, write=False)
    assert [a["target_object"] for a in anns] == ["alphabet soup", "alphabet soup", None]
    other = TEXT.replace("alphabet_soup", "ketchup").replace("alphabet soup", "ketchup")
    anns = annotate_dataset(path, write=False, bddl=other)
    assert [a["target_object"] for a in anns] == ["alphabet soup", "alphabet soup", "ketchup"]


def test_a_dataset_without_the_known_keys(tmp_path):
    import numpy as np

    T = 30
    ep = {"action": np.zeros((T, 4)), "obs/state": np.zeros((T, 5))}  # none of NEEDED_KEYS
    path = write_dataset(tmp_path / "ds", [ep])
    (ann,) = annotate_dataset(path, write=False)
    assert ann["phases"] == [{"phase": "approach", "start": 0, "end": T}]
    assert ann["tags"] == []  # no gripper signal: nothing says it never grasped


def test_a_describer_sees_the_first_camera_without_agentview(tmp_path):
    ep = cached_episode(0)
    ep["obs/front_image"] = ep.pop("obs/agentview_rgb")
    del ep["obs/eye_in_hand_rgb"]
    d = _Echo()
    assert annotate_episode(ep, describer=d, key_frames=2)["description"].startswith("2 frames")
    path = write_dataset(tmp_path / "ds", [ep])
    (ann,) = annotate_dataset(path, describer=d, write=False)
    assert ann["description"].startswith("4 frames")
