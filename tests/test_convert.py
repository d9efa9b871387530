"""HDF5 <-> Knonik conversion on small synthetic LIBERO-layout files."""

from __future__ import annotations

import json
import os
import re
import unicodedata
import warnings

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from knonik_torchrl.envs import hdf5
from knonik_torchrl.envs.convert import (
    _export_file_name,
    attrs_from_json,
    attrs_to_json,
    convert,
    export_hdf5,
)
from knonik_torchrl.errors import CorruptEpisodeError, EpisodeNotFoundError, SchemaMismatchError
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


def test_resume_skips_present_episodes(libero_dir, tmp_path, capsys):
    one = libero_dir / f"{TASK}_demo.hdf5"
    convert(one, tmp_path / "knk", preset="lossless", progress=False)
    assert len(Dataset(tmp_path / "knk")) == 2
    again = convert(libero_dir, tmp_path / "knk", preset="lossless", progress=False)
    assert (again.episodes, again.skipped) == (2, 2)
    assert len(Dataset(tmp_path / "knk")) == 4
    with pytest.raises(SchemaMismatchError,
                       match=re.escape("written with preset 'lossless', not 'lossy'")):
        convert(libero_dir, tmp_path / "knk", preset="lossy", progress=False)
    from knonik_torchrl.cli import main  # the command line reports it as one line, rc 2

    assert main(["convert", str(libero_dir), str(tmp_path / "knk"), "--preset", "lossy"]) == 2
    assert "written with preset 'lossless', not 'lossy'" in capsys.readouterr().err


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


def test_knonik_source_with_demo_ids_that_are_not_integers(tmp_path):
    """LIBERO's own names ("demo_0"), or any JSON value, failed int(demo_id) with a raw
    ValueError/TypeError; they convert, keep their value and resume."""
    from knonik_torchrl.format import DatasetWriter

    ids = ["demo_0", [3], 7, "7"]  # 7 and "7" are different demos
    with DatasetWriter(tmp_path / "src", preset="lossless") as w:
        for demo_id in ids:
            w.add_episode({"actions": np.zeros((5, 3))}, metadata={"demo_id": demo_id})
    assert convert(tmp_path / "src", tmp_path / "dst", progress=False).episodes == 4
    dst = Dataset(tmp_path / "dst")
    assert [dst.episode(i).metadata["demo_id"] for i in range(4)] == ids
    again = convert(tmp_path / "src", tmp_path / "dst", progress=False)
    assert again.episodes == 0 and len(Dataset(tmp_path / "dst")) == 4


def test_a_knonik_sources_quarantine_follows_its_episodes(libero_dir, tmp_path):
    """Converting a curated dataset (lossless -> lossy for training) dropped its
    quarantine list, so the episodes curated out were trained on again."""
    convert(libero_dir, tmp_path / "a", preset="lossless", progress=False)
    a = Dataset(tmp_path / "a")
    a.update_quarantine(add=[1, 3])
    convert(tmp_path / "a", tmp_path / "b", preset="lossless", progress=False)
    b = Dataset(tmp_path / "b")
    assert b.quarantined == {1, 3}
    assert [b.episode(i).metadata["demo_id"] for i in sorted(b.quarantined)] == [
        a.episode(i).metadata["demo_id"] for i in (1, 3)]
    a.update_quarantine(add=[0], remove=[3])  # resumed: entries are added, none released
    assert convert(tmp_path / "a", tmp_path / "b", preset="lossless", progress=False).episodes == 0
    assert Dataset(tmp_path / "b").quarantined == {0, 1, 3}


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


def _odd_attrs() -> dict:
    """Valid HDF5 attribute values that plain JSON cannot hold as they are."""
    return {
        "nan": np.float64("nan"), "inf": np.float32("-inf"),
        "ranges": np.array([[0.0, np.inf], [np.nan, -1.0]]),
        "cameras": np.array([b"agentview", b"robot0_eye_in_hand"]),  # fixed-length S
        "names": np.array(["a", "bc"], dtype=h5py.string_dtype()),  # variable-length
        "raw": np.bytes_(b"\xff\x00\xfe"), "z": np.complex64(1 - 2j), "ok": np.int16(-3),
    }


def _same_attr(a, b) -> bool:
    if isinstance(a, np.ndarray | np.generic):
        same = a.tolist() == b.tolist() if a.dtype.kind == "O" else a.tobytes() == b.tobytes()
        return type(a) is type(b) and a.dtype == b.dtype and np.shape(a) == np.shape(b) and same
    return type(a) is type(b) and a == b


def test_attrs_json_keeps_nan_byte_strings_and_complex_exactly():
    attrs = _odd_attrs()
    back = attrs_from_json(json.loads(json.dumps(attrs_to_json(attrs), allow_nan=False)))
    assert {k: _same_attr(v, back[k]) for k, v in attrs.items()} == dict.fromkeys(attrs, True)
    plain = attrs_from_json(attrs_to_json({"b": b"\xff", "t": b"text"}))
    assert plain == {"b": b"\xff", "t": "text"}  # Python bytes of text: kept as text


def test_convert_and_export_keep_odd_attributes(tmp_path):
    src = tmp_path / "src" / "odd_demo.hdf5"
    src.parent.mkdir()
    with h5py.File(src, "w") as f:
        for where in ("data", "data/demo_0"):
            f.require_group(where).attrs.update(_odd_attrs())
        f["data/demo_0/actions"] = np.zeros((4, 7))
    convert(src.parent, tmp_path / "knk", preset="lossless", progress=False, workers=1)
    export_hdf5(tmp_path / "knk", tmp_path / "out", progress=False)
    (out,) = (tmp_path / "out").glob("*.hdf5")
    with h5py.File(out) as f:
        for where in ("data", "data/demo_0"):
            got = dict(f[where].attrs)
            for k, v in _odd_attrs().items():
                assert _same_attr(v, got[k]), (where, k, got[k])


# --- hostile names: export stays inside its directory, never replaces silently --------
def _small_episode(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "actions": rng.normal(size=(5, 7)),
        "obs/agentview_rgb": rng.integers(0, 256, (5, 8, 8, 3), dtype=np.uint8),
        "rewards": np.arange(5, dtype=np.uint8),
    }


def _dataset_with(path, entries) -> list[dict[str, np.ndarray]]:
    """Write one episode per metadata dict in ``entries``; returns the arrays written."""
    from knonik_torchrl.format import DatasetWriter

    written = []
    with DatasetWriter(path, preset="lossless") as w:
        for k, meta in enumerate(entries):
            arrays = _small_episode(k)
            w.add_episode(arrays, metadata=meta)
            written.append(arrays)
    return written


def _tree(root) -> dict[str, bytes]:
    """Every file under ``root`` (links not followed) with its bytes: a before/after snapshot."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(root))] = b"-> " + str(p.readlink()).encode()
        elif p.is_file():
            out[str(p.relative_to(root))] = p.read_bytes()
        else:
            out[str(p.relative_to(root))] = b"<dir>"
    return out


def _assert_demo_equals(path, demo, arrays):
    back = hdf5.read_demo(path, demo)
    assert sorted(back) == sorted(arrays)
    for k, v in arrays.items():
        assert back[k].dtype == v.dtype and back[k].tobytes() == v.tobytes(), (path, demo, k)


HOSTILE_NAMES = [
    ("../../escaped.hdf5", "escaped.hdf5"),
    ("<abs>", "abs.hdf5"),  # str(tmp_path / "abs.hdf5"): an absolute path
    ("a/../../b.hdf5", "b.hdf5"),
    ("x\x00y.hdf5", "x_y.hdf5"),
    ("sub/dir.hdf5", "dir.hdf5"),
    ("..\\..\\win.hdf5", "win.hdf5"),
    ("ctl\x1b[2J\n.hdf5", "ctl_[2J_.hdf5"),
    ("..", "pick_demo.hdf5"),  # nothing left: named after the task
    ("../.hidden", "hidden.hdf5"),
]


@pytest.mark.parametrize(
    "source_file, expected",
    HOSTILE_NAMES,
    ids=["dotdot", "absolute", "inner-dotdot", "nul", "separator", "backslash", "control",
         "only-dotdot", "hidden"],
)
def test_export_hostile_source_file_stays_inside(tmp_path, source_file, expected):
    if source_file == "<abs>":
        source_file = str(tmp_path / "abs.hdf5")
    meta = {"task": "pick", "demo_id": 3, "source_file": source_file}
    (arrays,) = _dataset_with(tmp_path / "ds", [meta])
    out = tmp_path / "x" / "y" / "out"
    out.mkdir(parents=True)
    before = _tree(tmp_path)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        files = export_hdf5(tmp_path / "ds", out, progress=False)
    after = _tree(tmp_path)
    outside = {k: v for k, v in after.items() if not k.startswith("x/y/out/")}
    assert outside == before, "export wrote outside its output directory"
    assert files == [out / expected]
    assert sorted(p.name for p in out.iterdir()) == [expected]
    _assert_demo_equals(out / expected, "demo_3", arrays)
    assert hdf5.read_file_attrs(out / expected)["task"] == "pick"
    assert [str(w.message) for w in record] == [
        f"{str(tmp_path / 'ds')!r} episodes [0]: source_file {source_file!r} is not a plain "
        f"file name; exporting them to {str(out / expected)!r}"
    ]


def test_export_writes_num_samples_for_episodes_from_any_writer(tmp_path):
    """robomimic's SequenceDataset reads a demo's length from its num_samples attribute."""
    written = _dataset_with(tmp_path / "ds", [{"demo_id": 0}, {"demo_id": 1}])
    (path,) = export_hdf5(tmp_path / "ds", tmp_path / "out", progress=False)
    for demo, arrays in zip(("demo_0", "demo_1"), written, strict=True):
        assert hdf5.read_demo_attrs(path, demo)["num_samples"] == len(arrays["actions"])


def test_export_fallback_and_overlong_names(tmp_path):
    long_name = "é" * 300 + ".hdf5"  # 600 bytes: over every file system's name limit
    entries = [
        {"task_id": 3, "demo_id": 0, "source_file": ""},  # empty, no task: task_XX
        {"task": "../../t", "demo_id": 0},  # no source_file: from the (hostile) task
        {"demo_id": 0, "source_file": long_name},
        {"demo_id": 0, "source_file": long_name[:-5] + "x.hdf5"},  # same truncated prefix
    ]
    written = _dataset_with(tmp_path / "ds", entries)
    out = tmp_path / "out"
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        files = export_hdf5(tmp_path / "ds", out, progress=False)
    assert [p.parent for p in files] == [out] * 4
    assert [p.name for p in files[:2]] == ["task_03.hdf5", "t_demo.hdf5"]
    for p in files[2:]:
        assert p.name.startswith("é" * 50) and p.suffix == ".hdf5"
        assert len(p.name.encode()) <= 200
    assert len({p.name for p in files}) == 4
    for p, arrays in zip(files, written, strict=True):
        _assert_demo_equals(p, "demo_0", arrays)
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in files)
    # the empty source_file takes the documented default: only the other three warn
    assert [str(w.message).split(": ")[1].split(" ")[0] for w in record] == [
        "task", "source_file", "source_file"
    ]


def test_export_colliding_names_keep_every_group(tmp_path):
    entries = [
        {"demo_id": 0, "source_file": "../x.hdf5"},  # hostile, first: sanitises to x.hdf5
        {"demo_id": 0, "source_file": "x.hdf5"},  # honest names keep their file
        {"demo_id": 1, "source_file": "x.hdf5"},
        {"demo_id": 0, "source_file": "./x.hdf5"},
        {"demo_id": 1, "source_file": "y.hdf5", "hdf5_demo": "/evil"},  # HDF5 path escape
        {"demo_id": 1, "source_file": "y.hdf5"},  # the same demo twice
    ]
    written = _dataset_with(tmp_path / "ds", entries)
    out = tmp_path / "out"
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        files = export_hdf5(tmp_path / "ds", out, progress=False)
    assert sorted(p.name for p in files) == ["x-2.hdf5", "x-3.hdf5", "x.hdf5", "y.hdf5"]
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in files)
    assert hdf5.list_demos(out / "x.hdf5") == ["demo_0", "demo_1"]
    _assert_demo_equals(out / "x.hdf5", "demo_0", written[1])
    _assert_demo_equals(out / "x.hdf5", "demo_1", written[2])
    _assert_demo_equals(out / "x-2.hdf5", "demo_0", written[0])
    _assert_demo_equals(out / "x-3.hdf5", "demo_0", written[3])
    import h5py

    with h5py.File(out / "y.hdf5", "r") as f:
        assert sorted(f) == ["data"] and sorted(f["data"]) == ["demo_1", "demo_2"]
    _assert_demo_equals(out / "y.hdf5", "demo_1", written[4])
    _assert_demo_equals(out / "y.hdf5", "demo_2", written[5])
    assert sorted(str(w.message).split(": ", 1)[1] for w in record) == sorted([
        f"source_file '../x.hdf5' is not a plain file name; exporting them to "
        f"{str(out / 'x-2.hdf5')!r}",
        f"source_file './x.hdf5' is not a plain file name; exporting them to "
        f"{str(out / 'x-3.hdf5')!r}",
        f"demo group '/evil' is not a demo group name; writing it as data/demo_1 of "
        f"{str(out / 'y.hdf5')!r}",
        f"demo group 'demo_1' is taken by another episode of the file; writing it as "
        f"data/demo_2 of {str(out / 'y.hdf5')!r}",
    ])


def test_export_refuses_to_replace_without_overwrite(tmp_path, capsys):
    from knonik_torchrl.cli import main
    from knonik_torchrl.errors import DatasetExistsError

    meta = {"task": "pick", "demo_id": 0, "source_file": "pick_demo.hdf5"}
    (arrays,) = _dataset_with(tmp_path / "knk", [meta])
    src, out = str(tmp_path / "knk"), tmp_path / "out"
    (first,) = export_hdf5(src, out, progress=False)
    first.write_bytes(b"precious")
    with pytest.raises(
        DatasetExistsError,
        match=re.escape(f"{str(first)!r} already exists; not replacing it: pass --overwrite"),
    ):
        export_hdf5(src, out, progress=False)
    assert first.read_bytes() == b"precious"
    assert main(["export-hdf5", src, str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err and first.read_bytes() == b"precious"
    assert export_hdf5(src, out, overwrite=True, progress=False) == [first]
    _assert_demo_equals(first, "demo_0", arrays)
    first.write_bytes(b"precious")
    assert main(["export-hdf5", src, str(out), "--overwrite"]) == 0
    _assert_demo_equals(first, "demo_0", arrays)
    # a (dangling) link at the output name counts as an existing file, and is never followed
    first.unlink()
    target = tmp_path / "elsewhere.hdf5"
    first.symlink_to(target)
    with pytest.raises(DatasetExistsError, match=re.escape("pass --overwrite")):
        export_hdf5(src, out, progress=False)
    export_hdf5(src, out, overwrite=True, progress=False)
    assert not target.exists() and not first.is_symlink()
    _assert_demo_equals(first, "demo_0", arrays)
    assert sorted(p.name for p in out.iterdir()) == ["pick_demo.hdf5"]


_NAME_PIECES = st.sampled_from(
    ["..", "../", "/", "\\", ".", "\x00", "\x1b", "\n", "\u202e", "\ud800", " ", ".hdf5",
     ".h5", "a", "é" * 20, "demo"]
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(_NAME_PIECES, st.characters()), max_size=60).map("".join))
def test_export_file_name_is_always_one_plain_component(raw):
    name = _export_file_name(raw)
    if name is None:
        return
    assert "/" not in name and "\\" not in name and "\x00" not in name
    assert not name.startswith(".") and name not in ("", ".", "..")
    assert all(unicodedata.category(c)[0] != "C" for c in name)
    assert len(name.encode("utf-8")) <= 200 and name.endswith((".hdf5", ".h5"))
    assert os.path.basename(os.path.normpath(os.path.join("/out", name))) == name
    assert os.path.dirname(os.path.normpath(os.path.join("/out", name))) == "/out"
    assert _export_file_name(name) == name  # a plain name is kept as it is


# --- hostile HDF5 sources: convert reads only what the file itself holds -------------
def _hostile_file(path, kind, secret):
    import h5py

    ep = _small_episode(0)
    hdf5.write_demos(path, {"demo_0": (ep, {})})
    with h5py.File(path, "a") as f:
        g = f["data/demo_0"]
        if kind == "external-storage":  # raw bytes of another file, named in the file
            g.create_dataset("obs/stolen", shape=(5, 4), dtype="u1",
                             external=[(str(secret), 0, 20)])
        elif kind == "external-link":
            g["obs/linked"] = h5py.ExternalLink(str(secret.with_suffix(".h5")), "/x")
        elif kind == "soft-link-loop":
            g["obs/loop"] = h5py.SoftLink("/data")
        elif kind == "virtual":
            layout = h5py.VirtualLayout(shape=(5,), dtype="i8")
            layout[:] = h5py.VirtualSource(str(secret.with_suffix(".h5")), "x", shape=(5,))
            g.create_virtual_dataset("obs/virtual", layout)
        elif kind == "data-link":
            del f["data"]
            f["data"] = h5py.ExternalLink(str(secret.with_suffix(".h5")), "/data")


@pytest.mark.parametrize(
    "kind, key",
    [("external-storage", "data/demo_0/obs/stolen"), ("external-link", "data/demo_0/obs/linked"),
     ("soft-link-loop", "data/demo_0/obs/loop"), ("virtual", "data/demo_0/obs/virtual"),
     ("data-link", "data")],
)
def test_convert_refuses_data_from_outside_the_file(tmp_path, kind, key):
    import h5py

    secret = tmp_path / "secret" / "key.bin"
    secret.parent.mkdir()
    secret.write_bytes(b"SECRET-KEY-MATERIAL!")
    with h5py.File(secret.with_suffix(".h5"), "w") as f:
        f["x"] = np.arange(5)
        f.create_group("data/demo_0")["actions"] = np.zeros((5, 7))
    src = tmp_path / "src" / "t_demo.hdf5"
    src.parent.mkdir()
    _hostile_file(src, kind, secret)
    with pytest.raises(
        CorruptEpisodeError, match=re.escape(f"{str(src)!r} {key}: ")
    ) as info:
        convert(src, tmp_path / "knk", progress=False)
    assert "only arrays stored in the file itself" in str(info.value)
    assert not (tmp_path / "knk").exists()
