"""The manifest as index + immutable segments: commit cost, compaction, updates, old
datasets, damaged segments."""

from __future__ import annotations

import json
import os
import re
import statistics
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from manifest_edits import legacy_document, manifest_document, write_legacy

from knonik_torchrl.errors import CorruptEpisodeError, KnonikError
from knonik_torchrl.format import Dataset, DatasetWriter, Preset, StreamPolicy, encode_episode
from knonik_torchrl.format.codecs import Bytes, Zstd
from knonik_torchrl.format.dataset import upgrade_dataset
from knonik_torchrl.format.episode import blob_checksum
from knonik_torchrl.format.manifest_log import FANOUT

FAST = Preset(
    "test-fast", rgb=StreamPolicy(((Bytes(), Zstd(3)),)), array=StreamPolicy(((Bytes(), Zstd(3)),))
)


def _tiny(seed: int = 0):
    return encode_episode({"x": np.full((1, 2), seed, np.float32)}, preset=FAST)


def _index(path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def _write(path, n: int, start: int = 0, **kwargs) -> None:
    with DatasetWriter(path, preset=FAST, append=True, **kwargs) as w:
        for i in range(start, start + n):
            w.add_encoded(_tiny(i), metadata={"demo_id": i})


# -- the bars -----------------------------------------------------------------------------
def test_commit_cost_flat_and_open_fast(tmp_path, monkeypatch):
    """The 3,000th tiny commit costs at most 1.5x the 150th; opening 3,000 takes <= 0.25 s.

    The two costs are measured as interleaved pairs (one commit to a dataset of ~150
    episodes, then one to a dataset of ~3,000), so a busy host slows both alike.
    """
    monkeypatch.setattr(os, "fsync", lambda fd: None)  # a constant per commit: not measured
    path, small = tmp_path / "ds", tmp_path / "small"
    enc = _tiny()
    with DatasetWriter(path, preset=FAST) as w:
        for i in range(2960):
            w.add_encoded(enc, metadata={"demo_id": i})
    _write(small, 140)
    early, late = [], []
    with (
        DatasetWriter(path, preset=FAST, append=True) as big_w,
        DatasetWriter(small, preset=FAST, append=True) as small_w,
    ):
        for i in range(40):
            for w, times, n in ((small_w, early, 140), (big_w, late, 2960)):
                t = time.perf_counter()
                w.add_encoded(enc, metadata={"demo_id": n + i})
                times.append(time.perf_counter() - t)
    early_s, late_s = statistics.median(early), statistics.median(late)
    assert late_s <= 1.5 * early_s, (early_s, late_s)
    opens = []
    for _ in range(3):
        t = time.perf_counter()
        ds = Dataset(path)
        opens.append(time.perf_counter() - t)
    assert len(ds) == 3000 and ds.episode(2999).metadata == {"demo_id": 2999}
    assert min(opens) <= 0.25, opens
    # the index stays small: at most FANOUT - 1 segments per level
    assert len(_index(path)["segments"]) <= (FANOUT - 1) * 3 + 1


# -- segments and compaction ----------------------------------------------------------------
def test_one_segment_per_commit_then_folded(tmp_path):
    path = tmp_path / "ds"
    _write(path, FANOUT - 1)
    index = _index(path)
    assert index["format_version"] == 2 and index["num_episodes"] == FANOUT - 1
    assert [s["level"] for s in index["segments"]] == [0] * (FANOUT - 1)
    _write(path, 2, start=FANOUT - 1)
    index = _index(path)
    assert [(s["first"], s["count"], s["level"]) for s in index["segments"]] == [
        (0, FANOUT, 1),
        (FANOUT, 1, 0),
    ]
    listed = sorted(s["file"].split("/")[1] for s in index["segments"])
    assert sorted(os.listdir(path / "segments")) == listed  # folded segments are removed
    ds = Dataset(path)
    assert [ds.episode(i).metadata["demo_id"] for i in range(len(ds))] == list(range(FANOUT + 1))


def test_updates_and_quarantine_survive_compaction(tmp_path):
    path = tmp_path / "ds"
    _write(path, 3)
    ds = Dataset(path)
    ds.update_metadata(0, {"score": 0.5})
    ds.update_metadata_many({0: {"score": 0.75, "ok": True}, 2: {"score": 0.25}})
    ds.set_quarantine([2])
    ds.set_quarantine([1, 0])  # replaces
    before = manifest_document(path)
    assert before["quarantine"] == [0, 1]
    assert before["episodes"][0]["metadata"] == {"demo_id": 0, "score": 0.75, "ok": True}
    _write(path, 2 * FANOUT, start=3)  # several folds, the updates among them
    after = manifest_document(path)
    assert after["quarantine"] == [0, 1]
    assert after["episodes"][:3] == before["episodes"][:3]
    assert len(_index(path)["segments"]) < 2 * FANOUT
    again = Dataset(path)
    assert again.quarantined == frozenset({0, 1}) and again.episode(2).metadata["score"] == 0.25


def test_concurrent_metadata_updates_all_kept(tmp_path):
    path = tmp_path / "ds"
    _write(path, 2)

    def update(name: str) -> None:
        ds = Dataset(path)  # each its own view: the commit re-reads the index under the lock
        for k in range(8):
            ds.update_metadata(k % 2, {f"{name}{k}": k})

    threads = [threading.Thread(target=update, args=(n,)) for n in "abc"]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    ds = Dataset(path)
    for j in range(2):
        keys = set(ds.episode(j).metadata) - {"demo_id"}
        assert keys == {f"{n}{k}" for n in "abc" for k in range(j, 8, 2)}


def test_refresh_reads_only_new_segments(tmp_path, monkeypatch):
    path = tmp_path / "ds"
    _write(path, 5)
    ds = Dataset(path)
    _write(path, 1, start=5)
    read = []
    real = type(ds._fs).read_bytes

    def spy(self, file, offset=0, length=None):
        read.append(os.path.relpath(file, path))
        return real(self, file, offset, length)

    monkeypatch.setattr(type(ds._fs), "read_bytes", spy)
    ds.refresh()
    assert len(ds) == 6
    assert read == ["manifest.json", "segments/segment_000000000006.jsonl"]


# -- old datasets ---------------------------------------------------------------------------
def _legacy(tmp_path):
    path = tmp_path / "old"
    _write(path, 3)
    Dataset(path).set_quarantine([1])
    write_legacy(path, legacy_document(path))
    for name in os.listdir(path / "segments"):
        os.remove(path / "segments" / name)
    return path


def test_old_layout_opens_and_upgrades_in_place_on_append(tmp_path):
    path = _legacy(tmp_path)
    old = Dataset(path)
    assert len(old) == 3 and old.quarantined == frozenset({1})
    assert _index(path)["format_version"] == 1
    _write(path, 1, start=3)  # appending upgrades first
    index = _index(path)
    assert index["format_version"] == 2 and "episodes" not in index
    ds = Dataset(path)
    assert len(ds) == 4 and ds.quarantined == frozenset({1})
    assert [ds.episode(i).metadata["demo_id"] for i in range(4)] == [0, 1, 2, 3]
    assert ds.read_episode(3)["x"][0, 0] == 3


def test_upgrade_dataset_and_cli(tmp_path, capsys):
    from knonik_torchrl.cli import main

    path = _legacy(tmp_path)
    before = Dataset(path)
    assert main(["upgrade", str(path)]) == 0
    assert "upgraded" in capsys.readouterr().out
    after = Dataset(path)
    assert _index(path)["format_version"] == 2
    assert [after.episode(i) for i in range(3)] == [before.episode(i) for i in range(3)]
    assert after.quarantined == before.quarantined
    assert upgrade_dataset(path) is False
    assert main(["upgrade", str(path)]) == 0
    assert "already" in capsys.readouterr().out
    typo = tmp_path / "typo" / "a" / "ds"  # created (with a lock file) before it failed
    assert main(["upgrade", str(typo)]) == 2
    assert "no manifest.json; expected a Knonik dataset directory" in capsys.readouterr().err
    assert not (tmp_path / "typo").exists()
    plain = tmp_path / "plain"
    plain.mkdir()
    assert main(["upgrade", str(plain)]) == 2 and os.listdir(plain) == []


# -- damaged segments -----------------------------------------------------------------------
@pytest.fixture
def segmented(tmp_path):
    path = tmp_path / "ds"
    _write(path, 3)
    return path, _index(path)


def _segment(path, index, k: int = 0):
    return path / index["segments"][k]["file"]


def _rewrite_segment(path, index, k: int, text: str) -> None:
    """Replace segment ``k`` and re-seal it in the index (size and checksum agree)."""
    data = text.encode()
    _segment(path, index, k).write_bytes(data)
    index["segments"][k].update(nbytes=len(data), checksum=blob_checksum(data))
    (path / "manifest.json").write_text(json.dumps(index))


def test_damaged_segment_bytes_refused(segmented):
    path, index = segmented
    seg = _segment(path, index, 1)
    data = bytearray(seg.read_bytes())
    data[5] ^= 1
    seg.write_bytes(bytes(data))
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(f"{seg}: manifest segment of {len(data)} bytes hashing to"),
    ):
        Dataset(path)


def test_missing_segment_refused(segmented):
    path, index = segmented
    os.remove(_segment(path, index, 2))
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(
            f"{path}/manifest.json: lists the manifest segment {_segment(path, index, 2)}"
        ),
    ):
        Dataset(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"episode": 0', "line 1: corrupt manifest segment JSON"),
        ("[1]\n", "line 1: expected an object, got [1] (list)"),
        ('{"episode": 0, "update": 0}\n', "line 1: expected exactly one of the fields"),
        ('{"episode": 5}\n', "line 1: field 'episode': expected an integer in [0, 0], got 5"),
        ('{"update": 0, "metadata": {}}\n', "line 1: a metadata update before any episode"),
        ('{"quarantine": [0]}\n', "line 1: field 'quarantine': expected episode indices in [0, 0)"),
        ("", "holds 0 episodes, the index lists 1 for it"),
    ],
    ids=["json", "not-object", "two-kinds", "numbering", "early-update", "quarantine", "empty"],
)
def test_damaged_segment_records_refused(segmented, text, message):
    path, index = segmented
    _rewrite_segment(path, index, 0, text)
    seg = _segment(path, index, 0)
    for opener in (Dataset, lambda p: Dataset(p).update_metadata(0, {"a": 1})):
        with pytest.raises(CorruptEpisodeError, match=re.escape(f"{seg}: {message}")):
            opener(path)


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_numbers_are_refused_on_read(segmented, token):
    """No writer stores them (dumps_json refuses), yet a segment holding one opened and
    passed verify, then failed every later commit (the fold re-wrote it)."""
    path, index = segmented
    seg = _segment(path, index, 0)
    text = seg.read_text()
    assert '"demo_id": 0' in text
    _rewrite_segment(path, index, 0, text.replace('"demo_id": 0', f'"demo_id": {token}'))
    message = f"{seg}: line 1: corrupt manifest segment JSON: {token} is not JSON"
    with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
        Dataset(path)
    raw = (path / "manifest.json").read_text()
    edited = raw.replace('"generation": ', f'"x": {token}, "generation": ')
    (path / "manifest.json").write_text(edited)
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            f"{path}/manifest.json: corrupt manifest JSON: {token} is not JSON")):
        Dataset(path)


def test_bad_episode_entry_in_segment_names_the_segment(segmented):
    path, index = segmented
    record = json.loads(_segment(path, index, 1).read_text())
    record["file"] = "../outside.knk"
    _rewrite_segment(path, index, 1, json.dumps(record) + "\n")
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape(
            f"{_segment(path, index, 1)}: episode 1: file '../outside.knk' resolves outside the "
            f"dataset directory {path}"
        ),
    ):
        Dataset(path)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda s: s[0].update(file="../x.jsonl"), "segment 0: file '../x.jsonl' resolves outside"),
        (lambda s: s[1].update(first=0), "segment 1: field 'first': expected an integer in [1, 1]"),
        (lambda s: s[2].update(count=2), "field 'num_episodes': the segments list 4 episodes"),
        (lambda s: s[0].update(nbytes=-1), "segment 0: field 'nbytes': expected an integer in"),
        (lambda s: s[0].update(checksum="x"), "segment 0: field 'checksum': expected 32 lowercase"),
        (lambda s: s[1].update(file=s[0]["file"]), "segment 1: file"),
        (lambda s: s.append(7), "segment 3: expected an object, got 7 (int)"),
    ],
    ids=["escape", "gap", "count", "nbytes", "checksum", "twice", "not-object"],
)
def test_damaged_index_refused(segmented, change, message):
    path, index = segmented
    change(index["segments"])
    (path / "manifest.json").write_text(json.dumps(index))
    with pytest.raises(CorruptEpisodeError, match=re.escape(f"{path}/manifest.json: {message}")):
        Dataset(path)


def test_symlinked_segment_outside_refused(segmented, tmp_path):
    path, index = segmented
    seg = _segment(path, index, 0)
    outside = tmp_path / "elsewhere.jsonl"
    os.replace(seg, outside)
    os.symlink(outside, seg)
    with pytest.raises(CorruptEpisodeError, match=re.escape("resolves outside the dataset")):
        Dataset(path)


def test_crashed_writers_unlisted_segment_removed(segmented):
    path, index = segmented
    orphan = path / "segments" / "segment_000000000099.jsonl"
    orphan.write_text('{"episode": 3}\n')
    with DatasetWriter(path, preset=FAST, append=True) as w:
        assert "segments/segment_000000000099.jsonl" in w.removed_temps
        assert w.add_encoded(_tiny(3)) == 3
    assert not orphan.exists() and len(Dataset(path)) == 4


def test_symlinked_segments_dir_refused_by_the_writer(segmented, tmp_path):
    path, _ = segmented
    elsewhere = tmp_path / "elsewhere"
    os.replace(path / "segments", elsewhere)
    os.symlink(elsewhere, path / "segments")
    with DatasetWriter(path, preset=FAST, append=True) as w:
        with pytest.raises(
            CorruptEpisodeError,
            match=re.escape(f"{path}/segments: resolves outside the dataset directory"),
        ):
            w.add_encoded(_tiny(3))
    assert len(os.listdir(elsewhere)) == 3


_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 2**63),
    st.text(max_size=8),
    st.lists(st.integers(-1, 4), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


@pytest.fixture(scope="module")
def fuzz_dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "ds"
    _write(path, 3)
    Dataset(path).update_metadata(0, {"score": 1})
    return path


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_segment_fuzz_only_knonik_errors_never_wrong_data(fuzz_dataset, data):
    path = fuzz_dataset
    index = _index(path)
    k = data.draw(st.integers(0, len(index["segments"]) - 1), label="segment")
    original = (path / "manifest.json").read_bytes(), _segment(path, index, k).read_bytes()
    (record,) = [json.loads(line) for line in original[1].decode().splitlines()]
    field = data.draw(st.sampled_from([*sorted(record), "extra"]), label="field")
    if data.draw(st.booleans(), label="delete") and field in record:
        del record[field]
    else:
        record[field] = data.draw(_VALUES, label="value")
    _rewrite_segment(path, index, k, json.dumps(record) + "\n")
    try:
        ds = Dataset(path)
        for i in range(len(ds)):
            assert ds.read_episode(i)["x"][0, 0] == i
    except KnonikError:
        pass
    finally:
        (path / "manifest.json").write_bytes(original[0])
        _segment(path, index, k).write_bytes(original[1])
