"""Datasets on object stores: fsspec URLs through a real S3 API (moto's server on 127.0.0.1).

Covers format/remote.py (the fsspec filesystem), format/fetch.py (ranged reads,
prefetch), the object-store commit path of format/dataset.py (conditional writes,
concurrent appenders) and ``--storage-options`` through KnonikStorage and the CLI.
"""

from __future__ import annotations

import json
import pickle
import re
import threading
import time

import numpy as np
import pytest
from s3_fixtures import LoopbackS3

from knonik_torchrl.errors import (
    CommitConflictError,
    DatasetExistsError,
    DependencyUnavailableError,
    StorageURLError,
)
from knonik_torchrl.format import Dataset, DatasetWriter, encode_episode, is_dataset
from knonik_torchrl.format import dataset as dataset_module
from knonik_torchrl.format.io import LocalFileSystem
from knonik_torchrl.format.manifest_log import segment_file
from knonik_torchrl.format.remote import FsspecFileSystem

FAST = "lossless-fast"
LOWDIM = ["actions", "obs/ee_pos", "obs/joint_states"]


def _episodes(factory, n: int, length: int = 10) -> list[dict[str, np.ndarray]]:
    return [factory(length=length + i, size=16, seed=i) for i in range(n)]


def _write(url: str, episodes, **kwargs) -> None:
    with DatasetWriter(url, preset=FAST, **kwargs) as w:
        for i, ep in enumerate(episodes):
            w.add_episode(ep, metadata={"demo_id": i})


def _assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def s3_dataset(s3_server: LoopbackS3, episode_factory):
    """``(url, storage_options, episodes)``: 4 small episodes on S3, read-only for tests."""
    opts = s3_server.storage_options()
    url = f"s3://{s3_server.make_bucket()}/ds"
    episodes = _episodes(episode_factory, 4)
    _write(url, episodes, storage_options=opts)
    return url, opts, episodes


# -- write, read bit-exact, ranged reads ---------------------------------------------------
def test_s3_roundtrip_is_bit_exact_and_pickles(s3_dataset):
    url, opts, episodes = s3_dataset
    assert is_dataset(url, storage_options=opts)
    ds = Dataset(url + "/", storage_options=opts)
    assert ds.path == url and ds.remote and len(ds) == 4
    assert [ds.episode(i).metadata["demo_id"] for i in range(4)] == [0, 1, 2, 3]
    for i, ep in enumerate(episodes):
        _assert_same(ds.read_episode(i), ep)
        _assert_same(ds.read_episode(i, keys=LOWDIM), {k: ep[k] for k in LOWDIM})
        ds.verify_episode(i, deep=True)
    # every object is written whole by this writer: its episodes carry its unique name
    assert all(re.fullmatch(r"episodes/episode_00000\d-[0-9a-f]{8}\.knk", ds.episode(i).file)
               for i in range(4))
    copy = pickle.loads(pickle.dumps(ds))  # DataLoader workers, spawn: options travel along
    assert isinstance(copy._fs, FsspecFileSystem) and copy._fs.storage_options == opts
    _assert_same(copy.read_episode(3), episodes[3])
    with pytest.raises(DatasetExistsError, match=re.escape("pass append=True")):
        DatasetWriter(url, storage_options=opts)


def test_key_subset_reads_only_its_blobs_in_one_request(s3_bucket, episode_factory):
    url, opts = s3_bucket.url("ds"), s3_bucket.storage_options
    ep = episode_factory(length=40, size=32, seed=3)
    _write(url, [ep], storage_options=opts)
    ds = Dataset(url, storage_options=opts)
    server = s3_bucket.server
    info = ds.episode(0)
    wanted = sum(info.key_nbytes[k] for k in LOWDIM)
    assert wanted < 0.5 * info.nbytes  # a small subset: header, then its ranges
    server.reset_counters()
    _assert_same(ds.read_episode(0, keys=LOWDIM), {k: ep[k] for k in LOWDIM})
    assert server.methods == {"GET": 2}  # the header, then the coalesced blobs
    assert server.bytes_sent < 0.5 * info.nbytes
    # header cached: blobs next to each other in the file come in one ranged request
    header = ds.read_header(0)
    order = sorted(header.blobs, key=lambda k: header.blobs[k].offset)
    last_camera = max(order.index(k) for k in order if k.endswith("_rgb"))
    tail = order[last_camera + 1 :]  # low-dim keys written after the cameras: adjacent
    assert len(tail) >= 3
    server.reset_counters()
    _assert_same(ds.read_episode(0, keys=tail[::-1]), {k: ep[k] for k in tail})
    assert server.requests == 1
    assert server.bytes_sent <= sum(info.key_nbytes[k] for k in tail) + 64 * len(tail)
    server.reset_counters()
    fresh = Dataset(url, storage_options=opts)
    server.reset_counters()
    fresh.read_episode(0, keys=list(ep))  # most of the file: read whole, one request
    assert server.requests == 1 and server.bytes_sent == info.nbytes


def test_open_reads_segments_concurrently(s3_bucket, tmp_path):
    local = tmp_path / "ds"
    enc = encode_episode({"x": np.zeros((1, 2), np.float32)}, preset=FAST)
    with DatasetWriter(local, preset=FAST) as w:
        for i in range(20):  # 16 fold into one level-1 segment: 5 segments remain
            w.add_encoded(enc, metadata={"demo_id": i})
    url, opts = s3_bucket.url("ds"), s3_bucket.storage_options
    fs = FsspecFileSystem("s3", opts)
    index = json.loads((local / "manifest.json").read_text())
    assert len(index["segments"]) == 5
    for rel in ["manifest.json", *(seg["file"] for seg in index["segments"])]:
        fs.write_atomic(f"{url}/{rel}", (local / rel).read_bytes())  # opening reads no episode
    latency = s3_bucket.server.latency_s = 0.1
    t = time.perf_counter()
    for rel in ["manifest.json", *(seg["file"] for seg in index["segments"])]:
        fs.read_bytes(f"{url}/{rel}")  # one round trip each
    sequential = time.perf_counter() - t
    s3_bucket.server.reset_counters()
    t = time.perf_counter()
    ds = Dataset(url, storage_options=opts)
    took = time.perf_counter() - t
    assert len(ds) == 20 and ds.episode(19).metadata == {"demo_id": 19}
    assert s3_bucket.server.methods == {"GET": 6}  # the index, then the 5 segments ...
    assert sequential - took >= 0.5 * 4 * latency, (sequential, took)  # ... at once


# -- concurrent appenders: conditional writes ------------------------------------------------
def test_concurrent_appenders_lose_no_episode(s3_bucket):
    url, opts = s3_bucket.url("ds"), s3_bucket.storage_options
    s3_bucket.server.latency_s = 0.005  # widen the race windows a little
    per_writer = 4
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def append(writer: int) -> None:
        try:
            with DatasetWriter(url, preset=FAST, append=True, storage_options=opts) as w:
                start.wait()
                for i in range(per_writer):
                    arrays = {"x": np.full((2, 3), 10 * writer + i, np.int16)}
                    w.add_episode(arrays, metadata={"writer": writer, "i": i})
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=append, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    ds = Dataset(url, storage_options=opts)
    got = sorted((m["writer"], m["i"]) for m in (ds.episode(j).metadata for j in range(len(ds))))
    assert got == [(w, i) for w in range(2) for i in range(per_writer)]
    for j in range(len(ds)):
        m = ds.episode(j).metadata
        assert np.all(ds.read_episode(j)["x"] == 10 * m["writer"] + m["i"])
    assert len({ds.episode(j).file for j in range(len(ds))}) == len(ds)  # none overwritten
    # metadata commits take the same path
    ds.update_metadata(1, {"score": 0.5})
    ds.set_quarantine([0])
    again = Dataset(url, storage_options=opts)
    assert again.episode(1).metadata["score"] == 0.5 and again.quarantined == frozenset({0})


def test_quarantine_update_is_recomputed_after_a_lost_claim(s3_bucket, monkeypatch):
    url, opts = s3_bucket.url("ds"), s3_bucket.storage_options
    _write(url, [{"x": np.arange(3)} for _ in range(3)], storage_options=opts)
    first, second = Dataset(url, storage_options=opts), Dataset(url, storage_options=opts)
    s3_bucket.server.reset_counters()
    first.update_quarantine(add=[0])
    # the index (is the change made already?); the index again, the segment claim and the
    # index; then the refresh: the index and the new segment. The segments read at open
    # are not read again to compute the new list.
    assert (s3_bucket.server.methods["GET"], s3_bucket.server.methods["PUT"]) == (4, 2)
    assert second.update_quarantine(add=[1]) == {0, 1}  # its stale view is not what it commits
    real, raced = dataset_module.document_at, []

    def racing(fs, path, index, cache=None):
        doc = real(fs, path, index, cache)
        if not raced:  # another writer commits between this read and the claim
            raced.append(index["generation"])
            Dataset(url, storage_options=opts).update_quarantine(add=[2])
        return doc

    monkeypatch.setattr(dataset_module, "document_at", racing)
    assert second.update_quarantine(remove=[0]) == {1, 2}  # the claim was lost, then redone
    assert Dataset(url, storage_options=opts).quarantined == {1, 2}
    index = json.loads(FsspecFileSystem("s3", opts).read_bytes(url + "/manifest.json"))
    assert index["generation"] == raced[0] + 2


def test_lost_claim_waits_then_names_the_claim(s3_bucket, monkeypatch):
    url, opts = s3_bucket.url("ds"), s3_bucket.storage_options
    _write(url, [{"x": np.arange(3)}], storage_options=opts)
    fs = FsspecFileSystem("s3", opts)
    index = json.loads(fs.read_bytes(url + "/manifest.json"))
    claim = f"{url}/{segment_file(index['generation'] + 1)}"
    fs.write_new(claim, b"")  # a writer that claimed the next generation, then stalled
    monkeypatch.setattr(dataset_module, "COMMIT_WAIT_SECONDS", 0.3)
    w = DatasetWriter(url, append=True, storage_options=opts)
    assert fs.exists(claim)  # opening keeps a young claim: its writer may be alive
    fix = f"if no other writer runs, delete {claim}"
    with pytest.raises(CommitConflictError, match=re.escape(fix)):
        w.add_episode({"x": np.arange(2)})
    assert len(Dataset(url, storage_options=opts)) == 1
    # once older than STALE_TEMP_SECONDS it is a crashed writer's: removed, commit goes on
    monkeypatch.setattr(dataset_module, "STALE_TEMP_SECONDS", 0.0)
    assert w.add_episode({"x": np.arange(2)}) == 1
    assert len(Dataset(url, storage_options=opts)) == 2


# -- prefetch hides latency ---------------------------------------------------------------
def test_prefetch_hides_latency(s3_dataset, s3_server):
    url, opts, episodes = s3_dataset
    keys = tuple(episodes[0])
    latency = 0.1
    plain, ahead = Dataset(url, storage_options=opts), Dataset(url, storage_options=opts)
    s3_server.latency_s = latency
    try:
        t = time.perf_counter()
        for i in range(4):  # what a decode thread waits for without prefetch
            plain._fetch_blobs(i, keys)
        cold = time.perf_counter() - t
        t = time.perf_counter()
        ahead.prefetch(range(4), keys=keys)  # the sampler's hint: fetched concurrently
        fetched = [ahead._prefetcher.take(i, keys) for i in range(4)]  # type: ignore[union-attr]
        hidden = time.perf_counter() - t
        ahead.prefetch(range(4), keys=keys)
        time.sleep(4 * latency)  # while earlier episodes decode
        s3_server.reset_counters()
        for i in range(4):
            _assert_same(ahead.read_episode(i, keys=list(keys)), episodes[i])
        assert s3_server.requests == 0  # decoded from the bytes fetched ahead
    finally:
        s3_server.latency_s = 0.0
    assert all(f is not None for f in fetched)
    # 4 sequential round trips against 4 overlapped ones: at least half of the 3 that
    # overlap is saved, however long the (loaded, threaded) server takes per request
    assert cold >= 4 * latency and cold - hidden >= 0.5 * 3 * latency, (cold, hidden)
    prefetcher = ahead._prefetcher
    assert prefetcher is not None and prefetcher.hits == 8 and prefetcher.held_bytes() == 0
    ahead.close()
    # bounded in bytes: of 4 hinted episodes only what fits is fetched
    first_two = ahead.episode(0).nbytes + ahead.episode(1).nbytes
    small = Dataset(url, storage_options=opts, prefetch_bytes=first_two)
    small.prefetch([0, 1, 2, 3])
    assert small._prefetcher is not None and small._prefetcher.held() == [0, 1]
    assert small._prefetcher.held_bytes() <= first_two
    _assert_same(small.read_episode(2, keys=list(keys)), episodes[2])  # not ahead: read now
    small.close()


# -- KnonikStorage, ReplayBuffer, DataLoader workers ----------------------------------------
def test_knonik_storage_over_s3_samples_through_replay_buffer(s3_dataset, tmp_path):
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.loaders import make_dataloader
    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

    url, opts, episodes = s3_dataset
    storage = KnonikStorage(url, storage_options=opts, cache_dir=tmp_path / "cache",
                            max_active_episodes=2)
    rb = TensorDictReplayBuffer(storage=storage, sampler=KnonikWindowSampler(4, seed=0),
                                batch_size=8)
    seen = set()
    for _ in range(8):
        batch = rb.sample()
        for b, t in zip(*np.nonzero(batch["mask"].numpy()), strict=True):
            e, step = int(batch["episode"][b, t]), int(batch["step"][b, t])
            seen.add(e)
            ep = episodes[e]
            assert np.array_equal(batch["obs", "agentview_rgb"][b, t].numpy(),
                                  ep["obs/agentview_rgb"][step])
            assert np.array_equal(batch["actions"][b, t].numpy(),
                                  ep["actions"][step].astype(np.float32))
    assert seen == {0, 1, 2, 3}
    prefetcher = storage.dataset._prefetcher
    assert prefetcher is not None and prefetcher.fetched > 0  # hints fetched bytes ahead
    assert storage.state_dict()["path"] == url
    copy = pickle.loads(pickle.dumps(storage))  # what a spawned worker receives
    assert copy.storage_options == opts and len(copy) == len(storage)
    storage.close()
    copy.close()
    # a forked worker builds its own S3 client (async clients do not survive fork)
    loader = make_dataloader(url, storage_options=opts, batch_size=4, seq_len=3, seed=0,
                             num_workers=1, cache="ram", multiprocessing_context="fork")
    batch = next(iter(loader))
    assert tuple(batch["actions"].shape) == (4, 3, 7)
    del loader
    from knonik_torchrl.trainers import open_training_data  # knonik train --data s3://...

    data = open_training_data("knonik", url, task=None, batch_size=4, seq_len=3, seed=0,
                              obs_keys=["agentview_rgb", "joint_states"], storage_options=opts)
    assert data.windows == sum(len(ep["actions"]) for ep in episodes)
    assert tuple(next(iter(data.loader))["actions"].shape) == (4, 3, 7)
    data.close()



# -- the CLI: convert to s3://, verify --deep, info -----------------------------------------
def test_cli_convert_to_s3_then_verify_deep(s3_bucket, tmp_path, episode_factory, capsys):
    from knonik_torchrl.cli import main
    from knonik_torchrl.envs import hdf5

    demos = {f"demo_{i}": (episode_factory(length=8 + i, size=16, seed=i), {}) for i in range(2)}
    src = tmp_path / "libero"
    hdf5.write_demos(src / "pick_up_the_milk_demo.hdf5", demos)
    url, options = s3_bucket.url("converted"), ["--storage-options", s3_bucket.options_json]
    assert main(["convert", str(src), url, "--preset", FAST, *options]) == 0
    assert main(["verify", "--deep", url, *options]) == 0
    assert "2 episode(s) verified (deep): ok" in capsys.readouterr().out
    ds = Dataset(url, storage_options=s3_bucket.storage_options)
    for i in range(2):
        got = ds.read_episode(i)
        demo = f"demo_{ds.episode(i).metadata['demo_id']}"
        want = hdf5.read_demo(src / "pick_up_the_milk_demo.hdf5", demo)
        _assert_same({k: got[k] for k in want}, want)
    assert main(["info", "--json", url, *options]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 2
    assert main(["convert", str(src), url, "--preset", FAST, *options]) == 0  # resumes
    assert "converted 0 episodes (2 already present)" in capsys.readouterr().out
    assert main(["convert", url, str(tmp_path / "back"), *options]) == 2  # SRC is local
    assert f"{url!r}: convert reads its source from a local path" in capsys.readouterr().err
    # a prefix holding other objects is refused, as a non-empty local directory is
    fs = FsspecFileSystem("s3", s3_bucket.storage_options)
    other = s3_bucket.url("other")
    fs.write_atomic(f"{other}/important.txt", b"mine")
    assert main(["convert", str(src), other, "--preset", FAST, *options]) == 2
    assert (f"{other!r} is not a Knonik dataset (no manifest.json) and is not empty: it "
            "holds ['important.txt']") in capsys.readouterr().err  # fmt: skip
    assert fs.listdir(other) == ["important.txt"]
    assert main(["score", url, "--write", "--allow-failed", *options]) == 0
    assert main(["annotate", url, *options]) == 0
    scored = Dataset(url, storage_options=s3_bucket.storage_options).episode(1).metadata
    assert "curation" in scored and "annotation" in scored  # committed to the bucket
    out = tmp_path / "exported"
    assert main(["export-hdf5", url, str(out), *options]) == 0
    exported = hdf5.read_demo(out / "pick_up_the_milk_demo.hdf5", "demo_1")
    _assert_same({k: exported[k] for k in demos["demo_1"][0]}, demos["demo_1"][0])
    capsys.readouterr()
    assert main(["verify", url, "--storage-options", "{bad"]) == 2
    err = capsys.readouterr().err
    assert "knonik verify: error: --storage-options '{bad': not valid JSON" in err
    assert main(["verify", str(tmp_path), "--storage-options", "{}"]) == 2  # no dataset here
    assert main(["info", str(src), "--storage-options", '{"anon": true}']) == 2
    assert "were given for a local path" in capsys.readouterr().err


# -- other URLs, errors ---------------------------------------------------------------------
def test_memory_and_file_urls(tmp_path, episode_factory):
    ep = episode_factory(length=8, size=16, seed=1)
    url = "memory://knonik-tests/ds-memory"
    _write(url, [ep])
    ds = Dataset(url)
    assert isinstance(ds._fs, FsspecFileSystem) and ds.remote
    _assert_same(ds.read_episode(0), ep)
    with pytest.raises(DatasetExistsError):
        DatasetWriter(url)
    _write(f"file://{tmp_path}/ds", [ep])
    local = Dataset(f"file://{tmp_path}/ds")
    assert isinstance(local._fs, LocalFileSystem) and not local.remote
    _assert_same(local.read_episode(0, keys=LOWDIM), {k: ep[k] for k in LOWDIM})


def test_clear_errors_for_bad_urls_and_options(tmp_path):
    with pytest.raises(StorageURLError,
                       match=re.escape("nosuch://b/ds: fsspec knows no protocol 'nosuch'")):
        Dataset("nosuch://b/ds")
    with pytest.raises(StorageURLError, match=re.escape("were given for a local path")):
        Dataset(tmp_path, storage_options={"anon": True})
    with pytest.raises(StorageURLError, match=re.escape("storage options must be a mapping")):
        Dataset("memory://x/ds", storage_options=["anon"])  # type: ignore[arg-type]
    with pytest.raises(StorageURLError, match=re.escape("s3://: the URL names no bucket")):
        Dataset("s3://")
    try:
        import gcsfs  # noqa: F401
    except ImportError:
        with pytest.raises(DependencyUnavailableError,
                           match=re.escape("pip install 'knonik-torchrl[gcs]'")):
            Dataset("gs://bucket/ds")


# -- commits that race a fold, and index writes whose outcome the client misreports ----------
def _tiny_writes(url: str, n: int) -> None:
    enc = encode_episode({"x": np.zeros((1, 2), np.float32)}, preset=FAST)
    with DatasetWriter(url, preset=FAST) as w:
        for i in range(n):
            w.add_encoded(enc, metadata={"i": i})


def test_an_append_racing_a_fold_is_retried_not_lost(tmp_path):
    """B read the index; A's 16th commit folded the segments and removed them (its own
    claim among them), so B's claim of that generation succeeded and its fold read
    removed segments: an internal _Vanished escaped and B's episode was lost."""
    url = f"memory://knonik-tests/{tmp_path.name}-race"
    _tiny_writes(url, 15)
    enc = encode_episode({"x": np.ones((1, 2), np.float32)}, preset=FAST)
    a = DatasetWriter(url, preset=FAST, append=True)
    b = DatasetWriter(url, preset=FAST, append=True)
    put, fired = b._fs.write_atomic, []

    def slow_put(file, data):  # while B PUTs its episode object, A commits (and folds)
        if "/episodes/" in file and not fired:
            fired.append(a.add_encoded(enc, metadata={"who": "A"}))
        return put(file, data)

    b._fs.write_atomic = slow_put  # type: ignore[method-assign]
    assert b.add_encoded(enc, metadata={"who": "B"}) == 16 and fired == [15]
    ds = Dataset(url)
    assert [ds.episode(i).metadata.get("who") for i in (15, 16)] == ["A", "B"]
    for i in range(len(ds)):
        ds.verify_episode(i)


def test_an_index_write_that_landed_despite_an_error_keeps_the_dataset_whole(tmp_path):
    """An upload can reach the store while the client reports an error (a read timeout
    after the PUT): the commit removed the segment (and episode) the new index listed,
    and no episode could be read any more."""
    from knonik_torchrl.errors import ObjectStoreConnectionError

    url = f"memory://knonik-tests/{tmp_path.name}-ambiguous"
    _tiny_writes(url, 3)
    enc = encode_episode({"x": np.ones((1, 2), np.float32)}, preset=FAST)
    w = DatasetWriter(url, preset=FAST, append=True)
    put = w._fs.write_atomic

    def landed_then_failed(file, data):
        put(file, data)
        if file.endswith("/manifest.json"):
            raise ObjectStoreConnectionError(f"{file}: read timeout after the upload")

    w._fs.write_atomic = landed_then_failed  # type: ignore[method-assign]
    assert w.add_encoded(enc, metadata={"i": 3}) == 3  # it landed: the commit stands
    ds = Dataset(url)
    assert len(ds) == 4 and ds.episode(3).metadata == {"i": 3}
    for i in range(4):
        ds.verify_episode(i)
    # the index can be read back neither: nothing is removed, and the error says why
    read = w._fs.read_bytes

    def unreadable(file, *args):
        if file.endswith("/manifest.json") and fired:
            raise ObjectStoreConnectionError(f"{file}: connection reset")
        return read(file, *args)

    fired: list[int] = []

    def landed_then_gone(file, data):
        put(file, data)
        if file.endswith("/manifest.json"):
            fired.append(1)
            raise ObjectStoreConnectionError(f"{file}: read timeout after the upload")

    w._fs.write_atomic = landed_then_gone  # type: ignore[method-assign]
    w._fs.read_bytes = unreadable  # type: ignore[method-assign]
    with pytest.raises(ObjectStoreConnectionError) as info:
        w.add_encoded(enc, metadata={"i": 4})
    assert "whether this commit landed is unknown; nothing it wrote was removed" in "".join(
        info.value.__notes__)
    ds = Dataset(url)
    assert len(ds) == 5 and ds.episode(4).metadata == {"i": 4}
    for i in range(5):
        ds.verify_episode(i)
    # Ctrl-C once the index landed: the interruption stands, the commit too
    w._fs.read_bytes = read  # type: ignore[method-assign]

    def landed_then_interrupted(file, data):
        put(file, data)
        if file.endswith("/manifest.json"):
            raise KeyboardInterrupt

    w._fs.write_atomic = landed_then_interrupted  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        w.add_encoded(enc, metadata={"i": 5})
    ds = Dataset(url)
    assert len(ds) == 6 and ds.episode(5).metadata == {"i": 5}
    ds.verify_episode(5)
