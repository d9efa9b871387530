"""HDF5 <-> Knonik conversion on small synthetic LIBERO-layout files."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from knonik_torchrl.envs import hdf5
from knonik_torchrl.envs.convert import attrs_from_json, attrs_to_json, convert, export_hdf5
from knonik_torchrl.errors import EpisodeNotFoundError
from knonik_torchrl.format import Dataset

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"


def _file_attrs(task: str = TASK) -> dict:
    return {
        "env_name": "Libero_Floor_Manipulation",
        "problem_info": json.dumps(
            {
                "problem_name": "libero_floor_manipulation",
                "language_instruction": task.replace("_", " "),
            }
        ),
        "bddl_file_name": f"/x/bddl_files/libero_object/{task}.bddl",
        "bddl_file_content": "(define (problem x))",
        "env_args": json.dumps({"type": 1}),
        "macros_image_convention": "opengl",
    }


@pytest.fixture(scope="module")
def libero_dir(tmp_path_factory, episode_factory):
    root = tmp_path_factory.mktemp("libero_src")
    for f, task in enumerate((TASK, "pick_up_the_milk_and_place_it_in_the_basket")):
        demos = {}
        for i in range(2):
            ep = episode_factory(length=12 + i, size=32, seed=10 * f + i)
            ep["phase"] = (np.arange(len(ep["actions"])) % 5).astype(np.int8)
            attrs = {"num_samples": np.int64(12 + i), "init_state": ep["states"][0]}
            demos[f"demo_{i}"] = (ep, attrs)
        hdf5.write_demos(root / f"{task}_demo.hdf5", demos, file_attrs=_file_attrs(task))
    return root


def _assert_files_equal(a, b):
    assert hdf5.list_demos(a) == hdf5.list_demos(b)
    for demo in hdf5.list_demos(a):
        x, y = hdf5.read_demo(a, demo), hdf5.read_demo(b, demo)
        assert sorted(x) == sorted(y)
        for k in x:
            assert x[k].dtype == y[k].dtype and x[k].shape == y[k].shape, k
            assert x[k].tobytes() == y[k].tobytes(), f"{demo}/{k} differs"
        xa, ya = hdf5.read_demo_attrs(a, demo), hdf5.read_demo_attrs(b, demo)
        assert sorted(xa) == sorted(ya)
        for k in xa:
            np.testing.assert_array_equal(xa[k], ya[k])
    fa, fb = hdf5.read_file_attrs(a), hdf5.read_file_attrs(b)
    assert {k: str(v) for k, v in fa.items()} == {k: str(v) for k, v in fb.items()}


def test_lossless_roundtrip_is_bit_exact(libero_dir, tmp_path):
    report = convert(libero_dir, tmp_path / "knk", preset="lossless", progress=False)
    assert report.episodes == 4 and report.skipped == 0
    assert report.raw_bytes > report.encoded_bytes > 0
    ds = Dataset(tmp_path / "knk")
    meta = ds.episode(0).metadata
    assert meta["task"] == TASK and meta["suite"] == "libero_object"
    assert meta["language_instruction"] == TASK.replace("_", " ")
    assert meta["demo_id"] == 0 and meta["source_file"] == f"{TASK}_demo.hdf5"
    assert "task_id" in meta
    files = export_hdf5(tmp_path / "knk", tmp_path / "back", progress=False)
    assert sorted(p.name for p in files) == sorted(p.name for p in libero_dir.iterdir())
    for f in files:
        _assert_files_equal(libero_dir / f.name, f)


def test_resume_skips_present_episodes(libero_dir, tmp_path):
    one = libero_dir / f"{TASK}_demo.hdf5"
    convert(one, tmp_path / "knk", preset="lossless", progress=False)
    assert len(Dataset(tmp_path / "knk")) == 2
    again = convert(libero_dir, tmp_path / "knk", preset="lossless", progress=False)
    assert (again.episodes, again.skipped) == (2, 2)
    assert len(Dataset(tmp_path / "knk")) == 4
    with pytest.raises(ValueError, match=re.escape("written with preset 'lossless', not 'lossy'")):
        convert(libero_dir, tmp_path / "knk", preset="lossy", progress=False)


def test_lossy_keeps_layout_and_non_image_arrays(libero_dir, tmp_path):
    convert(libero_dir, tmp_path / "lossy", preset="lossy", progress=False)
    files = export_hdf5(tmp_path / "lossy", tmp_path / "back", progress=False)
    for f in files:
        src = libero_dir / f.name
        for demo in hdf5.list_demos(src):
            x, y = hdf5.read_demo(src, demo), hdf5.read_demo(f, demo)
            for k in x:
                assert x[k].dtype == y[k].dtype and x[k].shape == y[k].shape
                if not k.endswith("_rgb"):
                    assert x[k].tobytes() == y[k].tobytes(), k


def test_knonik_to_knonik_and_parallel_workers(libero_dir, tmp_path):
    convert(libero_dir, tmp_path / "a", preset="lossless", workers=2, progress=False)
    report = convert(tmp_path / "a", tmp_path / "b", preset="lossy", progress=False)
    assert report.episodes == 4
    a, b = Dataset(tmp_path / "a"), Dataset(tmp_path / "b")
    assert [a.episode(i).metadata["demo_id"] for i in range(4)] == [
        b.episode(i).metadata["demo_id"] for i in range(4)
    ]
    assert a.read_episode(3)["actions"].tobytes() == b.read_episode(3)["actions"].tobytes()


def test_errors(tmp_path):
    with pytest.raises(EpisodeNotFoundError, match=re.escape("does not exist")):
        convert(tmp_path / "missing", tmp_path / "out", progress=False)
    with pytest.raises(EpisodeNotFoundError, match=re.escape("is not a Knonik dataset")):
        export_hdf5(tmp_path, tmp_path / "out", progress=False)


def test_attrs_json_roundtrip():
    attrs = {"s": "x", "i": np.int64(3), "f": np.float32(0.5), "a": np.arange(6.0).reshape(2, 3)}
    back = attrs_from_json(json.loads(json.dumps(attrs_to_json(attrs))))
    assert back["s"] == "x" and back["i"].dtype == np.int64 and back["f"].dtype == np.float32
    np.testing.assert_array_equal(back["a"], attrs["a"])
