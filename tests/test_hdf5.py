"""LIBERO-layout HDF5 reading and writing (synthetic files, no simulator)."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest

from knonik_torchrl.envs import hdf5
from knonik_torchrl.errors import CorruptEpisodeError, EpisodeNotFoundError, InvalidEpisodeError


def _demos(episode_factory, n=3):
    return {
        f"demo_{i}": (episode_factory(length=10 + i, size=16, seed=i), {"num_samples": 10 + i})
        for i in range(n)
    }


def test_write_read_roundtrip(tmp_path, episode_factory):
    demos = _demos(episode_factory)
    path = hdf5.write_demos(
        tmp_path / "t_demo.hdf5", demos, file_attrs={"problem_info": json.dumps({"a": 1})}
    )
    assert hdf5.is_hdf5(path)
    assert hdf5.list_demos(path) == ["demo_0", "demo_1", "demo_2"]
    attrs = hdf5.read_file_attrs(path)
    assert attrs["num_demos"] == 3 and attrs["total"] == 10 + 11 + 12
    assert json.loads(attrs["problem_info"]) == {"a": 1}
    for name, (arrays, demo_attrs) in demos.items():
        back = hdf5.read_demo(path, name)
        assert sorted(back) == sorted(arrays)
        for k, v in arrays.items():
            assert back[k].dtype == v.dtype and back[k].tobytes() == v.tobytes(), k
        assert hdf5.read_demo_attrs(path, name)["num_samples"] == demo_attrs["num_samples"]
    # nested groups, LIBERO's layout
    with h5py.File(path, "r") as f:
        assert f["data/demo_0/obs/agentview_rgb"].shape == (10, 16, 16, 3)


def test_list_demos_numeric_order(tmp_path, episode_factory):
    ep = episode_factory(length=4, size=8)
    path = hdf5.write_demos(tmp_path / "x.hdf5", {f"demo_{i}": (ep, {}) for i in (10, 2, 1)})
    assert hdf5.list_demos(path) == ["demo_1", "demo_2", "demo_10"]


def test_read_subset_and_missing(tmp_path, episode_factory):
    path = hdf5.write_demos(tmp_path / "x.hdf5", _demos(episode_factory, 1))
    assert list(hdf5.read_demo(path, "demo_0", keys=["actions"])) == ["actions"]
    with pytest.raises(EpisodeNotFoundError, match=re.escape("lacks keys ['nope']")):
        hdf5.read_demo(path, "demo_0", keys=["nope"])
    with pytest.raises(EpisodeNotFoundError, match=re.escape("has no group data/demo_7")):
        hdf5.read_demo(path, "demo_7")


def test_ragged_demo_rejected_and_nothing_written(tmp_path):
    bad = {"actions": np.zeros((5, 7)), "rewards": np.zeros(4, np.uint8)}
    target = tmp_path / "bad.hdf5"
    with pytest.raises(InvalidEpisodeError, match="share the leading time dimension"):
        hdf5.write_demos(target, {"demo_0": (bad, {})})
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_not_libero_layout(tmp_path):
    path = tmp_path / "other.hdf5"
    with h5py.File(path, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(CorruptEpisodeError, match=re.escape("has no 'data' group")):
        hdf5.list_demos(path)


def test_iter_hdf5_files(tmp_path, episode_factory):
    with pytest.raises(EpisodeNotFoundError, match="holds no"):
        hdf5.iter_hdf5_files(tmp_path)
    ep = episode_factory(length=4, size=8)
    for name in ("b.hdf5", "a.h5"):
        hdf5.write_demos(tmp_path / name, {"demo_0": (ep, {})})
    (tmp_path / "notes.txt").write_text("x")
    assert [p.name for p in hdf5.iter_hdf5_files(tmp_path)] == ["a.h5", "b.hdf5"]
    with pytest.raises(EpisodeNotFoundError, match="does not exist"):
        hdf5.iter_hdf5_files(tmp_path / "missing")


@pytest.mark.parametrize(
    "demo, key",
    [("/evil", "actions"), ("demo_0/obs", "actions"), (".", "actions"), ("", "actions"),
     ("demo_0", "/actions"), ("demo_0", "obs/./rgb"), ("demo_0", "obs//rgb")],
    ids=["absolute-demo", "nested-demo", "dot-demo", "empty-demo", "absolute-key",
         "dot-key", "empty-component-key"],
)
def test_write_demos_names_stay_inside_their_group(tmp_path, demo, key):
    target = tmp_path / "x.hdf5"
    with pytest.raises(InvalidEpisodeError, match=re.escape(f"{str(target)!r}")) as info:
        hdf5.write_demos(target, {demo: ({key: np.zeros((3, 2))}, {})})
    assert "expected" in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_write_demos_without_overwrite_keeps_existing_file(tmp_path, episode_factory):
    from knonik_torchrl.errors import DatasetExistsError

    target = tmp_path / "x.hdf5"
    target.write_bytes(b"precious")
    demos = _demos(episode_factory, 1)
    with pytest.raises(
        DatasetExistsError, match=re.escape(f"{str(target)!r} already exists; not replacing it")
    ):
        hdf5.write_demos(target, demos, overwrite=False)
    assert target.read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.hdf5"]  # no temporary left
    hdf5.write_demos(tmp_path / "new.hdf5", demos, overwrite=False)
    assert hdf5.list_demos(tmp_path / "new.hdf5") == ["demo_0"]
    hdf5.write_demos(target, demos)  # the default replaces, as before
    assert hdf5.list_demos(target) == ["demo_0"]


def test_write_demos_does_not_follow_a_planted_temporary_link(tmp_path, episode_factory):
    import os

    target = tmp_path / "out" / "x.hdf5"
    target.parent.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_bytes(b"precious")
    (target.parent / f".x.hdf5.tmp-{os.getpid()}").symlink_to(victim)
    hdf5.write_demos(target, _demos(episode_factory, 1))
    assert victim.read_bytes() == b"precious"
    assert hdf5.list_demos(target) == ["demo_0"]
    assert sorted(p.name for p in target.parent.iterdir()) == ["x.hdf5"]


def test_open_file_names_missing_and_unreadable_files(tmp_path):
    with pytest.raises(EpisodeNotFoundError, match=re.escape(
            f"{str(tmp_path / 'gone.hdf5')!r} does not exist; expected an HDF5 file")):
        hdf5.list_demos(tmp_path / "gone.hdf5")
    bad = tmp_path / "image.hdf5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 40)  # the signature, then nothing
    for read in (hdf5.list_demos, hdf5.read_file_attrs, hdf5.scan_file):
        with pytest.raises(CorruptEpisodeError, match=re.escape(
                f"{str(bad)!r}: cannot be opened as HDF5 (48 bytes; h5py: ")):
            read(bad)


def test_write_demos_writes_robomimic_filter_keys(tmp_path, episode_factory):
    demos = _demos(episode_factory, 3)
    path = hdf5.write_demos(tmp_path / "x.hdf5", demos,
                            masks={"train": ["demo_0", "demo_2"], "valid": ["demo_1"]})
    with h5py.File(path) as f:
        assert f["mask/train"][()].tolist() == [b"demo_0", b"demo_2"]
    scan = hdf5.scan_file(path)
    assert scan.filter_keys == {"train": ("demo_0", "demo_2"), "valid": ("demo_1",)}
    assert [d.filter_keys for d in scan.demos] == [("train",), ("valid",), ("train",)]
    with pytest.raises(InvalidEpisodeError, match=re.escape(
            "filter key mask/test lists ['demo_9'], which are not demos of the file")):
        hdf5.write_demos(tmp_path / "y.hdf5", demos, masks={"test": ["demo_9"]})
    with pytest.raises(InvalidEpisodeError, match=re.escape("filter key 'a/b' is not valid")):
        hdf5.write_demos(tmp_path / "y.hdf5", demos, masks={"a/b": ["demo_0"]})
    assert not (tmp_path / "y.hdf5").exists()
