"""The compressed second tier of a capped ram cache (storages/tier.py)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from fixtures_storage import LENGTHS, as_float32, dataset_path, decoded  # noqa: F401
from torchrl.data import TensorDictReplayBuffer

from knonik_torchrl.samplers import KnonikWindowSampler
from knonik_torchrl.storages import EpisodeCache, KnonikStorage
from knonik_torchrl.storages import tier as tier_module
from knonik_torchrl.storages.tier import CompressedTier

ARRAYS = {
    "cam": ((40, 12, 12, 3), np.uint8),
    "float": ((40, 7), np.float32),
    "f64": ((40, 2, 3), np.float64),
    "int16": ((40,), np.int16),
    "empty": ((0, 5), np.float32),
    "bool": ((40, 1), np.bool_),
}


def random_arrays(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for key, (shape, dtype) in ARRAYS.items():
        if dtype == np.bool_:
            out[key] = rng.random(shape) < 0.5
        elif np.dtype(dtype).kind == "f":
            out[key] = rng.standard_normal(shape).astype(dtype)
        else:
            out[key] = rng.integers(0, 200, shape).astype(dtype)
    return out


@pytest.mark.parametrize("chunk_bytes", [1, 300, 1 << 20], ids=["1-step", "few-steps", "whole"])
def test_the_tier_gives_back_every_array_bit_exact(chunk_bytes):
    tier = CompressedTier(10 << 20, chunk_bytes=chunk_bytes)
    arrays = random_arrays(0)
    assert tier.put(7, arrays)
    back = tier.get(7)
    assert back is not None and set(back) == set(arrays)
    for key, array in arrays.items():
        assert back[key].dtype == array.dtype and back[key].shape == array.shape
        assert np.array_equal(back[key], array)
        assert back[key].flags.writeable and back[key].flags.c_contiguous
    stats = tier.stats()
    assert stats.episodes == 1 and stats.hits == 1 and stats.misses == 0
    assert stats.raw_nbytes == sum(a.nbytes for a in arrays.values())
    assert 0 < stats.nbytes == tier.nbytes


def test_chunks_of_several_frames_compress_repeated_content():
    frames = np.tile(np.random.default_rng(1).integers(0, 255, (1, 16, 16, 3), np.uint8),
                     (64, 1, 1, 1))
    per_frame, chunked = CompressedTier(1 << 30, chunk_bytes=1), CompressedTier(1 << 30)
    per_frame.put(0, {"cam": frames})
    chunked.put(0, {"cam": frames})
    assert chunked.nbytes * 10 < per_frame.nbytes  # zstd sees the repeats across frames


def test_the_tier_keeps_its_first_episodes_and_compresses_a_refused_one_once(monkeypatch):
    packs = []
    original = tier_module._pack

    def counting(array, chunk_bytes):
        packs.append(array.shape)
        return original(array, chunk_bytes)

    monkeypatch.setattr(tier_module, "_pack", counting)
    noise = {e: {"a": np.random.default_rng(e).integers(0, 255, 1000, np.uint8)} for e in range(4)}
    tier = CompressedTier(2500)  # random bytes do not compress: room for two episodes
    assert [tier.put(e, noise[e]) for e in range(4)] == [True, True, False, False]
    assert tier.get(0) is not None and tier.get(2) is None and 1 in tier and 3 not in tier
    calls = len(packs)
    assert tier.put(2, noise[2]) is False and tier.put(0, noise[0]) is True
    assert len(packs) == calls  # neither compressed again
    tier.discard(0)
    assert 0 not in tier and tier.put(5, noise[0])  # the room discarded takes a new episode
    assert tier.put(2, noise[2]) is False and tier.stats().refused == 2  # 2 and 3 stay out
    tier.clear()
    assert len(tier) == 0 and tier.nbytes == 0


def test_tier_limits_must_be_positive():
    with pytest.raises(ValueError, match=re.escape(
        "CompressedTier: limit and chunk_bytes must be >= 1 byte, got 0 and 1048576."
    )):
        CompressedTier(0)


class Source:
    """Counts decodes; episode ``e`` holds ``e`` in every element."""

    def __init__(self):
        self.calls = []

    def decode(self, episode, keys):
        self.calls.append(episode)
        return {k: np.full((30, 4, 4, 3), episode, dtype=np.uint8) for k in keys}


def test_an_episode_evicted_from_a_capped_ram_cache_comes_back_from_the_tier():
    src = Source()
    cache = EpisodeCache(src.decode, str, ["a", "b"], mode="ram", capacity=1,
                         tier_limit="1MB")
    for episode in [0, 1, 2, 0, 1, 2, 0]:
        assert cache.get(episode)["b"][5, 1, 2, 0] == episode
        assert cache.resident() == [episode]  # the cap still holds one decoded episode
    assert src.calls == [0, 1, 2]  # each decoded once, then rebuilt from the tier
    assert cache.decodes == 3 and cache.loads == 7
    assert cache.tier is not None and cache.tier.stats().hits == 4
    cache.close()
    assert len(cache.tier) == 0  # close() lets the tier's memory go


def test_without_a_tier_each_visit_decodes_again():
    src = Source()
    cache = EpisodeCache(src.decode, str, ["a"], mode="ram", capacity=1)
    for episode in [0, 1, 0, 1]:
        cache.get(episode)
    assert src.calls == [0, 1, 0, 1] and cache.tier is None
    cache.close()


def sample(storage, batches):
    rb = TensorDictReplayBuffer(
        storage=storage, sampler=KnonikWindowSampler(4, seed=3), batch_size=8
    )
    return [rb.sample() for _ in range(batches)]


def test_a_capped_ram_storage_with_a_tier_samples_the_same_right_frames(
    dataset_path, decoded  # noqa: F811
):
    plain = KnonikStorage(dataset_path, cache="ram", max_active_episodes=2)
    tiered = KnonikStorage(dataset_path, cache="ram", max_active_episodes=2, tier_limit="64MB")
    assert tiered.tier_limit == 64_000_000
    # the tier changes what an eviction costs, not the pool: same budget, same batches
    assert (tiered.max_active_episodes, tiered.max_active_bytes) == (
        plain.max_active_episodes, plain.max_active_bytes)
    got, want = sample(tiered, 30), sample(plain, 30)
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a["episode"], b["episode"]) and torch.equal(a["step"], b["step"])
    for batch in got:
        episodes, steps, mask = batch["episode"], batch["step"], batch["mask"]
        for key in ("obs/agentview_rgb", "obs/joint_states", "actions"):
            values = batch[tuple(key.split("/"))]
            for b, t in zip(*torch.nonzero(mask, as_tuple=True), strict=True):
                expected = as_float32(decoded[int(episodes[b, t])][key][int(steps[b, t])])
                assert np.array_equal(values[b, t].numpy(), expected)
    seen = len({int(e) for batch in got for e in batch["episode"].unique()})
    assert seen == len(LENGTHS)
    assert tiered.cache.decodes == len(LENGTHS)  # each episode decoded once
    assert plain.cache.decodes > len(LENGTHS)  # without the tier, revisits decode again
    stats = tiered.cache.tier.stats()
    assert stats.episodes == len(LENGTHS) and stats.hits == tiered.cache.loads - len(LENGTHS)
    plain.close()
    tiered.close()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"cache": "mmap", "tier_limit": "1GB"},
         "tier_limit='1GB' sizes the compressed tier of a ram cache; an mmap cache maps "
         "evicted episodes from its files instead (bound them with cache_limit): use "
         "cache='ram' with tier_limit, or drop tier_limit."),
        ({"cache": "ram", "tier_limit": "lots"},
         "tier_limit='lots' is not a byte size: give an int of bytes (>= 1) or a string "
         "such as '20GB', '512MiB' or '1.5TB'"),
    ],
    ids=["mmap", "not-a-size"],
)
def test_tier_limit_errors(dataset_path, kwargs, message):  # noqa: F811
    with pytest.raises(ValueError, match=re.escape(message)):
        KnonikStorage(dataset_path, **kwargs)
