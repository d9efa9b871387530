"""The mmap cache's disk budget: ``cache_limit``, LRU eviction of whole decoded episodes
shared by every process using the cache directory (storages/disk_budget.py)."""

from __future__ import annotations

import fcntl
import os
import re
import threading

import numpy as np
import pytest
import torch
from fixtures_storage import as_float32
from torchrl.data import TensorDictReplayBuffer

from knonik_torchrl.format import Dataset, DatasetWriter
from knonik_torchrl.loaders import make_dataloader
from knonik_torchrl.samplers import KnonikWindowSampler
from knonik_torchrl.storages import KnonikStorage
from knonik_torchrl.storages.backends import CacheWarning
from knonik_torchrl.storages.disk_budget import (
    LOCK_FILE,
    DiskBudget,
    DiskEntry,
    choose_evictions,
    scan,
)
from knonik_torchrl.storages.sizes import parse_size

EPISODES, LENGTH = 12, 16
KEYS = ("obs/agentview_rgb", "obs/eye_in_hand_rgb", "actions", "obs/joint_states")


# --------------------------------------------------------------------- sizes
@pytest.mark.parametrize(
    "value, nbytes",
    [(4096, 4096), (np.int64(7), 7), ("20GB", 20 * 10**9), ("512MiB", 512 * 2**20),
     ("1.5 kib", 1536), ("3e3", 3000), ("12b", 12), (" 2 TB ", 2 * 10**12), ("7gib", 7 * 2**30)],
    ids=["int", "numpy", "GB", "MiB", "decimal-space", "exponent", "B", "padded", "lower"],
)
def test_sizes_parse_like_users_write_them(value, nbytes):
    assert parse_size(value, name="cache_limit") == nbytes


@pytest.mark.parametrize("value", ["20XB", "", "-5GB", "GB", 0, "0.1", True, 1.5, "20 G B"],
                         ids=["unit", "empty", "negative", "no-number", "zero", "below-1",
                              "bool", "float", "split-unit"])
def test_a_bad_size_names_the_option_and_the_forms(value):
    with pytest.raises(ValueError, match=re.escape(
        f"cache_limit={value!r} is not a byte size: give an int of bytes (>= 1) or a string "
        "such as '20GB', '512MiB' or '1.5TB' (KB, MB, GB, TB, PB: powers of 1000; KiB, MiB, "
        "GiB, TiB, PiB: powers of 1024)."
    )):
        parse_size(value, name="cache_limit")


# -------------------------------------------------------------- the pure rule
def test_eviction_takes_the_least_recently_used_and_never_an_entry_being_written():
    entries = [DiskEntry("old", 30, 1), DiskEntry("new", 30, 9), DiskEntry("mid", 30, 5),
               DiskEntry("busy", 5, 0, reserved=30, writing=True)]
    assert entries[3].held == 30  # a write counts what it reserved
    assert choose_evictions(entries, limit=100, need=30) == ["old", "mid"]
    assert choose_evictions(entries, limit=100, need=30, keep={"old"}) == ["mid", "new"]
    assert choose_evictions(entries, limit=130) == []
    # nothing else to evict: the limit stays exceeded, the write still proceeds
    assert choose_evictions(entries, limit=10, need=30) == ["old", "mid", "new"]


def write_file(path, nbytes):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(b"x" * nbytes)


def test_a_live_writer_is_protected_a_crashed_one_cleaned_up(tmp_path):
    root = str(tmp_path)
    for name in "abc":
        write_file(os.path.join(root, name, "k.knkc"), 100)
    # "b", the least recently used, is being written by another process (a marker it
    # holds locked); "c" has a marker nobody holds (its writer died)
    live = os.path.join(root, "b", ".writing-1-x")
    with open(live, "w") as f:
        f.write("50 100")
    holder = os.open(live, os.O_RDONLY)
    fcntl.flock(holder, fcntl.LOCK_EX)
    write_file(os.path.join(root, "c", ".writing-2-y"), 3)
    write_file(os.path.join(root, ".evicting-zz", "k.knkc"), 100)  # a remover that died
    for name, age in [("a", 3), ("b", 1), ("c", 2)]:  # access times: b, c, a
        os.utime(os.path.join(root, name), ns=(age * 10**9, age * 10**9))
    try:
        found = {e.name: e for e in scan(root)}
        assert sorted(found) == ["a", "b", "c"] and found["b"].writing
        assert found["b"].held == 150 and not found["c"].writing
        assert sorted(os.listdir(os.path.join(root, "c"))) == ["k.knkc"]  # stale marker gone
        assert found["c"].accessed_ns == os.stat(os.path.join(root, "c")).st_mtime_ns == 2e9
        assert not os.path.exists(os.path.join(root, ".evicting-zz"))
        budget = DiskBudget(root, limit=350)
        with budget.writing("d", 100) as directory:  # 150 + 100 + 100 + 100 > 350
            assert directory == os.path.join(root, "d") and os.path.isdir(directory)
            assert not os.path.exists(os.path.join(root, "c"))  # LRU among those not written
            assert os.path.exists(os.path.join(root, "a"))  # room made: the rest stays
            assert os.path.exists(os.path.join(root, "b"))  # being written: kept
            write_file(os.path.join(directory, "k.knkc"), 100)
        assert budget.evictions == 1 and sorted(os.listdir(os.path.join(root, "d"))) == ["k.knkc"]
    finally:
        os.close(holder)
    assert os.path.exists(os.path.join(root, LOCK_FILE))


# ------------------------------------------------------------------ the bar
@pytest.fixture(scope="module")
def twelve(tmp_path_factory, episode_factory):
    """12 episodes of 16 steps (24x24 cameras) and their decoded arrays."""
    path = tmp_path_factory.mktemp("limit") / "ds"
    with DatasetWriter(path, preset="lossless-fast") as writer:
        for i in range(EPISODES):
            writer.add_episode(episode_factory(LENGTH, size=24, seed=100 + i),
                               metadata={"task_id": 0})
    ds = Dataset(path)
    return str(path), [ds.read_episode(i, keys=list(KEYS)) for i in range(EPISODES)]


def dir_bytes(root) -> int:
    """Apparent size of every file under ``root`` (files vanishing meanwhile skipped)."""
    total = 0
    for folder, _, files in os.walk(root):
        for name in files:
            try:
                total += os.lstat(os.path.join(folder, name)).st_size
            except FileNotFoundError:
                pass
    return total


class DiskMonitor:
    """Polls the size of a cache directory in a thread while sampling runs."""

    def __init__(self, root):
        self.root, self.peak, self.polls = root, 0, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, dir_bytes(self.root))
            self.polls += 1
            self._stop.wait(0.002)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, dir_bytes(self.root))


def episode_bytes(path, cache_dir) -> int:
    """Bytes one decoded episode's entries take on disk."""
    storage = KnonikStorage(path, cache_dir=cache_dir, keys=list(KEYS))
    storage.cache.get(0)
    storage.close()
    return dir_bytes(cache_dir)


def check_frames(batch, decoded):
    episodes, steps, mask = batch["episode"], batch["step"], batch["mask"]
    assert mask.any()
    for key in KEYS:
        values = batch[tuple(key.split("/"))]
        for b, t in zip(*torch.nonzero(mask, as_tuple=True), strict=True):
            want = as_float32(decoded[int(episodes[b, t])][key][int(steps[b, t])])
            assert np.array_equal(values[b, t].numpy(), want)


def test_cache_limit_of_three_episodes_holds_over_150_batches(twelve, tmp_path):
    path, decoded = twelve
    one = episode_bytes(path, str(tmp_path / "probe"))
    limit = 3 * one
    cache_dir = str(tmp_path / "cache")
    storage = KnonikStorage(path, cache="mmap", cache_dir=cache_dir, cache_limit=limit,
                            max_active_episodes=2, keys=list(KEYS))
    assert storage.cache_limit == limit
    rb = TensorDictReplayBuffer(storage=storage, sampler=KnonikWindowSampler(4, seed=0),
                                batch_size=16)
    seen, peak_after_batch = set(), 0
    with DiskMonitor(cache_dir) as monitor:
        for _ in range(150):
            batch = rb.sample()
            check_frames(batch, decoded)
            seen.update(int(e) for e in batch["episode"].unique())
            peak_after_batch = max(peak_after_batch, dir_bytes(cache_dir))
        storage.cache.wait()
    assert seen == set(range(EPISODES))
    assert monitor.polls >= 150
    assert max(monitor.peak, peak_after_batch) <= limit + one
    assert monitor.peak > 2 * one  # it filled up to the limit...
    disk = storage.cache.backend.disk
    assert disk.evictions >= EPISODES - 3  # ...and evicted to stay there
    assert len([e for e in scan(cache_dir) if e.nbytes]) <= 3
    storage.close()


def test_two_processes_sharing_a_limited_cache_directory(twelve, tmp_path):
    path, decoded = twelve
    one = episode_bytes(path, str(tmp_path / "probe"))
    limit = 3 * one
    cache_dir = str(tmp_path / "cache")
    loader = make_dataloader(path, batch_size=8, seq_len=4, num_workers=2, seed=1,
                             cache="mmap", cache_dir=cache_dir, cache_limit=f"{limit}B",
                             max_active_episodes=2, keys=list(KEYS), num_batches=150,
                             multiprocessing_context="fork")  # spawn would import torch twice
    batches = iter(loader)  # the workers start here, before the monitor's thread
    seen, count = set(), 0
    with DiskMonitor(cache_dir) as monitor:
        for batch in batches:
            check_frames(batch, decoded)
            seen.update(int(e) for e in batch["episode"].unique())
            count += 1
    del batches, loader
    assert count == 150 and seen == set(range(EPISODES))
    assert monitor.polls >= 150 and monitor.peak <= limit + one
    assert len([e for e in scan(cache_dir) if e.nbytes]) <= 3


# ------------------------------------------------------------ options, CLI
def test_cache_limit_errors(twelve):
    path, _ = twelve
    with pytest.raises(ValueError, match=re.escape(
        "cache_limit='1GB' bounds the files of an mmap cache, and cache='ram' writes none: "
        "bound a ram cache with max_active_episodes (and its compressed tier with "
        "tier_limit), or use cache='mmap'."
    )):
        KnonikStorage(path, cache="ram", cache_limit="1GB")
    with pytest.raises(ValueError, match=re.escape("cache_limit='1 GBB' is not a byte size")):
        KnonikStorage(path, cache_limit="1 GBB")


def test_a_limit_without_a_cap_warns_that_mappings_keep_the_disk(twelve, tmp_path):
    path, _ = twelve
    storage = KnonikStorage(path, cache_dir=str(tmp_path), cache_limit=1000, keys=list(KEYS))
    with pytest.warns(CacheWarning, match=re.escape(
        "cache_limit=1000 bytes bounds the cache directory, but without max_active_episodes "
        "this process keeps every episode it reads mapped"
    )):
        assert storage.cache.capacity is None  # built on first use: the warning comes then
    storage.close()


def _fake_train(monkeypatch):
    """``knonik train`` stops before training; returns the loader kwargs it was given."""
    from knonik_torchrl import trainers
    from knonik_torchrl.errors import KnonikError

    seen = []

    def fake_train(config):
        seen.append(config.loader_kwargs)
        raise KnonikError("stop here")

    monkeypatch.setattr(trainers, "train", fake_train)
    return seen


def test_train_cli_passes_cache_and_tier_limits(tmp_path, monkeypatch, capsys):
    from knonik_torchrl.cli import main

    seen = _fake_train(monkeypatch)
    base = ["train", "--data", str(tmp_path), "--out", str(tmp_path / "run")]
    assert main([*base, "--cache", "mmap", "--cache-limit", "20GB"]) == 2
    assert main([*base, "--cache", "ram", "--max-active-episodes", "2",
                 "--tier-limit", "512MiB"]) == 2
    assert seen == [{"cache": "mmap", "cache_limit": 20 * 10**9},
                    {"cache": "ram", "max_active_episodes": 2, "tier_limit": 512 * 2**20}]
    with pytest.raises(SystemExit):
        main([*base, "--cache-limit", "lots"])
    assert "argument --cache-limit: --cache-limit='lots' is not a byte size" in (
        capsys.readouterr().err)


def test_train_cli_passes_without_replacement(tmp_path, monkeypatch):
    from knonik_torchrl.cli import main

    seen = _fake_train(monkeypatch)
    base = ["train", "--data", str(tmp_path), "--out", str(tmp_path / "run")]
    assert main([*base, "--without-replacement"]) == 2
    assert main(base) == 2
    assert seen == [{"without_replacement": True}, {}]


def test_a_cache_left_over_the_limit_is_trimmed_when_opened(twelve, tmp_path):
    """A process that found every episode on disk never wrote, so it never evicted: a
    directory an earlier unlimited run filled stayed over the new limit for good."""
    path, _ = twelve
    cache = tmp_path / "cache"
    full = KnonikStorage(path, cache="mmap", cache_dir=cache, keys=list(KEYS))
    try:
        full[torch.arange(len(full))]  # every episode decoded and cached, no limit
    finally:
        full.close()
    before = DiskBudget(str(cache), None).usage()
    limit = before // 4
    capped = KnonikStorage(path, cache="mmap", cache_dir=cache, keys=list(KEYS),
                           cache_limit=limit, max_active_episodes=2)
    try:
        capped[torch.arange(3)]  # one episode, found on disk: nothing is written
        assert DiskBudget(str(cache), None).usage() <= limit
    finally:
        capped.close()
