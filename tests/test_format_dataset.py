"""Dataset / DatasetWriter / manifest / .knk episode files."""

from __future__ import annotations

import json
import os
import pickle
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from manifest_edits import edit_manifest, manifest_document

from knonik_torchrl.errors import (
    CorruptEpisodeError,
    DatasetExistsError,
    EpisodeNotFoundError,
    InvalidArgumentError,
    InvalidEpisodeError,
    SchemaMismatchError,
    UnknownCodecError,
    UnsupportedFormatVersionError,
)
from knonik_torchrl.format import (
    MANIFEST,
    ArraySpec,
    Dataset,
    DatasetWriter,
    EncodedEpisode,
    Preset,
    StreamPolicy,
    encode_episode,
    is_dataset,
)
from knonik_torchrl.format.codecs import Bytes, Zstd
from knonik_torchrl.format.dataset import read_episode_file
from knonik_torchrl.format.episode import ALIGNMENT, MAGIC, PREAMBLE_SIZE, header_json

FAST = Preset(
    "test-fast", rgb=StreamPolicy(((Bytes(), Zstd(3)),)), array=StreamPolicy(((Bytes(), Zstd(3)),))
)


def _assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert list(a) == list(b)
    for key in a:
        assert a[key].dtype == b[key].dtype, key
        assert a[key].shape == b[key].shape, key
        assert a[key].tobytes() == b[key].tobytes(), key


@pytest.fixture
def small_dataset(tmp_path, episode_factory):
    path = tmp_path / "ds"
    episodes = [episode_factory(length=n, size=16, seed=n) for n in (6, 9)]
    with DatasetWriter(path, preset=FAST) as w:
        for i, ep in enumerate(episodes):
            w.add_episode(ep, metadata={"task": "pick", "demo_id": i})
    return path, episodes


def test_round_trip_lossless(tmp_path, episode_factory):
    ep = episode_factory(length=12, size=32)
    with DatasetWriter(tmp_path / "ds", preset="lossless") as w:
        assert w.add_episode(ep, metadata={"task": "t", "language_instruction": "pick"}) == 0
    ds = Dataset(tmp_path / "ds")
    _assert_same(ds.read_episode(0), ep)
    assert ds.episode(0).metadata == {"task": "t", "language_instruction": "pick"}
    assert ds.schema["obs/agentview_rgb"] == ArraySpec("uint8", (32, 32, 3))
    assert ds.nbytes == os.path.getsize(ds.file(0))
    assert ds.raw_nbytes == sum(a.nbytes for a in ep.values())
    assert sum(ds.key_nbytes().values()) < ds.nbytes


def test_summary_and_subset(small_dataset):
    path, episodes = small_dataset
    ds = Dataset(path)
    assert len(ds) == 2 and ds.num_steps == 15
    assert ds.episode_lengths.dtype == np.int64 and ds.episode_lengths.tolist() == [6, 9]
    sub = ds.read_episode(1, keys=["actions", "obs/agentview_rgb"])
    assert list(sub) == ["actions", "obs/agentview_rgb"]
    np.testing.assert_array_equal(sub["actions"], episodes[1]["actions"])
    assert ds.read_episode(-1)["states"].shape == (9, 110)
    info = ds.episode(1)
    assert (info.length, info.file) == (9, "episodes/episode_000001.knk")
    assert info.metadata == {"task": "pick", "demo_id": 1}
    assert ds.cache_token(0) != ds.cache_token(1)
    assert ds.cache_token(0) == Dataset(path).cache_token(0)


def test_indices_must_be_integers_and_keys_a_list(small_dataset):
    path, episodes = small_dataset
    ds = Dataset(path)
    # numpy integers and 0-d integer tensors (anything with __index__) are indices
    np.testing.assert_array_equal(ds.read_episode(np.int64(1))["actions"], episodes[1]["actions"])
    assert ds.episode(np.uint8(0)).length == 6
    for bad, kind in [(1.9, "float"), (True, "bool"), ("1", "str"), (np.float64(0.0), "float64")]:
        with pytest.raises(TypeError, match=re.escape(f"{path}: episode {bad!r} is a {kind}, not")):
            ds.read_episode(bad)
    with pytest.raises(TypeError, match=re.escape(f"{path}: episode 0.5 is a float, not an int")):
        ds.update_metadata(0.5, {"x": 1})  # type: ignore[arg-type]
    # one str would iterate as characters ("no key 'a'")
    message = f"{path}: keys='actions' is a str; pass a list of keys, e.g. ['actions']"
    for call in (ds.read_episode, ds.decode_workspace):
        with pytest.raises(TypeError, match=re.escape(message)):
            call(0, keys="actions")
    with pytest.raises(TypeError, match=re.escape("keys='actions' is a str")):
        read_episode_file(ds.file(0), keys="actions")


def test_bool_bytes_other_than_0_and_1_are_stored_as_true(tmp_path):
    # .view(bool) of uint8 data: numpy reads every nonzero byte as True
    flags = np.frombuffer(bytes([0, 2, 1, 255, 0, 7]), np.bool_).reshape(3, 2)
    constant = np.frombuffer(bytes([3, 3, 3]), np.bool_).reshape(3, 1)  # one constant column
    with DatasetWriter(tmp_path / "ds", preset="lossless") as writer:
        writer.add_episode({"flags": flags, "contact": constant, "actions": np.zeros((3, 2))})
    out = Dataset(tmp_path / "ds").read_episode(0)
    np.testing.assert_array_equal(out["flags"], flags)
    np.testing.assert_array_equal(out["contact"], constant)
    assert out["flags"].view(np.uint8).tolist() == [[0, 1], [1, 1], [0, 1]]
    assert out["contact"].view(np.uint8).tolist() == [[1], [1], [1]]


def test_decode_workspace_from_the_manifest(tmp_path, episode_factory):
    from knonik_torchrl.format.codecs import chain_decode_workspace, chain_from_json

    with DatasetWriter(tmp_path / "ds", preset="lossless") as w:
        w.add_episode(episode_factory(length=12, size=32))
    ds = Dataset(tmp_path / "ds")
    info = ds.episode(0)
    key = "obs/agentview_rgb"
    spec = ArraySpec("uint8", (12, 32, 32, 3))
    one = info.key_nbytes[key] + chain_decode_workspace(chain_from_json(info.codecs[key]), spec)
    assert ds.decode_workspace(0, [key]) == one
    assert ds.decode_workspace(0, [key, "actions"]) == max(one, ds.decode_workspace(0, ["actions"]))
    assert ds.decode_workspace(0) >= info.nbytes  # the whole file is read at once
    with pytest.raises(KeyError, match=re.escape("no key 'obs/depth'")):
        ds.decode_workspace(0, ["obs/depth"])


def test_is_dataset_is_the_one_probe(small_dataset, tmp_path):
    path, _ = small_dataset
    assert is_dataset(path) and is_dataset(str(path)) and is_dataset(f"file://{path}")
    assert not is_dataset(f"memory://knonik-probe/{path.name}")  # an fsspec URL, no dataset
    (tmp_path / "empty").mkdir()
    (tmp_path / "dir_manifest" / MANIFEST).mkdir(parents=True)
    (tmp_path / "task0.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n")
    for other in ("missing", "empty", "dir_manifest", "task0.hdf5", f"ds/{MANIFEST}"):
        assert not is_dataset(tmp_path / other), other
    (path / MANIFEST).write_text("{not json")  # damaged, still a dataset: opening it says so
    assert is_dataset(path)
    with pytest.raises(CorruptEpisodeError, match=re.escape("corrupt manifest JSON")):
        Dataset(path)


def test_file_layout_aligned(small_dataset):
    path, _ = small_dataset
    ds = Dataset(path)
    data = open(ds.file(0), "rb").read()
    assert data[:8] == MAGIC
    header = ds.read_header(0)
    assert header.data_start % ALIGNMENT == 0
    for entry in header.blobs.values():
        assert entry.start(header.data_start) % ALIGNMENT == 0
        assert {"dtype", "shape", "codecs", "offset", "nbytes", "checksum"} <= set(entry.to_json())


def test_append_metadata_quarantine(small_dataset, episode_factory):
    path, _ = small_dataset
    with DatasetWriter(path, preset=None, append=True) as w:
        assert w.add_episode(episode_factory(length=4, size=16)) == 2
    ds = Dataset(path)
    assert len(ds) == 3 and ds.preset == "test-fast"
    ds.update_metadata(0, {"score": 0.5})
    ds.set_quarantine([2, 0])
    again = Dataset(path)
    assert again.episode(0).metadata == {"task": "pick", "demo_id": 0, "score": 0.5}
    assert again.quarantined == frozenset({0, 2})
    assert manifest_document(path)["quarantine"] == [0, 2]
    assert not [f for f in os.listdir(path) if f.endswith(".tmp")]


def _generation(path) -> int:
    return json.loads((path / MANIFEST).read_text())["generation"]


def test_update_quarantine_applies_to_the_list_at_commit_time(small_dataset, episode_factory):
    path, _ = small_dataset
    with DatasetWriter(path, preset=None, append=True) as w:
        w.add_episode(episode_factory(length=4, size=16))
    first, second = Dataset(path), Dataset(path)  # two writers that both read an empty list
    assert first.update_quarantine(add=[0, 2]) == {0, 2}
    assert second.quarantined == frozenset()  # stale: its change applies to the committed list
    assert second.update_quarantine(add=[1], remove=[2]) == {0, 1}
    generation = _generation(path)
    assert first.update_quarantine(add=[1], remove=[2]) == {0, 1}  # nothing changes: no commit
    assert _generation(path) == generation and first.quarantined == {0, 1}
    with pytest.raises(InvalidArgumentError, match=r"quarantine ids \[1\] are both added and "):
        first.update_quarantine(add=[1], remove=[1])
    with pytest.raises(IndexError, match="quarantine id 3 out of range; the dataset has 3"):
        first.update_quarantine(remove=[3])
    with pytest.raises(TypeError, match="quarantine id 1.0 is a float"):
        first.update_quarantine(add=[1.0])
    assert _generation(path) == generation and Dataset(path).quarantined == {0, 1}
    # a rule sees the committed list, not the caller's view; one commit for both
    stale = Dataset(path)  # reads {0, 1}
    first.update_quarantine(remove=[0])
    seen = []

    def rule(now, episodes):
        seen.append((now, [e.metadata.get("score") for e in episodes]))
        return now | {2}

    stale.update_metadata_many({2: {"score": 0.1}}, quarantine=rule)
    assert seen == [(frozenset({1}), [None, None, None])]  # before this call's merge
    assert _generation(path) == generation + 2
    again = Dataset(path)
    assert again.quarantined == {1, 2} and again.episode(2).metadata["score"] == 0.1
    with pytest.raises(IndexError, match="quarantine id 7 out of range"):  # nothing committed
        again.update_metadata_many({0: {"x": 1}}, quarantine=lambda now, eps: {7})
    assert "x" not in Dataset(path).episode(0).metadata and _generation(path) == generation + 2


def test_quarantine_edits_check_ids_against_the_dataset_at_the_commit(tmp_path, episode_factory):
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        w.add_episode(episode_factory(length=4, size=16), metadata={"curation": {"v": 1}})
    opened = Dataset(path)  # one episode
    with DatasetWriter(path, preset=None, append=True) as w:
        w.add_episode(episode_factory(length=4, size=16, seed=1))
    assert opened.update_quarantine(add=[1]) == {1}  # appended after `opened` read the list
    opened.set_quarantine([0, 1])
    stale = Dataset(path)  # two episodes
    with DatasetWriter(path, preset=None, append=True) as w:
        w.add_episode(episode_factory(length=4, size=16, seed=2))
    stale.update_metadata(-1, {"note": "last"})  # the dataset's last episode, not the view's
    stale.update_metadata(2, {"seen": True})
    assert Dataset(path).episode(2).metadata == {"note": "last", "seen": True}
    assert "note" not in Dataset(path).episode(1).metadata
    assert Dataset(path).quarantined == {0, 1}

    def meddle(now, episodes):  # a rule that edits what it is shown changes nothing stored
        episodes[0].metadata["curation"]["v"] = 999
        return now

    opened.update_metadata_many({}, quarantine=meddle)
    assert opened.episode(0).metadata["curation"] == {"v": 1}
    assert Dataset(path).episode(0).metadata["curation"] == {"v": 1}


def test_failed_rule_commits_keep_the_segment_cache_to_the_listed_segments(
    tmp_path, episode_factory
):
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        w.add_episode(episode_factory(length=4, size=16))
    ds, other = Dataset(path), Dataset(path)
    for k in range(40):  # other commits (folding segments every 16), ds's rule then fails
        other.update_metadata(0, {"k": k})
        with pytest.raises(IndexError):
            ds.update_metadata_many({}, quarantine=lambda now, eps: {5})
    listed = json.loads((path / MANIFEST).read_text())["segments"]
    assert len(ds._segments) <= len(listed)


def test_update_metadata_many_is_one_atomic_rewrite(tmp_path, episode_factory):
    with DatasetWriter(tmp_path / "ds", preset=FAST) as w:
        for seed in range(3):
            w.add_episode(episode_factory(length=4, size=16, seed=seed), metadata={"demo_id": seed})
    ds = Dataset(tmp_path / "ds")
    ds.update_metadata_many({0: {"score": 1.0}, 2: {"score": 0.25}})
    again = Dataset(tmp_path / "ds")
    assert [again.episode(i).metadata.get("score") for i in range(3)] == [1.0, None, 0.25]
    # a bad entry anywhere rejects the whole update and leaves the manifest as it was
    before = (tmp_path / "ds" / "manifest.json").read_bytes()
    with pytest.raises(InvalidEpisodeError, match=re.escape("metadata key 'obj'")):
        ds.update_metadata_many({1: {"ok": 1}, 2: {"obj": object()}})
    assert (tmp_path / "ds" / "manifest.json").read_bytes() == before


def test_encode_episode_is_picklable(tmp_path, episode_factory):
    enc = encode_episode(episode_factory(length=5, size=16), preset=FAST, metadata={"a": 1})
    enc2 = pickle.loads(pickle.dumps(enc))
    with DatasetWriter(tmp_path / "ds", preset=FAST) as w:
        assert w.add_encoded(enc2, metadata={"b": 2}) == 0
    ds = pickle.loads(pickle.dumps(Dataset(tmp_path / "ds")))
    assert ds.episode(0).metadata == {"a": 1, "b": 2}
    assert ds.read_episode(0)["actions"].shape == (5, 7)


def test_existing_dataset_needs_append(small_dataset):
    path, _ = small_dataset
    message = f"{path}: already holds a Knonik dataset"
    with pytest.raises(DatasetExistsError, match=re.escape(message)):
        DatasetWriter(path)


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({}, "episode has no arrays"),
        (
            {"a": np.zeros((3, 2)), "b": np.zeros((4,))},
            "ragged episode: key 'b' has 4 steps but key 'a' has 3",
        ),
        ({"a": np.zeros((0, 2))}, "empty episode: every array has 0 steps (keys: ['a'])"),
        ({"a": np.zeros(3, dtype=np.complex64)}, "key 'a': unsupported dtype complex64"),
        ({"a": np.array(["x", "y"])}, "key 'a': unsupported dtype <U1"),
        (
            {"a": np.float64(1.0)},
            "key 'a': expected an array with a leading time dimension, got a scalar",
        ),
        ({"/a": np.zeros(3)}, "key '/a': expected a non-empty '/'-separated path"),
        ({"a//b": np.zeros(3)}, "key 'a//b': expected a non-empty '/'-separated path"),
    ],
    ids=[
        "empty",
        "ragged",
        "zero-steps",
        "complex",
        "str",
        "scalar",
        "leading-slash",
        "double-slash",
    ],
)
def test_invalid_episode_rejected_before_writing(tmp_path, arrays, message):
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        with pytest.raises(InvalidEpisodeError, match=re.escape(message)):
            w.add_episode(arrays)
    assert os.listdir(path / "episodes") == []
    assert Dataset(path).__len__() == 0


def test_bad_metadata_rejected(tmp_path):
    with DatasetWriter(tmp_path / "ds", preset=FAST) as w:
        with pytest.raises(
            InvalidEpisodeError, match=re.escape("metadata key 'obj': value of type object")
        ):
            w.add_episode({"a": np.zeros(3)}, metadata={"obj": object()})
    assert os.listdir(tmp_path / "ds" / "episodes") == []


def test_schema_mismatch(small_dataset, episode_factory):
    path, _ = small_dataset
    ep = episode_factory(length=4, size=16)
    with DatasetWriter(path, append=True, preset=FAST) as w:
        bad = dict(ep, actions=ep["actions"].astype(np.float32))
        with pytest.raises(
            SchemaMismatchError,
            match=re.escape(
                f"{path}: key 'actions': expected dtype float64 with step shape (7,), got dtype float32 with step shape (7,)"  # noqa: E501
            ),
        ):
            w.add_episode(bad)
        missing = {k: v for k, v in ep.items() if k != "states"}
        with pytest.raises(
            SchemaMismatchError, match=re.escape("missing ['states'], unexpected []")
        ):
            w.add_episode(missing)
        wrong = dict(ep, states=ep["states"][:, :10])
        with pytest.raises(
            SchemaMismatchError,
            match=re.escape(
                "key 'states': expected dtype float64 with step shape (110,), got dtype float64 with step shape (10,)"  # noqa: E501
            ),
        ):
            w.add_encoded(encode_episode(wrong, preset=FAST))
    assert len(Dataset(path)) == 2
    assert len(os.listdir(path / "episodes")) == 2


def test_unknown_preset_and_codec(tmp_path, small_dataset):
    with pytest.raises(
        UnknownCodecError, match=re.escape("unknown preset 'nope': expected one of")
    ):
        encode_episode({"a": np.zeros(3)}, preset="nope")
    path, _ = small_dataset
    ds = Dataset(path)
    file = ds.file(0)
    data = open(file, "rb").read()
    header = data[PREAMBLE_SIZE : PREAMBLE_SIZE + int.from_bytes(data[12:16], "little")]
    obj = json.loads(header_json(file, header, int.from_bytes(data[8:12], "little")))
    key = next(iter(obj["arrays"]))
    obj["arrays"][key]["codecs"][0]["name"] = "mystery"
    _rewrite_header(file, data, obj)
    _fix_manifest_checksum(path, 0, file)
    with pytest.raises(
        UnknownCodecError, match=re.escape("unknown codec 'mystery': expected one of")
    ):
        Dataset(path).read_episode(0)


def _rewrite_header(file, data, obj):
    import zlib

    from knonik_torchrl.format.episode import _PREAMBLE, _align

    old_len = int.from_bytes(data[12:16], "little")
    old_start = _align(PREAMBLE_SIZE + old_len)
    header = json.dumps(obj).encode()
    start = _align(PREAMBLE_SIZE + len(header))
    body = data[old_start:]
    size = start + len(body)
    pre = _PREAMBLE.pack(
        MAGIC, obj.get("format_version", 1), len(header), zlib.crc32(header), 0, size
    )
    with open(file, "wb") as f:
        f.write(pre + header + b"\0" * (start - PREAMBLE_SIZE - len(header)) + body)


def _fix_manifest_checksum(path, i, file):
    from knonik_torchrl.format.episode import blob_checksum

    data = open(file, "rb").read()
    header = data[PREAMBLE_SIZE : PREAMBLE_SIZE + int.from_bytes(data[12:16], "little")]
    def change(manifest):
        manifest["episodes"][i]["checksum"] = blob_checksum(header)
        manifest["episodes"][i]["nbytes"] = len(data)

    edit_manifest(path, change)


def test_corrupt_truncated_foreign(small_dataset):
    path, _ = small_dataset
    ds = Dataset(path)
    file = ds.file(0)
    data = open(file, "rb").read()
    open(file, "wb").write(data[:-10])
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(
            f"{file}: truncated or corrupt: file is {len(data) - 10} bytes, the preamble expects {len(data)}"  # noqa: E501
        ),
    ):
        ds.read_episode(0)
    open(file, "wb").write(b"PK\x03\x04 not an episode" * 4)
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(f"{file}: not a Knonik episode file: magic b'PK\\x03\\x04 not'"),
    ):
        ds.read_episode(0)
    open(file, "wb").write(b"\x89K")
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(f"{file}: truncated: 2 bytes, shorter than the 32-byte preamble"),
    ):
        ds.read_episode(0, keys=["actions"])
    os.remove(file)
    with pytest.raises(EpisodeNotFoundError, match=re.escape(f"{file}: no such file")):
        ds.read_episode(0)


def test_blob_checksum_mismatch_names_key(small_dataset):
    path, _ = small_dataset
    ds = Dataset(path)
    header = ds.read_header(0)
    entry = header.blobs["actions"]
    pos = entry.start(header.data_start) + entry.nbytes // 2
    raw = bytearray(open(ds.file(0), "rb").read())
    raw[pos] ^= 0x10
    open(ds.file(0), "wb").write(bytes(raw))
    for keys in (None, ["actions"]):
        with pytest.raises(
            CorruptEpisodeError, match=re.escape(f"{ds.file(0)}: key 'actions': checksum mismatch")
        ):
            Dataset(path).read_episode(0, keys=keys)
    with pytest.raises(CorruptEpisodeError, match=re.escape("key 'actions': checksum mismatch")):
        Dataset(path).verify_episode(0)


def test_unsupported_version(small_dataset):
    path, _ = small_dataset
    ds = Dataset(path)
    raw = bytearray(open(ds.file(0), "rb").read())
    raw[8:12] = (7).to_bytes(4, "little")
    open(ds.file(0), "wb").write(bytes(raw))
    with pytest.raises(
        UnsupportedFormatVersionError,
        match=re.escape(f"{ds.file(0)}: episode format version 7 is not supported"),
    ):
        ds.read_episode(0)
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["format_version"] = 99
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        UnsupportedFormatVersionError, match=re.escape("dataset format version 99 is not supported")
    ):
        Dataset(path)


def test_missing_and_corrupt_manifest(tmp_path, small_dataset):
    with pytest.raises(EpisodeNotFoundError, match=re.escape(f"{tmp_path}: no manifest.json")):
        Dataset(tmp_path)
    path, _ = small_dataset
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(
        CorruptEpisodeError, match=re.escape(f"{path}/manifest.json: corrupt manifest JSON")
    ):
        Dataset(path)


def test_replaced_file_detected(small_dataset):
    path, _ = small_dataset
    ds = Dataset(path)
    os.replace(ds.file(1), ds.file(0))
    with pytest.raises(CorruptEpisodeError, match=re.escape("does not match the manifest's")):
        ds.read_episode(0)


def test_random_bit_flips_always_detected(small_dataset):
    path, _ = small_dataset
    ds = Dataset(path)
    file = ds.file(0)
    original = open(file, "rb").read()
    rng = np.random.default_rng(0)
    positions = list(rng.integers(0, len(original), 150)) + list(range(0, 64)) + [len(original) - 1]
    for pos in positions:
        raw = bytearray(original)
        raw[pos] ^= 1 << int(rng.integers(0, 8))
        open(file, "wb").write(bytes(raw))
        with pytest.raises((CorruptEpisodeError, UnsupportedFormatVersionError)):
            Dataset(path).read_episode(0)
        with pytest.raises((CorruptEpisodeError, UnsupportedFormatVersionError)):
            Dataset(path).verify_episode(0, deep=True)
    open(file, "wb").write(original)
    Dataset(path).verify_episode(0, deep=True)


def test_index_errors(small_dataset):
    path, _ = small_dataset
    ds = Dataset(path)
    with pytest.raises(
        IndexError, match=re.escape(f"{path}: episode 5 out of range; the dataset has 2 episodes")
    ):
        ds.read_episode(5)
    with pytest.raises(KeyError, match=re.escape("no key 'nope'")):
        ds.read_episode(0, keys=["nope"])


def test_import_format_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import knonik_torchrl.format as f, knonik_torchrl\n"
        "assert knonik_torchrl.Dataset is f.Dataset\n"
        "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


_DTYPES = ["bool", "int8", "uint16", "int32", "uint64", "float16", "float32", "float64"]


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data(), length=st.integers(1, 5), nkeys=st.integers(1, 4))
def test_episode_file_round_trip_hypothesis(tmp_path, data, length, nkeys):
    arrays = {}
    for j in range(nkeys):
        dtype = np.dtype(data.draw(st.sampled_from(_DTYPES)))
        step = data.draw(hnp.array_shapes(min_dims=0, max_dims=2, min_side=1, max_side=4))
        arrays[f"k{j}/v"] = data.draw(hnp.arrays(dtype, (length, *step)))
    enc = encode_episode(arrays, preset="lossless")
    blob, checksum = enc.to_bytes({"n": length})
    file = tmp_path / f"e{length}_{nkeys}.knk"
    file.write_bytes(blob)
    header, out = read_episode_file(file)
    assert header.checksum == checksum and header.metadata == {"n": length}
    _assert_same(out, arrays)


def test_validation_before_schema_check(small_dataset):
    path, _ = small_dataset
    with DatasetWriter(path, append=True, preset=FAST) as w:
        with pytest.raises(InvalidEpisodeError, match=re.escape("episode has no arrays")):
            w.add_episode({})


_LONG = "k" * 101
_LAYOUTS = [
    (
        {"obs": 2, "obs/rgb": 3},
        "keys 'obs' and 'obs/rgb': 'obs' is an array and also a prefix of 'obs/rgb', which a "
        "nested TensorDict cannot hold; rename one, e.g. 'obs' to 'obs/value'",
    ),
    *[
        (
            {key: 1, "actions": 7},
            f"key {key!r}: {key.split('/')[0]!r} is a name the storage adds to every sample "
            "(reserved: episode, index, index_generation, mask, step); rename it, e.g. to "
            f"'data/{key}'",
        )
        for key in ("episode", "step", "mask", "index", "index_generation", "step/x")
    ],
    ({"a/./b": 1}, "key 'a/./b': component '.' is not allowed (keys become file names)"),
    ({"a/../b": 1}, "key 'a/../b': component '..' is not allowed (keys become file names)"),
    ({"a\x00b": 1}, "key 'a\\x00b': control character '\\x00' cannot be stored and returned"),
    ({"a\nb": 1}, "key 'a\\nb': control character '\\n' cannot be stored"),
    ({"a\ud800": 1}, "key 'a\\ud800': unpaired surrogate '\\ud800' cannot be stored"),
    ({_LONG: 1}, f"key {_LONG[:40]!r}...: 101 bytes in UTF-8, longer than the 100-byte limit"),
    ({"é" * 51: 1}, f"key {'é' * 40!r}...: 102 bytes in UTF-8, longer than the 100-byte limit"),
    ({"a/" + "b" * 65: 1}, f"key {'a/' + 'b' * 65!r}: component {'b' * 40!r}... is 65 bytes"),
]
_LAYOUT_IDS = [
    "prefix", "episode", "step", "mask", "index", "index_generation", "step-nested", "dot",
    "dotdot", "nul", "newline", "surrogate", "long", "long-utf8", "long-component",
]  # fmt: skip


def _arrays(widths: dict[str, int]) -> dict[str, np.ndarray]:
    return {key: np.zeros((3, width), np.float32) for key, width in widths.items()}


@pytest.mark.parametrize(("widths", "message"), _LAYOUTS, ids=_LAYOUT_IDS)
def test_lossy_key_layouts_rejected_at_write_time(tmp_path, widths, message):
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        with pytest.raises(InvalidEpisodeError, match=re.escape(f"{path}: {message}")):
            w.add_episode(_arrays(widths))
        with pytest.raises(InvalidEpisodeError, match=re.escape(message)):
            encode_episode(_arrays(widths), preset=FAST)
        # an EncodedEpisode built by hand is checked as well
        enc = encode_episode({"x": np.zeros((3, 1), np.float32)}, preset=FAST)
        forged = EncodedEpisode(
            length=3, arrays=dict.fromkeys(widths, enc.arrays["x"]), preset=FAST.name
        )
        with pytest.raises(InvalidEpisodeError, match=re.escape(f"{path}: {message}")):
            w.add_encoded(forged)
    assert os.listdir(path / "episodes") == [] and len(Dataset(path)) == 0


def test_key_layout_limits_accept_what_round_trips(tmp_path):
    widths = {"k" * 64 + "/" + "v" * 35: 1, "obs/rgb": 2, "observation": 1, "next/done": 1}
    with DatasetWriter(tmp_path / "ds", preset=FAST) as w:
        w.add_episode(_arrays(widths))
    assert sorted(Dataset(tmp_path / "ds").read_episode(0)) == sorted(widths)


def test_check_key_layout_for_readers():
    from knonik_torchrl.format.encode import RESERVED_KEYS, check_key_layout, key_layout_problems

    assert RESERVED_KEYS == {"episode", "step", "index", "mask", "index_generation"}
    assert len(key_layout_problems(["obs", "obs/a", "obs/a/b", "mask", 3])) == 4
    with pytest.raises(
        SchemaMismatchError,
        match=re.escape("/data/ds: key 'mask': 'mask' is a name the storage adds")
        + ".*"
        + re.escape("(and 1 more problem(s))"),
    ):
        check_key_layout(["mask", "obs", "obs/a"], where="/data/ds", error=SchemaMismatchError)


# --- one preset per dataset ----------------------------------------------------------
def test_append_with_another_preset_is_refused_and_none_keeps_the_datasets(tmp_path):
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        w.add_episode({"x": np.arange(4)})
    with pytest.raises(SchemaMismatchError, match=re.escape(
            f"{path}: the dataset was written with preset 'test-fast', not 'ultra'; appending "
            "would mix presets in one dataset: omit preset= (preset=None) to keep the dataset's")):
        DatasetWriter(path, preset="ultra", append=True)
    with DatasetWriter(path, append=True) as w:  # the default keeps the dataset's preset
        assert w.preset.name == "test-fast"
        w.add_episode({"x": np.arange(2)})
    with DatasetWriter(path, preset=FAST, append=True) as w:  # the same preset, named
        w.add_episode({"x": np.arange(3)})
    ds = Dataset(path)
    assert ds.preset == "test-fast" and ds.episode_lengths.tolist() == [4, 2, 3]
    assert {tuple(ds.episode(i).codecs["x"]) for i in range(3)} == {("bytes", "zstd")}


def test_add_encoded_refuses_another_preset_but_takes_a_plan_of_its_own(tmp_path):
    from knonik_torchrl.format.presets import CodecPlan, get_preset

    path = tmp_path / "ds"
    y, x = np.mgrid[0:32, 0:32]
    cam = np.stack([np.stack([np.sin((x + t) / 5) * 100 + 128] * 3, -1) for t in range(4)])
    arrays = {"obs/cam": cam.astype(np.uint8), "actions": np.zeros((4, 7), np.float32)}
    with DatasetWriter(path, preset="lossless") as w:
        with pytest.raises(SchemaMismatchError, match=re.escape(
                f"{path}: the episode was encoded with preset 'ultra' but the dataset is "
                "written with preset 'lossless'")):
            w.add_encoded(encode_episode(arrays, preset="ultra"))
        planned = get_preset("lossless").with_plan(
            CodecPlan.from_chains({"obs/cam": ["bytes", "zstd"]}))
        assert w.add_encoded(encode_episode(arrays, preset=planned)) == 0
    ds = Dataset(path)
    assert len(ds) == 1 and np.array_equal(ds.read_episode(0)["obs/cam"], arrays["obs/cam"])


def test_writer_on_a_regular_file_names_it(tmp_path):
    target = tmp_path / "a_file"
    target.write_text("x")
    for path in (target, target / "sub"):
        with pytest.raises(DatasetExistsError, match=re.escape(
                f"{path}: is a file or lies under one, not a dataset directory")):
            DatasetWriter(path)
    assert target.read_text() == "x"
