"""EpisodeCache: LRU cap, background prefetch, mmap files shared across instances."""

from __future__ import annotations

import os
import re
import threading

import numpy as np
import pytest

from knonik_torchrl.storages import EpisodeCache, default_cache_dir


class Source:
    """Counts decodes; episode ``e`` holds ``e`` in every element."""

    def __init__(self):
        self.calls: list[tuple[int, tuple[str, ...]]] = []
        self.lock = threading.Lock()

    def decode(self, episode, keys):
        with self.lock:
            self.calls.append((episode, tuple(keys)))
        return {k: np.full((4, 3), episode, dtype=np.float64) for k in keys}

    @staticmethod
    def token(episode):
        return f"tok{episode}"


def make(mode, tmp_path, **kw):
    src = Source()
    cache = EpisodeCache(
        src.decode, src.token, ["a", "obs/b"], mode=mode, cache_dir=str(tmp_path), **kw
    )
    return src, cache


@pytest.mark.parametrize("mode", ["ram", "mmap"])
def test_lru_cap_holds(mode, tmp_path):
    src, cache = make(mode, tmp_path, capacity=2)
    for e in [0, 1, 0, 2, 3]:
        assert cache.get(e)["a"][0, 0] == e
    assert cache.resident() == [2, 3]
    cache.get(0)
    assert cache.resident() == [3, 0]
    assert len(cache) == 2
    cache.close()


@pytest.mark.parametrize("mode", ["ram", "mmap"])
def test_prefetch_decodes_in_background_within_the_cap(mode, tmp_path):
    src, cache = make(mode, tmp_path, capacity=3, num_workers=2)
    cache.prefetch([5, 6, 7, 8, 9])  # only the first 3 are considered
    cache.wait()
    assert sorted(cache.resident()) == [5, 6, 7]
    cache.prefetch([7, 8])  # 7 is kept; 5, least recently used, goes to make room for 8
    cache.wait()
    assert sorted(cache.resident()) == [6, 7, 8]
    got = cache.get_many([1, 2])
    assert sorted(got) == [1, 2] and got[2]["obs/b"][0, 0] == 2
    cache.close()


@pytest.mark.parametrize("mode", ["ram", "mmap"])
def test_capped_cache_decodes_on_every_worker_at_once(mode, tmp_path):
    # Two decodes meet at a barrier: they pass only if both run at the same time.
    barrier = threading.Barrier(2, timeout=10)
    peak = {"resident+pending": 0}
    holder: dict[str, EpisodeCache] = {}

    def decode(episode, keys):
        c = holder["cache"]
        peak["resident+pending"] = max(peak["resident+pending"], len(c) + len(c.pending()))
        if episode < 2:
            barrier.wait()
        return {k: np.full((4, 3), episode, dtype=np.float64) for k in keys}

    cache = EpisodeCache(
        decode, Source.token, ["a"], mode=mode, cache_dir=str(tmp_path), capacity=3,
        num_workers=2,
    )
    holder["cache"] = cache
    cache.prefetch([0, 1, 2, 3])
    cache.wait()
    assert sorted(cache.resident()) == [0, 1, 2]
    assert peak["resident+pending"] <= 3  # the cap counts decodes in flight
    cache.close()


@pytest.mark.parametrize("mode", ["ram", "mmap"])
def test_byte_cap_counts_long_episodes_and_decodes_in_flight(mode, tmp_path):
    # Episode e holds e rows of 8 float64 per key (2 keys): 128 * e bytes decoded.
    def rows(episode):
        return 128 * episode

    peak = {"held": 0}
    holder: dict[str, EpisodeCache] = {}

    def decode(episode, keys):
        peak["held"] = max(peak["held"], holder["cache"].held_bytes())
        return {k: np.full((episode, 8), episode, dtype=np.float64) for k in keys}

    cache = EpisodeCache(
        decode, Source.token, ["a", "b"], mode=mode, cache_dir=str(tmp_path), capacity=4,
        capacity_bytes=128 * 10, nbytes=rows, num_workers=2,
    )
    holder["cache"] = cache
    cache.prefetch([2, 3, 4, 6])  # 2 + 3 + 4 fit in 10 rows' budget; 6 must wait
    cache.wait()
    assert sorted(cache.resident()) == [2, 3, 4]
    cache.prefetch([6, 2])  # 6 evicts the least recently used episodes not hinted
    cache.wait()
    assert sorted(cache.resident()) == [2, 6]
    cache.prefetch([])  # drop the hint: the hinted episodes are never evicted for a read
    for episode in [5, 1, 7, 3, 2, 8]:
        cache.get_many([episode])
        assert cache.held_bytes() <= 128 * 10
    assert peak["held"] <= 128 * 10  # never over, decodes in flight included
    big = cache.get(12)  # larger than the whole budget: still served, alone
    assert big["a"].shape == (12, 8) and cache.resident() == [12]
    cache.close()


@pytest.mark.parametrize("spare, parallel", [(0, 1), (300, 2)], ids=["serial", "parallel"])
def test_byte_cap_counts_the_workspace_of_each_decode_in_flight(tmp_path, spare, parallel):
    # An episode decodes to 256 bytes and holds 300 more while in flight. With room for
    # three resident plus one workspace, decodes run one at a time (two in flight would
    # hold 2 * 556 bytes); with 300 bytes more, two run at once.
    budget = 3 * 256 + 300 + spare
    running, peak = [0], {"running": 0, "held": 0}
    lock = threading.Lock()
    holder: dict[str, EpisodeCache] = {}

    def decode(episode, keys):
        with lock:
            running[0] += 1
            peak["running"] = max(peak["running"], running[0])
        peak["held"] = max(peak["held"], holder["cache"].held_bytes())
        threading.Event().wait(0.05)
        with lock:
            running[0] -= 1
        return {"a": np.full((4, 8), episode, dtype=np.float64)}

    cache = EpisodeCache(
        decode, Source.token, ["a"], mode="ram", capacity_bytes=budget,
        nbytes=lambda e: 256, workspace=lambda e: 300, num_workers=3,
    )
    holder["cache"] = cache
    cache.prefetch([0, 1, 2])
    cache.wait()
    assert sorted(cache.resident()) == [0, 1, 2]
    assert peak["running"] == parallel
    assert peak["held"] <= budget
    assert cache.held_bytes() == 3 * 256  # resident episodes count their output only
    cache.close()


def test_byte_cap_needs_a_size_function(tmp_path):
    with pytest.raises(
        ValueError,
        match=re.escape("capacity_bytes=100 needs to be >= 1 and an nbytes(episode) function"),
    ):
        make("ram", tmp_path, capacity_bytes=100)


def test_mmap_files_are_reused_across_instances(tmp_path):
    src, cache = make("mmap", tmp_path, transform=lambda k, a: a.astype(np.float32), suffix=".f32")
    first = cache.get(4)
    assert isinstance(first["a"].base.base, memoryview) and first["a"].dtype == np.float32  # mapped
    assert not first["a"].flags.writeable
    files = sorted(os.listdir(tmp_path / "tok4"))
    assert files == ["a.f32.knkc", "obs%2Fb.f32.knkc"]
    src2, cache2 = make(
        "mmap", tmp_path, transform=lambda k, a: a.astype(np.float32), suffix=".f32"
    )
    assert np.array_equal(cache2.get(4)["obs/b"], first["obs/b"])
    assert src2.calls == [] and cache2.decodes == 0  # mapped, not decoded
    # a partial entry (one key missing) decodes only that key
    os.remove(tmp_path / "tok4" / "a.f32.knkc")
    src3, cache3 = make(
        "mmap", tmp_path, transform=lambda k, a: a.astype(np.float32), suffix=".f32"
    )
    cache3.get(4)
    assert src3.calls == [(4, ("a",))]


def test_ram_cache_never_writes_files(tmp_path):
    _, cache = make("ram", tmp_path)
    cache.get(1)
    assert os.listdir(tmp_path) == []


def test_errors_and_defaults(tmp_path, monkeypatch):
    with pytest.raises(
        ValueError, match=re.escape("cache='disk' is not a cache mode; use one of ('ram', 'mmap').")
    ):
        make("disk", tmp_path)
    with pytest.raises(
        ValueError, match=re.escape("max_active_episodes must be an int >= 1 or None, got 0.")
    ):
        make("ram", tmp_path, capacity=0)
    monkeypatch.setenv("KNONIK_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == str(tmp_path / "c")
    monkeypatch.delenv("KNONIK_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == os.path.join(str(tmp_path), "knonik", "decoded")


def test_decode_errors_propagate(tmp_path):
    def broken(episode, keys):
        raise RuntimeError(f"cannot decode {episode}")

    cache = EpisodeCache(broken, str, ["a"], mode="ram")
    cache.prefetch([3])
    with pytest.raises(RuntimeError, match="cannot decode 3"):
        cache.get(3)
    with pytest.raises(RuntimeError, match="cannot decode 4"):
        cache.get(4)
    assert cache.resident() == [] and cache.pending() == []


def test_wait_raises_background_decode_errors_once(tmp_path):
    def decode(episode, keys):
        if episode == 3:
            raise RuntimeError(f"cannot decode {episode}")
        return {k: np.full((4, 3), episode, dtype=np.float64) for k in keys}

    cache = EpisodeCache(decode, str, ["a"], mode="ram", capacity=4, num_workers=2)
    cache.prefetch([1, 3, 2])  # all three fit: all start
    with pytest.raises(RuntimeError, match=re.escape("cannot decode 3")):
        cache.wait()
    cache.wait()  # reported once
    assert sorted(cache.resident()) == [1, 2] and cache.pending() == []
    cache.prefetch([3])
    with pytest.raises(RuntimeError, match=re.escape("cannot decode 3")):
        cache.get(3)  # the reader of the episode gets its error...
    cache.wait()  # ...and wait() does not report it again
    cache.prefetch([3])
    cache.clear()  # an error nobody read goes with the episodes clear() drops
    cache.wait()
    cache.close()


def test_a_capped_cache_sets_no_process_wide_malloc_option(tmp_path, monkeypatch):
    from knonik_torchrl.storages import memory

    calls = []

    class Libc:  # glibc's two entry points, recorded
        def mallopt(self, param, value):
            calls.append((param, value))
            return 1

        def malloc_trim(self, pad):
            return 0

    monkeypatch.setattr(memory, "_LIBC", Libc())
    monkeypatch.setattr(memory, "_APPLIED", False)
    _, cache = make("ram", tmp_path, capacity=1)
    cache.get(0), cache.get(1)
    cache.close()
    assert calls == []  # the cache's constructor and decodes leave malloc alone
    assert memory.release_freed_memory_to_os() and memory.release_freed_memory_to_os()
    assert calls == [(-3, memory.MMAP_THRESHOLD)]  # applied once: idempotent


def test_a_budget_or_its_parts_not_both(tmp_path):
    from knonik_torchrl.storages import ResidencyBudget

    src, cache = make("ram", tmp_path, budget=ResidencyBudget(capacity=1))
    cache.get(0), cache.get(1)
    assert cache.resident() == [1] and cache.capacity == 1
    cache.budget = ResidencyBudget(capacity=2)  # applies from the next decision on
    cache.get(2)
    assert cache.resident() == [1, 2]
    cache.close()
    with pytest.raises(ValueError, match=re.escape(
        "EpisodeCache: pass either budget= or ['capacity'], not both"
    )):
        make("ram", tmp_path, budget=ResidencyBudget(capacity=1), capacity=1)


def test_a_cache_limit_evicts_the_episode_no_cache_mapped_for_longest(tmp_path):
    # Two caches on one directory stand for two processes: the lock file and the access
    # times (directory mtimes) are shared through the file system.
    shared = tmp_path / "shared"

    def files():
        return sorted(p for p in os.listdir(shared) if not p.startswith("."))

    _, probe = make("mmap", tmp_path / "probe")
    probe.get(0)
    one = sum(f.stat().st_size for f in (tmp_path / "probe" / "tok0").iterdir())
    _, first = make("mmap", shared, cache_limit=2 * one)
    _, second = make("mmap", shared, cache_limit=2 * one)
    early = first.get(0)
    first.get(1)
    assert files() == ["tok0", "tok1"]
    os.utime(shared / "tok0", ns=(1, 1))  # make the order unambiguous: 0 is older
    second.get(1)  # mapped by the other cache: 1 is now the most recently used
    assert second.decodes == 0
    second.get(2)  # needs room: 0 goes, the episode no cache mapped for longest
    assert files() == ["tok1", "tok2"] and second.backend.disk.evictions == 1
    assert early["a"][0, 0] == 0 and early["obs/b"].sum() == 0  # still mapped: still read
    first.clear()
    assert first.get(0)["a"][0, 0] == 0 and first.decodes == 3  # decoded again
    assert files() == ["tok0", "tok2"]  # and 1, least recently used then, made room
    for cache in (probe, first, second):
        cache.close()
