"""Fault injection for the dataset layer: hostile manifests, path escapes, crashes,
concurrent writers, full disks, stale temporary files and file modes."""

from __future__ import annotations

import copy
import errno
import fcntl
import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from manifest_edits import edit_manifest, legacy_document

from knonik_torchrl.errors import (
    CorruptEpisodeError,
    DatasetExistsError,
    DiskFullError,
    KnonikError,
)
from knonik_torchrl.format import SUPPORTED_DTYPES, Dataset, DatasetWriter, Preset, StreamPolicy
from knonik_torchrl.format import io as knk_io
from knonik_torchrl.format.codecs import Bytes, Zstd

FAST = Preset(
    "test-fast", rgb=StreamPolicy(((Bytes(), Zstd(3)),)), array=StreamPolicy(((Bytes(), Zstd(3)),))
)


def _episode(length: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "actions": np.full((length, 3), 0.75, np.float32)
        + rng.normal(size=(length, 3)).astype(np.float32),
        "obs/rgb": rng.integers(0, 255, (length, 4, 4, 3), dtype=np.uint8),
    }


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return list(a) == list(b) and all(
        a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and a[k].tobytes() == b[k].tobytes()
        for k in a
    )


@pytest.fixture
def dataset(tmp_path):
    path = tmp_path / "ds"
    episodes = [_episode(n, n) for n in (6, 9)]
    with DatasetWriter(path, preset=FAST) as w:
        for i, ep in enumerate(episodes):
            w.add_episode(ep, metadata={"demo_id": i})
    return path, episodes


def _edit(path, change) -> None:
    edit_manifest(path, change)


# -- path escapes -------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("file", "problem"),
    [
        ("../outside.knk", "resolves outside the dataset directory {root}"),
        ("episodes/../../outside.knk", "resolves outside the dataset directory {root}"),
        ("{outside}", "is an absolute path; entries must name files inside the dataset"),
    ],
    ids=["dotdot", "episodes-dotdot", "absolute"],
)
def test_manifest_path_escape_refused_on_open(dataset, file, problem):
    path, _ = dataset
    outside = path.parent / "outside.knk"
    shutil.copy(path / "episodes" / "episode_000000.knk", outside)  # a valid episode
    file = file.format(outside=outside)
    _edit(path, lambda m: m["episodes"][0].update(file=file))
    message = f"{path}/manifest.json: episode 0: file {file!r} {problem.format(root=path)}"
    for opener in (Dataset, lambda p: DatasetWriter(p, append=True)):
        with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
            opener(path)


def test_symlink_escape_refused_on_read(dataset):
    path, episodes = dataset
    outside = path.parent / "outside.knk"
    shutil.copy(path / "episodes" / "episode_000000.knk", outside)
    os.symlink("../../outside.knk", path / "episodes" / "link.knk")
    _edit(path, lambda m: m["episodes"][0].__setitem__("file", "episodes/link.knk"))
    ds = Dataset(path)
    message = (
        f"{path}/manifest.json: episode 0: file 'episodes/link.knk' resolves outside the "
        f"dataset directory {os.path.realpath(path)} (to {os.path.realpath(outside)}"
    )
    for read in (ds.read_episode, lambda i: ds.read_episode(i, keys=["actions"])):
        with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
            read(0)
    with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
        ds.verify_episode(0)
    # links that stay inside are fine, and so is a dataset directory reached by a link
    os.remove(path / "episodes" / "link.knk")
    os.symlink("episode_000000.knk", path / "episodes" / "link.knk")
    assert _same(Dataset(path).read_episode(0), episodes[0])
    os.symlink(path, path.parent / "alias")
    assert _same(Dataset(path.parent / "alias").read_episode(1), episodes[1])


def test_symlinked_episodes_dir_manifest_and_lock_refused(dataset, tmp_path):
    path, _ = dataset
    elsewhere = tmp_path / "elsewhere"
    shutil.move(path / "episodes", elsewhere)
    os.symlink(elsewhere, path / "episodes")
    with pytest.raises(CorruptEpisodeError, match=re.escape("resolves outside the dataset")):
        Dataset(path).read_episode(0)
    with DatasetWriter(path, append=True) as w:
        with pytest.raises(
            CorruptEpisodeError,
            match=re.escape(f"{path}/episodes: resolves outside the dataset directory"),
        ):
            w.add_episode(_episode(3, 0))
    assert sorted(os.listdir(elsewhere)) == ["episode_000000.knk", "episode_000001.knk"]
    shutil.copy(path / "manifest.json", tmp_path / "m.json")
    os.remove(path / "manifest.json")
    os.symlink(tmp_path / "m.json", path / "manifest.json")
    with pytest.raises(
        CorruptEpisodeError, match=re.escape(f"{path}/manifest.json: resolves outside the dataset")
    ):
        Dataset(path)
    target = tmp_path / "not-a-lock"
    os.remove(path / ".manifest.lock")
    os.symlink(target, path / ".manifest.lock")
    with pytest.raises(
        CorruptEpisodeError, match=re.escape(f"{path}/.manifest.lock: is a symbolic link")
    ):
        DatasetWriter(path, append=True)
    assert not target.exists()  # the link was not followed to create a file


# -- manifest edits -----------------------------------------------------------------------
def test_schema_dtype_edit_never_casts(dataset):
    path, episodes = dataset

    def change(m):
        m["schema"]["actions"]["dtype"] = "int64"  # 4 -> 8 bytes: keep raw_nbytes consistent
        for e in m["episodes"]:
            e["raw_nbytes"] += e["length"] * 3 * 4

    _edit(path, change)
    ds = Dataset(path)  # the manifest itself is well formed
    message = (
        f"{ds.file(0)}: key 'actions': dtype float32 with shape (6, 3) in the episode, the "
        "manifest expects dtype int64 with shape (6, 3)"
    )
    for keys in (None, ["actions"], ["obs/rgb"]):
        with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
            Dataset(path).read_episode(0, keys=keys)
    with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
        ds.verify_episode(0)


def test_storage_never_serves_a_cast(dataset, tmp_path):
    torch = pytest.importorskip("torch")
    from knonik_torchrl.storages import KnonikStorage

    path, episodes = dataset
    cache = tmp_path / "cache"
    storage = KnonikStorage(path, cache="mmap", cache_dir=cache, float_dtype=None)
    first = storage.get(np.arange(6))["actions"]
    assert torch.equal(first, torch.from_numpy(episodes[0]["actions"]))

    def change(m):
        m["schema"]["actions"]["dtype"] = "int32"  # same size: only the dtype differs

    _edit(path, change)
    for mode in ("mmap", "ram"):  # a warm mmap cache must not serve the old decode cast
        storage = KnonikStorage(path, cache=mode, cache_dir=cache, float_dtype=None)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the cache may say it drops its stale entry
            with pytest.raises(
                CorruptEpisodeError, match=re.escape("manifest expects dtype int32")
            ):
                storage.get(np.arange(6))


@pytest.mark.parametrize(
    ("change", "message", "on_open"),
    [
        (
            lambda m: m["schema"]["actions"].__setitem__("shape", [3, 1]),
            "key 'actions': dtype float32 with shape (6, 3) in the episode, the manifest "
            "expects dtype float32 with shape (6, 3, 1)",
            False,
        ),
        (
            lambda m: m["schema"]["actions"].__setitem__("shape", [4]),
            "episode 0: field 'raw_nbytes': expected 6 steps x 64 bytes per step (the schema) "
            "= 384, got 360",
            True,
        ),
        (
            lambda m: m["episodes"][0].update(length=5, raw_nbytes=5 * 60),
            "6 steps, the manifest expects 5",
            False,
        ),
        (
            lambda m: m["episodes"][0].update(length=-6),
            "episode 0: field 'length': expected an integer in [1, 4611686018427387904], got "
            "-6 (int)",
            True,
        ),
        (
            lambda m: m["episodes"][1].pop("checksum"),
            "episode 1: missing field 'checksum'",
            True,
        ),
        (
            lambda m: m["episodes"][1].update(nbytes="123"),
            "episode 1: field 'nbytes': expected an integer in [32, 4611686018427387904], got "
            "'123' (str)",
            True,
        ),
        (
            lambda m: m["episodes"][1].update(length=True),
            "episode 1: field 'length': expected an integer",
            True,
        ),
        (lambda m: m.pop("schema"), "missing field 'schema'", True),
        (
            lambda m: m["schema"]["obs/rgb"].__setitem__("dtype", "object"),
            "schema key 'obs/rgb': unsupported dtype 'object'",
            True,
        ),
        (
            lambda m: m["episodes"][1].update(file=m["episodes"][0]["file"]),
            "episode 1: file 'episodes/episode_000000.knk' is also listed by episode 0",
            True,
        ),
        (
            lambda m: m.update(quarantine=[5]),
            "field 'quarantine': expected episode indices in [0, 2), got 5 (int)",
            True,
        ),
        (lambda m: m.update(episodes={"0": 1}), "field 'episodes': expected a list", True),
        (lambda m: m["episodes"].append(7), "episode 2: expected an object, got 7 (int)", True),
        (
            lambda m: m["episodes"][0].update(nbytes=m["episodes"][0]["nbytes"] + 64),
            "bytes, the manifest expects",
            False,
        ),
        (
            lambda m: m["episodes"][0]["key_nbytes"].update(actions=1),
            "key 'actions': blob of",
            False,
        ),
        (
            lambda m: m["schema"].update(extra={"dtype": "uint8", "shape": [0]}),
            "field 'codecs': keys ['actions', 'obs/rgb'] do not match the schema's",
            True,
        ),
    ],
    ids=[
        "step-shape",
        "step-size",
        "length",
        "negative-length",
        "missing-checksum",
        "nbytes-str",
        "length-bool",
        "missing-schema",
        "object-dtype",
        "duplicate-file",
        "quarantine-range",
        "episodes-dict",
        "entry-int",
        "file-size",
        "key-nbytes",
        "extra-key",
    ],
)
def test_manifest_edits_refused(dataset, change, message, on_open):
    path, _ = dataset
    _edit(path, change)
    if on_open:
        with pytest.raises(CorruptEpisodeError, match=re.escape(f"{path}/manifest.json: ")):
            Dataset(path)
        with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
            Dataset(path)
        with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
            DatasetWriter(path, append=True)
        return
    ds = Dataset(path)
    for keys in (None, ["actions"]):
        with pytest.raises(CorruptEpisodeError, match=re.escape(f"{ds.file(0)}: ")):
            Dataset(path).read_episode(0, keys=keys)
        with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
            Dataset(path).read_episode(0, keys=keys)


@pytest.mark.parametrize(
    "raw",
    [
        b"[" * 100_000 + b"]" * 100_000,
        b'{"format": 1' + b"0" * 5000 + b"}",
        b"\xed\xa0\x80",
        b"\xff",
    ],
    ids=["deep", "long-int", "surrogate", "not-utf8"],
)
def test_unparsable_manifest(dataset, raw):
    path, _ = dataset
    (path / "manifest.json").write_bytes(raw)
    with pytest.raises(
        CorruptEpisodeError, match=re.escape(f"{path}/manifest.json: corrupt manifest JSON")
    ):
        Dataset(path)


def test_fifo_or_directory_entries_refused(dataset):
    path, _ = dataset
    fifo = path / "episodes" / "fifo.knk"
    os.mkfifo(fifo)
    _edit(path, lambda m: m["episodes"][0].update(file="episodes/fifo.knk"))
    _edit(path, lambda m: m["episodes"][1].update(file="episodes"))
    ds = Dataset(path)
    # hold the FIFO open so that a reader that does not refuse it blocks in read(), not open()
    keep = os.open(fifo, os.O_RDWR | os.O_NONBLOCK)
    errors: list[BaseException] = []

    def read_fifo():
        try:
            ds.read_episode(0)
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            errors.append(exc)

    reader = threading.Thread(target=read_fifo, daemon=True)
    reader.start()
    reader.join(timeout=10)
    blocked = reader.is_alive()
    os.close(keep)  # unblocks a blocked reader
    reader.join(timeout=10)
    assert not blocked, "reading a FIFO listed in the manifest blocked"
    message = "episode 0: file 'episodes/fifo.knk' is not a regular file (mode prw"
    assert isinstance(errors[0], CorruptEpisodeError) and message in str(errors[0])
    with pytest.raises(
        CorruptEpisodeError,
        match=re.escape("episode 1: file 'episodes' is not a regular file (mode drwx"),
    ):
        ds.read_episode(1)


_JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=6)
    | st.sampled_from(["float32", "int64", "uint8", "../x.knk", "/etc/passwd", "0" * 32]),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=6,
)


def _paths(obj, prefix=()):
    """Every (container path, key) of a JSON value, for mutation."""
    out = []
    items = (
        obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    )
    for k, v in items:
        out.append((prefix, k))
        out += _paths(v, (*prefix, k))
    return out


def _mutate(manifest, data):
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        paths = _paths(manifest)
        where, key = data.draw(st.sampled_from(paths), label="path")
        parent = manifest
        for part in where:
            parent = parent[part]
        op = data.draw(st.sampled_from(["replace", "delete", "swap", "tweak", "tweak"]), label="op")
        value = parent[key]
        if op == "tweak" and isinstance(value, int) and not isinstance(value, bool):
            # a plausible edit that passes the type checks: only the cross-checks can catch it
            parent[key] = data.draw(
                st.sampled_from([value + 1, value - 1, 2 * value, -value, value + 64, 0]),
                label="int",
            )
        elif op == "tweak" and isinstance(value, str) and value in SUPPORTED_DTYPES:
            parent[key] = data.draw(st.sampled_from(SUPPORTED_DTYPES), label="dtype")
        elif op == "delete":
            del parent[key]
        elif op == "swap":  # a value taken from elsewhere in the manifest: plausible types
            other_where, other_key = data.draw(st.sampled_from(paths), label="from")
            source = manifest
            for part in other_where:
                source = source[part]
            parent[key] = copy.deepcopy(source[other_key])
        else:
            parent[key] = data.draw(_JSON, label="value")


@pytest.fixture(scope="module")
def fuzz_dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        for i, n in enumerate((3, 4, 5)):
            w.add_episode(_episode(n, n), metadata={"demo_id": i, "score": 0.5})
    ds = Dataset(path)
    truth = {ds.episode(i).checksum: ds.read_episode(i) for i in range(len(ds))}
    return path, legacy_document(path), truth


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_manifest_fuzz_only_knonik_errors_never_wrong_data(fuzz_dataset, data):
    path, original, truth = fuzz_dataset
    manifest = copy.deepcopy(original)
    _mutate(manifest, data)
    (path / "manifest.json").write_text(json.dumps(manifest))
    try:
        ds = Dataset(path)
    except KnonikError:
        return
    assert ds.num_steps == int(ds.episode_lengths.sum())
    assert all(ds.episode_lengths >= 1)
    assert ds.quarantined <= set(range(len(ds)))
    for i in range(len(ds)):
        ds.cache_token(i)
        try:
            ds.decode_workspace(i)
            whole = ds.read_episode(i)
            part = ds.read_episode(i, keys=list(ds.schema)[:1])
        except KnonikError:
            continue
        want = truth[ds.episode(i).checksum]  # what the entry's checksum says it holds
        assert _same(whole, want)
        key = list(ds.schema)[0]
        assert _same(part, {key: want[key]})
        for key, array in whole.items():
            step = ds.schema[key]
            assert (array.dtype.name, array.shape) == (
                step.dtype,
                (ds.episode(i).length, *step.shape),
            )


# -- crashes, concurrency -----------------------------------------------------------------
_CHILD = r"""
import os, sys, time
import numpy as np
from knonik_torchrl.errors import DatasetExistsError
from knonik_torchrl.format import DatasetWriter, Preset, StreamPolicy
from knonik_torchrl.format.codecs import Bytes, Zstd

path, tag, count, append, go = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5]
fast = Preset("test-fast", rgb=StreamPolicy(((Bytes(), Zstd(3)),)),
              array=StreamPolicy(((Bytes(), Zstd(3)),)))
rng = np.random.default_rng(abs(hash(tag)) % 2**32)
print("ready", flush=True)
while go != "-" and not os.path.exists(go):
    time.sleep(0.002)
try:
    w = DatasetWriter(path, preset=fast, append=append == "1")
except DatasetExistsError:
    print("exists", flush=True)
    sys.exit(0)
print("opened", flush=True)
with w:
    for j in range(count):
        n = int(rng.integers(2, 12))
        w.add_episode({"actions": rng.normal(size=(n, 7)),
                       "obs/rgb": rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8)},
                      metadata={"writer": tag, "j": j})
        print("c", flush=True)
print("done", flush=True)
"""


def _child_episode(length: int) -> dict[str, np.ndarray]:
    """An episode with the children's schema."""
    rng = np.random.default_rng(length)
    return {
        "actions": rng.normal(size=(length, 7)),
        "obs/rgb": rng.integers(0, 255, (length, 32, 32, 3), dtype=np.uint8),
    }


def _spawn(path, tag, count, *, append=True, go="-") -> subprocess.Popen:
    args = [sys.executable, "-c", _CHILD, str(path), tag, str(count), "1" if append else "0"]
    return subprocess.Popen([*args, str(go)], stdout=subprocess.PIPE, text=True)


def _events(out: str) -> list[str]:
    return [line for line in out.split() if line != "c"]


def _check_all(path) -> list[tuple[str, int]]:
    ds = Dataset(path)
    for i in range(len(ds)):
        ds.verify_episode(i)
        ds.read_episode(i)
    return [
        (ds.episode(i).metadata.get("writer"), ds.episode(i).metadata.get("j"))
        for i in range(len(ds))
    ]  # noqa: E501


def test_kill_9_during_writes_never_corrupts(tmp_path):
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        w.add_episode(_child_episode(3), metadata={"writer": "seed", "j": 0})
    rng = np.random.default_rng(0)
    seen_temp = 0
    count = 1
    for it in range(6):
        child = _spawn(path, f"k{it}", 500)
        assert child.stdout.readline().strip() == "ready"
        assert child.stdout.readline().strip() == "opened"
        if it == 5:  # at least one commit in the run, however slow the machine
            assert child.stdout.readline().strip() == "c"
        time.sleep(float(rng.uniform(0.0, 0.3)))
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
        child.stdout.close()
        temps = [f for d in (path, path / "episodes") for f in os.listdir(d) if f.endswith(".tmp")]
        seen_temp += len(temps)
        listed = _check_all(path)  # opens, every listed episode reads and verifies
        assert len(listed) >= count and listed[0] == ("seed", 0)
        count = len(listed)
        with DatasetWriter(path, append=True):  # the next writer removes the dead one's temps
            pass
        for d in (path, path / "episodes"):
            assert not [f for f in os.listdir(d) if f.endswith(".tmp")]
    assert count > 1  # the children did commit episodes before being killed


def test_concurrent_appenders_lose_nothing(tmp_path):
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        w.add_episode(_child_episode(3), metadata={"writer": "seed", "j": 0})
    go = tmp_path / "go"
    children = [_spawn(path, f"a{i}", 6, go=go) for i in range(3)]
    for child in children:
        assert child.stdout.readline().strip() == "ready"
    go.touch()
    opened = 0
    while any(child.poll() is None for child in children) and opened < 200:
        with DatasetWriter(path, append=True):  # cleans temporary files under the lock
            opened += 1
    for child in children:
        out, _ = child.communicate(timeout=60)
        assert child.returncode == 0 and _events(out) == ["opened", "done"]
    assert opened > 0
    listed = _check_all(path)
    assert sorted(listed[1:]) == sorted((f"a{i}", j) for i in range(3) for j in range(6))


@pytest.mark.parametrize("append", [True, False], ids=["append", "exclusive"])
def test_concurrent_creators_lose_nothing(tmp_path, append):
    path = tmp_path / "ds"
    go = tmp_path / "go"
    children = [_spawn(path, f"c{i}", 4, append=append, go=go) for i in range(3)]
    for child in children:
        assert child.stdout.readline().strip() == "ready"
    go.touch()
    outs = []
    for child in children:
        out, _ = child.communicate(timeout=60)
        assert child.returncode == 0
        outs.append(_events(out))
    listed = _check_all(path)
    winners = [f"c{i}" for i, out in enumerate(outs) if out == ["opened", "done"]]
    if append:
        assert len(winners) == 3
    else:
        assert len(winners) == 1 and sorted(outs).count(["exists"]) == 2
    assert sorted(listed) == sorted((w, j) for w in winners for j in range(4))


@pytest.mark.parametrize("append", [True, False], ids=["append", "exclusive"])
def test_creation_rechecks_for_a_manifest_under_the_lock(tmp_path, append):
    path = tmp_path / "ds"
    path.mkdir()
    fd = os.open(path / ".manifest.lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    result: dict[str, object] = {}

    def create():
        try:
            with DatasetWriter(path, preset=FAST, append=append) as w:
                result["index"] = w.add_episode(_episode(4, 1), metadata={"writer": "late"})
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            result["error"] = exc

    thread = threading.Thread(target=create)
    thread.start()
    time.sleep(0.3)  # the creator now waits for the lock
    # meanwhile another writer created the dataset and committed an episode
    other = tmp_path / "other"
    with DatasetWriter(other, preset=FAST) as w:
        w.add_episode(_episode(3, 0), metadata={"writer": "first"})
    shutil.copytree(other / "episodes", path / "episodes", dirs_exist_ok=True)
    shutil.copytree(other / "segments", path / "segments", dirs_exist_ok=True)
    shutil.copy(other / "manifest.json", path / "manifest.json")
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)
    thread.join(timeout=30)
    ds = Dataset(path)
    if append:
        assert result == {"index": 1}
        assert [ds.episode(i).metadata["writer"] for i in range(2)] == ["first", "late"]
    else:
        assert isinstance(result.get("error"), DatasetExistsError)
        assert len(ds) == 1
    _check_all(path)


# -- full disk ------------------------------------------------------------------------------
@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT], ids=["ENOSPC", "EDQUOT"])
@pytest.mark.parametrize("failing", [1, 3], ids=["episode-file", "manifest"])
def test_disk_full_names_file_and_dataset_and_leaves_nothing(dataset, monkeypatch, code, failing):
    path, episodes = dataset
    before = (path / "manifest.json").read_bytes()
    calls = []
    real_fsync = os.fsync

    def fsync(fd):
        calls.append(fd)
        if len(calls) == failing:  # 1: the episode file, 2: its directory, 3: the segment
            raise OSError(code, os.strerror(code))
        return real_fsync(fd)

    with DatasetWriter(path, append=True) as w:
        monkeypatch.setattr(os, "fsync", fsync)
        with pytest.raises(DiskFullError) as info:
            w.add_episode(_episode(5, 5))
        monkeypatch.undo()
        assert len(w) == 2
    segment = "segments/segment_000000000003.jsonl"  # the third commit's manifest segment
    target = path / ("episodes/episode_000002.knk" if failing == 1 else segment)
    assert info.value.errno == code and isinstance(info.value, OSError)
    text = str(info.value)
    assert text.startswith(
        f"[Errno {code}] {path}: cannot commit episode 2 (the dataset keeps its 2 episodes): "
        f"{target}: "
    )
    assert re.search(r"writing it needs \d+ bytes, \d+ bytes are free on its filesystem", text)
    assert (path / "manifest.json").read_bytes() == before
    assert sorted(os.listdir(path / "episodes")) == ["episode_000000.knk", "episode_000001.knk"]
    assert sorted(os.listdir(path / "segments")) == [
        "segment_000000000001.jsonl",
        "segment_000000000002.jsonl",
    ]
    for d in (path, path / "episodes", path / "segments"):
        assert not [f for f in os.listdir(d) if f.endswith(".tmp")]
    assert [_same(Dataset(path).read_episode(i), episodes[i]) for i in range(2)] == [True, True]


# -- stale temporary files --------------------------------------------------------------------
def test_stale_temps_removed_by_the_next_writer(dataset):
    path, _ = dataset
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        names = {
            "dead-manifest": f".manifest.json.{dead.pid}.0123456789ab.tmp",
            "alive-manifest": f".manifest.json.{alive.pid}.0123456789ab.tmp",
            "old-legacy": ".manifest.json.abcd_123.tmp",
            "young-legacy": ".manifest.json.zyxw_987.tmp",
            "foreign": f".notes.txt.{dead.pid}.0123456789ab.tmp",
            "user": "mine.tmp",
        }
        for name in names.values():
            (path / name).write_bytes(b"partial")
        episode_tmp = path / "episodes" / f".episode_000002.knk.{dead.pid}.0123456789ab.tmp"
        episode_tmp.write_bytes(b"partial")
        hour_ago = time.time() - 3600
        os.utime(path / names["old-legacy"], (hour_ago, hour_ago))
        with DatasetWriter(path, append=True) as w:
            assert sorted(w.removed_temps) == sorted(
                [names["dead-manifest"], names["old-legacy"], f"episodes/{episode_tmp.name}"]
            )
        left = set(os.listdir(path))
        assert {names[k] for k in ("alive-manifest", "young-legacy", "foreign", "user")} <= left
        assert not {names["dead-manifest"], names["old-legacy"]} & left
        assert not episode_tmp.exists()
    finally:
        alive.kill()
        alive.wait()


def test_temp_name_pattern():
    assert knk_io.TEMP_NAME.match(".episode_000001.knk.4242.0123456789ab.tmp")["pid"] == "4242"
    assert knk_io.TEMP_NAME.match(".manifest.json.k2j_9x0a.tmp")["pid"] is None
    assert knk_io.TEMP_NAME.match("manifest.json.tmp") is None


# -- file modes ---------------------------------------------------------------------------------
@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002], ids=["022", "077", "002"])
def test_files_honour_the_umask(tmp_path, umask):
    path = tmp_path / "ds"
    old = os.umask(umask)
    try:
        with DatasetWriter(path, preset=FAST) as w:
            w.add_episode(_episode(3, 0))
        Dataset(path).update_metadata(0, {"score": 1.0})  # a manifest rewrite
    finally:
        os.umask(old)
    modes = {}
    for root, dirs, files in os.walk(path):
        for name in dirs + files:
            full = os.path.join(root, name)
            modes[os.path.relpath(full, path)] = stat.S_IMODE(os.lstat(full).st_mode)
    assert set(modes) == {
        "manifest.json",
        ".manifest.lock",
        "episodes",
        "episodes/episode_000000.knk",
        "segments",
        "segments/segment_000000000001.jsonl",  # the episode's commit
        "segments/segment_000000000002.jsonl",  # the metadata update's
    }
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o777 & ~umask
    for name, mode in modes.items():
        expected = (0o777 if name in ("episodes", "segments") else 0o666) & ~umask
        assert mode == expected, (name, oct(mode))
