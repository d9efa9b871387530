"""What convert checks before it encodes: destination, source files and demos, resume keys,
robomimic filter keys and in-file links (small synthetic robomimic-layout files)."""

from __future__ import annotations

import re

import h5py
import numpy as np
import pytest

from knonik_torchrl.envs import hdf5
from knonik_torchrl.envs.convert import convert, export_hdf5
from knonik_torchrl.envs.convert_sources import FILTER_KEYS, FINGERPRINT, with_context
from knonik_torchrl.errors import (
    CorruptEpisodeError,
    DatasetExistsError,
    EpisodeNotFoundError,
    InvalidEpisodeError,
    SchemaMismatchError,
)
from knonik_torchrl.format import Dataset, DatasetWriter, encode_episode


def _demo(length: int, seed: int = 0, **extra: np.ndarray) -> dict[str, np.ndarray]:
    r = np.random.default_rng(seed)
    return {
        "actions": r.normal(size=(length, 7)).astype(np.float32),
        "obs/eef_pos": r.normal(size=(length, 3)),
        "rewards": np.zeros(length),
        **extra,
    }


def _write(path, demos, mask=None):
    """A robomimic-layout file written with h5py directly (no checks of ours)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for name, arrays in demos.items():
            g = data.create_group(name)
            for key, value in arrays.items():
                g.create_dataset(key, data=value)
        for name, members in (mask or {}).items():
            f.create_dataset(f"mask/{name}", data=np.array(members, dtype="S"))
    return path


def _convert(src, dst, **kw):
    return convert(src, dst, progress=False, **kw)


# --- 1. resume keys: file name, demo id and content fingerprint ----------------------
def test_a_different_file_with_the_same_name_is_converted_not_skipped(tmp_path):
    a = _write(tmp_path / "a" / "image.hdf5", {f"demo_{i}": _demo(4 + i, i) for i in (0, 3)})
    b = _write(tmp_path / "b" / "image.hdf5", {f"demo_{i}": _demo(4 + i, 10 + i) for i in (0, 1)})
    dst = tmp_path / "knk"
    first = _convert(a, dst)
    second = _convert(b, dst)
    assert (first.episodes, second.episodes, second.skipped) == (2, 2, 0)
    assert second.differing == [f"{b}:demo_0"]  # demo_0 of another image.hdf5
    assert "1 source demo(s) have the source_file and demo_id" in second.summary()
    ds = Dataset(dst)
    assert len(ds) == 4
    want = hdf5.read_demo(b, "demo_0")["actions"]
    assert ds.read_episode(2)["actions"].tobytes() == want.tobytes()
    # a rerun of either file resumes: everything is present
    for src in (a, b):
        again = _convert(src, dst)
        assert (again.episodes, again.skipped, again.differing) == (0, 2, [])
    assert len(Dataset(dst)) == 4


def test_resume_without_fingerprints_falls_back_to_name_demo_and_length(tmp_path):
    src = _write(tmp_path / "a" / "image.hdf5", {"demo_0": _demo(5), "demo_1": _demo(6, 1)})
    dst = tmp_path / "knk"
    with DatasetWriter(dst, preset="lossless") as w:  # as written before fingerprints
        meta = {"source_file": "image.hdf5", "demo_id": 0, "hdf5_demo": "demo_0"}
        w.add_encoded(encode_episode(hdf5.read_demo(src, "demo_0"), metadata=meta))
    assert FINGERPRINT not in Dataset(dst).episode(0).metadata
    report = _convert(src, dst)
    assert (report.episodes, report.skipped, report.differing) == (1, 1, [])
    other = _write(tmp_path / "b" / "image.hdf5", {"demo_0": _demo(7, 5)})  # other length
    report = _convert(other, dst)
    assert (report.episodes, report.skipped) == (1, 0)
    assert report.differing == [f"{other}:demo_0"]
    assert Dataset(dst).episode_lengths.tolist() == [5, 6, 7]


def test_fingerprint_identifies_content_from_metadata(tmp_path):
    one = _write(tmp_path / "one.hdf5", {"demo_0": _demo(5), "demo_1": _demo(5, 1)})
    scan = hdf5.scan_file(one)
    assert [d.name for d in scan.demos] == ["demo_0", "demo_1"]
    assert scan.demos[0].specs["actions"].shape == (5, 7)
    assert scan.demos[0].fingerprint != scan.demos[1].fingerprint
    assert hdf5.scan_file(one).demos[0].fingerprint == scan.demos[0].fingerprint  # stable
    same = _write(tmp_path / "copy.hdf5", {"demo_0": _demo(5)})
    assert hdf5.scan_file(same).demos[0].fingerprint == scan.demos[0].fingerprint
    dst = tmp_path / "knk"
    _convert(one, dst)
    assert Dataset(dst).episode(1).metadata[FINGERPRINT] == scan.demos[1].fingerprint


# --- 3. unreadable source files fail first, naming the file --------------------------
@pytest.mark.parametrize("kind", ["empty", "truncated", "not-hdf5"])
def test_an_unreadable_file_fails_before_anything_is_written(tmp_path, kind):
    src = tmp_path / "src"
    good = _write(src / "a_good.hdf5", {"demo_0": _demo(4)})
    bad = src / "b_bad.hdf5"
    content = {"empty": b"", "truncated": good.read_bytes()[:3000], "not-hdf5": b"hello" * 99}
    bad.write_bytes(content[kind])
    with pytest.raises(CorruptEpisodeError, match=re.escape(f"{str(bad)!r}: cannot be opened "
                                                            "as HDF5 (")) as info:
        _convert(src, tmp_path / "knk")
    assert "h5py: Unable to" in str(info.value)
    assert not (tmp_path / "knk").exists()
    with pytest.raises(CorruptEpisodeError, match=re.escape(f"{str(bad)!r}")):
        _convert(bad, tmp_path / "knk")


def add_damaged_chunk(src, demo="demo_0", steps=30):
    """Add ``data/<demo>/obs/blob``, a gzip key too large to be fingerprinted (read only
    when the demo is encoded), and damage its one chunk."""
    with h5py.File(src, "a") as f:
        f.create_dataset(f"data/{demo}/obs/blob", data=np.arange(steps * 4000, dtype=np.uint8)
                         .reshape(steps, 4000) % 7, compression="gzip", chunks=(steps, 4000))
        offset = f[f"data/{demo}/obs/blob"].id.get_chunk_info(0).byte_offset
    with open(src, "r+b") as f:
        f.seek(offset)
        f.write(b"\xff" * 64)


def test_a_damaged_chunk_is_named_with_file_demo_and_key(tmp_path):
    src = _write(tmp_path / "x.hdf5", {"demo_0": _demo(30)})
    add_damaged_chunk(src)
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            f"{str(src)!r} demo_0: key 'obs/blob' cannot be read (h5py: ")):
        _convert(src, tmp_path / "knk")


# --- 4. per-demo problems: named, and found before anything is encoded ---------------
@pytest.mark.parametrize(
    "bad, error, message",
    [
        (_demo(0), InvalidEpisodeError, "empty episode: every array has 0 steps"),
        ({"actions": np.zeros((4, 7), np.float32), "rewards": np.zeros(4)},
         SchemaMismatchError, "keys differ from "),
        ({**_demo(4), "obs/eef_pos": np.zeros((5, 3))}, InvalidEpisodeError,
         "ragged episode: key 'obs/eef_pos' has 5 steps but key 'actions' has 4"),
        ({**_demo(4), "actions": np.zeros((4, 7))}, SchemaMismatchError,
         "key 'actions' has dtype float64 with step shape (7,); "),
        ({**_demo(4), "obs/name": np.array([b"a"] * 4)}, InvalidEpisodeError,
         "key 'obs/name' has dtype |S1 and shape (4,); expected a numeric"),
        ({**_demo(4), "mask": np.ones(4, bool)}, InvalidEpisodeError,
         "key 'mask': 'mask' is a name"),
        ({**_demo(4), "obs/" + "k" * 300: np.zeros((4, 2))}, InvalidEpisodeError, "key 'obs/kkk"),
    ],
    ids=["zero-steps", "missing-key", "ragged", "dtype-change", "string", "reserved", "long-key"],
)
def test_demo_problems_name_file_and_demo_before_any_encode(tmp_path, bad, error, message):
    src = _write(tmp_path / "x.hdf5", {"demo_0": _demo(4), "demo_1": _demo(4, 1), "demo_2": bad})
    with pytest.raises(error, match=re.escape(f"{str(src)!r} demo_2: ")) as info:
        _convert(src, tmp_path / "knk")
    assert message in str(info.value)
    assert not (tmp_path / "knk").exists()  # refused before demo_0 was encoded


def test_demos_are_checked_against_the_destination_schema(tmp_path):
    dst = tmp_path / "knk"
    _convert(_write(tmp_path / "a.hdf5", {"demo_0": _demo(4)}), dst)
    other = _write(tmp_path / "b.hdf5", {"demo_0": {**_demo(4), "obs/eef_pos": np.zeros((4, 6))}})
    with pytest.raises(SchemaMismatchError, match=re.escape(
            f"{str(other)!r} demo_0: key 'obs/eef_pos' has dtype float64 with step shape (6,); "
            "the destination dataset's schema has dtype float64 with step shape (3,)")):
        _convert(other, dst)
    assert len(Dataset(dst)) == 1


def test_with_context_keeps_the_class_and_adds_the_prefix():
    exc = with_context(SchemaMismatchError("key 'a' differs"), "'x.hdf5' demo_3: ")
    assert type(exc) is SchemaMismatchError and str(exc) == "'x.hdf5' demo_3: key 'a' differs"
    named = InvalidEpisodeError("'x.hdf5' demo_3: empty")
    assert with_context(named, "'x.hdf5' demo_3: ") is named  # already named once
    missing = EpisodeNotFoundError("gone")
    assert with_context(missing, "'x.hdf5' demo_3: ") is missing  # an OSError keeps its errno


# --- 5. a file without demo groups is an error, not an empty dataset -----------------
@pytest.mark.parametrize("groups, held", [(("traj_0", "demo_1a", "Demo_2"),
                                           "its data group holds ['Demo_2', 'demo_1a', 'traj_0']"),
                                          ((), "its data group is empty")], ids=["odd", "empty"])
def test_no_demo_group_is_an_error_and_creates_nothing(tmp_path, groups, held):
    src = tmp_path / "src"
    _write(src / "a.hdf5", {"demo_0": _demo(4)})
    odd = _write(src / "b.hdf5", {g: _demo(4) for g in groups})
    with pytest.raises(EpisodeNotFoundError, match=re.escape(
            f"{str(odd)!r} holds no demo group: {held}; expected data/demo_<i> groups")):
        _convert(src, tmp_path / "knk")
    assert not (tmp_path / "knk").exists()


# --- 6. robomimic filter keys (mask/) survive convert and export ---------------------
def test_filter_keys_are_recorded_and_exported(tmp_path):
    src = _write(tmp_path / "image.hdf5", {f"demo_{i}": _demo(4, i) for i in (0, 3, 10)},
                 mask={"train": ["demo_0", "demo_10"], "valid": ["demo_3"]})
    _convert(src, tmp_path / "knk")
    ds = Dataset(tmp_path / "knk")
    assert [ds.episode(i).metadata[FILTER_KEYS] for i in range(3)] == [["train"], ["valid"],
                                                                       ["train"]]
    (out,) = export_hdf5(tmp_path / "knk", tmp_path / "back", progress=False)
    with h5py.File(out) as f:
        masks = {k: [n.decode() for n in f["mask"][k][()]] for k in f["mask"]}
    assert masks == {"train": ["demo_0", "demo_10"], "valid": ["demo_3"]}
    plain = _write(tmp_path / "plain" / "p.hdf5", {"demo_0": _demo(4)})  # no mask: no key
    _convert(plain, tmp_path / "knk2")
    assert FILTER_KEYS not in Dataset(tmp_path / "knk2").episode(0).metadata
    (out,) = export_hdf5(tmp_path / "knk2", tmp_path / "back2", progress=False)
    with h5py.File(out) as f:
        assert sorted(f) == ["data"]


def test_a_malformed_filter_key_is_named(tmp_path):
    src = _write(tmp_path / "x.hdf5", {"demo_0": _demo(4)})
    with h5py.File(src, "a") as f:
        f["mask/train"] = np.zeros((2, 2))
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            f"{str(src)!r} mask/train: expected a robomimic filter key, a 1-D array of demo "
            "group names, got dtype float64, shape (2, 2)")):
        _convert(src, tmp_path / "knk")


# --- 7. in-file soft and hard links to datasets are read as the dataset --------------
@pytest.mark.parametrize("kind", ["soft", "hard", "soft-outside-data"])
def test_in_file_links_to_datasets_are_read(tmp_path, kind):
    src = _write(tmp_path / "x.hdf5", {"demo_0": _demo(4), "demo_1": _demo(4, 1)})
    with h5py.File(src, "a") as f:
        for demo in ("demo_0", "demo_1"):
            g = f[f"data/{demo}"]
            if kind == "soft":
                g["obs/alias"] = h5py.SoftLink(f"/data/{demo}/obs/eef_pos")
            elif kind == "hard":
                g["obs/alias"] = g["obs/eef_pos"]
            else:
                f[f"shared/{demo}"] = np.full((4, 3), 7.0)
                g["obs/alias"] = h5py.SoftLink(f"/shared/{demo}")
    _convert(src, tmp_path / "knk")
    ep = Dataset(tmp_path / "knk").read_episode(1)
    want = np.full((4, 3), 7.0) if kind == "soft-outside-data" else ep["obs/eef_pos"]
    assert ep["obs/alias"].tobytes() == want.tobytes()


@pytest.mark.parametrize(
    "target, what",
    [("/nowhere", "an HDF5 soft link to '/nowhere', which does not exist"),
     ("/data/demo_0/obs", "an HDF5 soft link to the group '/data/demo_0/obs'")],
    ids=["dangling", "group"],
)
def test_soft_links_to_groups_or_nothing_are_refused(tmp_path, target, what):
    src = _write(tmp_path / "x.hdf5", {"demo_0": _demo(4)})
    with h5py.File(src, "a") as f:
        f["data/demo_0/link"] = h5py.SoftLink(target)
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            f"{str(src)!r} data/demo_0/link: {what}; ")):
        _convert(src, tmp_path / "knk")
    assert not (tmp_path / "knk").exists()


# --- 8. the destination is checked first ---------------------------------------------
def test_destination_that_cannot_be_a_dataset_is_refused_first(tmp_path):
    src = _write(tmp_path / "x.hdf5", {"demo_0": _demo(4)})
    afile = tmp_path / "a_file"
    afile.write_text("x")
    with pytest.raises(DatasetExistsError, match=re.escape(
            f"{str(afile)!r} is an existing file (or link), not a dataset directory")):
        _convert(src, afile)
    with pytest.raises(DatasetExistsError, match=re.escape(
            f"{str(afile / 'sub')!r} cannot be created: {str(afile)!r} is a file")):
        _convert(src, afile / "sub")
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "my_notes.txt").write_text("precious")
    with pytest.raises(DatasetExistsError, match=re.escape(
            f"{str(notes)!r} is a directory that is not a Knonik dataset (no manifest.json) "
            "and is not empty: it holds ['my_notes.txt']")):
        _convert(src, notes)
    assert sorted(p.name for p in notes.iterdir()) == ["my_notes.txt"]
    assert afile.read_text() == "x"
    empty = tmp_path / "empty"
    (empty / "episodes").mkdir(parents=True)  # what a crashed creation leaves is fine
    (empty / ".manifest.lock").write_bytes(b"")
    assert _convert(src, empty).episodes == 1
