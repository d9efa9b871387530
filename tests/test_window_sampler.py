"""KnonikWindowSampler: geometry, padding, order, determinism, resume, rank split.

Everything here goes through the sampler's public API and its ``state_dict()``; the
order classes and the warm-up schedule have their own tests in test_sampler_orders.py.
"""

from __future__ import annotations

import re
from collections import Counter

import numpy as np
import pytest
import torch
from fixtures_storage import LENGTHS as STORED_LENGTHS
from fixtures_storage import dataset_path  # noqa: F401

from knonik_torchrl.samplers import KnonikWindowSampler, RankShard, WindowIndex, window_counts


class FakeStorage:
    """All a sampler may see of a storage: lengths, len(), prefetch() and a budget."""

    def __init__(self, lengths, max_active_episodes=None):
        from knonik_torchrl.storages import ResidencyBudget

        self.episode_lengths = np.asarray(lengths, dtype=np.int64)
        self.budget = ResidencyBudget.mean_sized(
            max_active_episodes, self.episode_lengths, 1,
            nbytes=lambda e: int(self.episode_lengths[e]))
        self.prefetched: list[list[int]] = []

    def __len__(self):
        return int(self.episode_lengths.sum())

    def prefetch(self, ids):
        self.prefetched.append(list(ids))


LENGTHS = [12, 7, 20, 15, 9, 18, 3, 25]
STARTS = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])


def owner(step):
    return int(np.searchsorted(STARTS, step, side="right") - 1)


def robomimic_window(length, anchor, seq_len, frame_stack):
    """robomimic SequenceDataset.get_sequence_from_demo, pads on (the LIBERO setting)."""
    n = frame_stack - 1
    begin, end = max(0, anchor - n), min(length, anchor + seq_len)
    begin_pad, end_pad = max(0, n - anchor), max(0, anchor + seq_len - length)
    steps = [begin] * begin_pad + list(range(begin, end)) + [end - 1] * end_pad
    mask = [False] * begin_pad + [True] * (end - begin) + [False] * end_pad
    return steps, mask


def warming(sampler) -> bool:
    """Whether the sampler's warm-up is still running (from its state)."""
    return sampler.state_dict()["warmup_schedule"]["warming"]


def pool_entries(sampler) -> list[dict]:
    """The active pool's entries (``episode``, ``epoch``, ``share``, ``drawn``), from its state."""
    return sampler.state_dict()["pool"]["entries"]


MODES = {
    "uniform": {},
    "epoch": {"without_replacement": True},
    "ordered": {"shuffle": False},
    "pool": {"pool_size": 3},
}


@pytest.mark.parametrize("frame_stack", [1, 3], ids=["fs1", "fs3"])
def test_windows_match_robomimic_padding(frame_stack):
    storage = FakeStorage(LENGTHS)
    sampler = KnonikWindowSampler(10, seed=0, shuffle=False, frame_stack=frame_stack)
    total = sum(LENGTHS)
    index, info = sampler.sample(storage, total)
    assert index.shape == (total, frame_stack - 1 + 10) and info["mask"].dtype == torch.bool
    row = 0
    for ep, length in enumerate(LENGTHS):
        for anchor in range(length):  # every step anchors a window (pad_seq_length=True)
            steps, mask = robomimic_window(length, anchor, 10, frame_stack)
            assert index[row].tolist() == [STARTS[ep] + s for s in steps]
            assert info["mask"][row].tolist() == mask
            row += 1


def test_no_pad_windows_fit_inside_episodes():
    storage = FakeStorage(LENGTHS)
    sampler = KnonikWindowSampler(10, seed=1, pad=False)
    index, info = sampler.sample(storage, 500)
    assert bool(info["mask"].all())
    assert {owner(s) for s in index[:, 0].tolist()} <= {0, 2, 3, 5, 7}  # episodes >= 10 steps
    assert window_counts(np.array(LENGTHS), 10, pad=False).tolist() == [3, 0, 11, 6, 0, 9, 0, 16]


@pytest.mark.parametrize("mode", list(MODES), ids=list(MODES))
def test_windows_never_cross_episodes(mode):
    sampler = KnonikWindowSampler(6, seed=3, **MODES[mode])
    storage = FakeStorage(LENGTHS)
    for _ in range(20):
        index, info = sampler.sample(storage, 16)
        for row, mask in zip(index.tolist(), info["mask"].tolist(), strict=True):
            assert len({owner(s) for s in row}) == 1
            valid = [s for s, m in zip(row, mask, strict=True) if m]
            assert valid == list(range(valid[0], valid[0] + len(valid)))


def test_uniform_over_all_window_starts():
    storage = FakeStorage(LENGTHS)
    index, _ = KnonikWindowSampler(10, seed=0).sample(storage, 40_000)
    counts = Counter(index[:, 0].tolist())
    assert len(counts) == sum(LENGTHS)  # every step starts some window
    expected = 40_000 / sum(LENGTHS)
    assert max(counts.values()) < 1.5 * expected and min(counts.values()) > 0.5 * expected


@pytest.mark.parametrize("mode", ["epoch", "ordered"], ids=["epoch", "ordered"])
def test_epoch_yields_every_window_once(mode):
    storage = FakeStorage(LENGTHS)
    sampler = KnonikWindowSampler(10, seed=0, **MODES[mode])
    n = sum(LENGTHS)
    index, _ = sampler.sample(storage, n)
    assert sorted(index[:, 0].tolist()) == list(range(n))
    assert sampler.ran_out
    sampler.sample(storage, 1)
    assert not sampler.ran_out


def test_pool_holds_few_episodes_and_yields_each_window_once_per_pass():
    storage = FakeStorage(LENGTHS)
    sampler = KnonikWindowSampler(10, seed=5, pool_size=3, prefetch_depth=1)
    windows = [(owner(s), s) for s in sampler.sample(storage, 600)[0][:, 0].tolist()]
    pool_epochs = [entry["epoch"] for entry in pool_entries(sampler)]
    assert max(pool_epochs) >= 2  # several passes over the episodes happened
    # in any stretch of 16 draws, few distinct episodes (the pool, plus replacements)
    for i in range(0, 600 - 16, 16):
        assert len({e for e, _ in windows[i : i + 16]}) <= 3 + 2
    # each prefetch hint is the pool (<= 3) plus the next episode
    assert all(len(h) <= 4 for h in storage.prefetched)
    # after the staggered first pool, every window of an episode visit comes exactly once
    sampler2 = KnonikWindowSampler(10, seed=5, pool_size=1)
    starts = sampler2.sample(storage, 3 * sum(LENGTHS))[0][:, 0].tolist()
    later = Counter(starts[sum(LENGTHS) :])
    assert set(later.values()) <= {1, 2} and len(later) == sum(LENGTHS)


def test_pool_size_comes_from_the_storage_cap():
    storage = FakeStorage([10] * 8, max_active_episodes=4)
    sampler = KnonikWindowSampler(10, seed=0)
    sampler.sample(storage, 8)
    assert len(pool_entries(sampler)) == 3  # 4 - 1 episode decoded ahead
    assert all(len(h) <= 4 for h in storage.prefetched)


def test_capped_pool_holds_at_most_its_share_of_mean_length_steps():
    # The storage caps bytes at k mean-sized episodes, so the pool takes fewer long ones.
    lengths = [4, 4, 4, 40, 4, 36, 4, 4, 30, 4]
    storage = FakeStorage(lengths, max_active_episodes=4)
    sampler = KnonikWindowSampler(5, seed=3)
    budget = 3 * np.mean(lengths)  # (4 - 1 decoded ahead) mean-sized episodes
    sizes, seen = [], Counter()
    for _ in range(200):
        index, _ = sampler.sample(storage, 4)
        seen.update(np.searchsorted(np.cumsum(lengths), index[:, 0].numpy(), side="right"))
        pool = [lengths[entry["episode"]] for entry in pool_entries(sampler)]  # one rank
        assert len(pool) <= 3
        assert sum(pool) <= budget or len(pool) == 1, pool
        sizes.append(len(pool))
    assert min(sizes) < 3 <= max(sizes)  # long episodes left places empty, short ones filled
    # every episode still yields windows in proportion to its length
    share = np.array([seen[e] for e in range(len(lengths))]) / sum(seen.values())
    assert np.allclose(share, np.array(lengths) / sum(lengths), atol=0.03)


@pytest.mark.parametrize("mode", list(MODES), ids=list(MODES))
def test_deterministic_and_resumable(mode, tmp_path):
    storage = FakeStorage(LENGTHS)
    a = KnonikWindowSampler(10, seed=7, **MODES[mode])
    b = KnonikWindowSampler(10, seed=7, **MODES[mode])
    first = [a.sample(storage, 8)[0] for _ in range(5)]
    assert all(torch.equal(x, b.sample(storage, 8)[0]) for x in first)
    state = a.state_dict()
    a.dumps(tmp_path / "s")
    expected = [a.sample(storage, 8)[0] for _ in range(40)]
    for restored in (
        KnonikWindowSampler(10, seed=0, **MODES[mode]),
        KnonikWindowSampler(10, **MODES[mode]),
    ):
        restored.load_state_dict(state)
        assert all(torch.equal(x, restored.sample(storage, 8)[0]) for x in expected)
    loaded = KnonikWindowSampler(10, **MODES[mode])
    loaded.loads(tmp_path / "s")
    assert torch.equal(loaded.sample(storage, 8)[0], expected[0])
    other = KnonikWindowSampler(10, seed=8, **MODES[mode])
    if mode != "ordered":
        assert not torch.equal(other.sample(storage, 64)[0], first[0].repeat(8, 1))


@pytest.mark.parametrize("mode", list(MODES), ids=list(MODES))
def test_rank_split_is_disjoint_and_complete(mode):
    storage = FakeStorage(LENGTHS)
    seen = []
    for rank in range(3):
        sampler = KnonikWindowSampler(10, seed=2, rank=rank, world_size=3, **MODES[mode])
        index, _ = sampler.sample(storage, 400)
        seen.append({owner(s) for s in index[:, 0].tolist()})
    assert all(not (seen[i] & seen[j]) for i in range(3) for j in range(i + 1, 3))
    assert set().union(*seen) == set(range(len(LENGTHS)))


@pytest.mark.parametrize(
    "lengths, options, fix",
    [
        ([], {}, "the storage holds no episodes; add some, or check its episodes= and "
                 "quarantine filters."),
        ([], {"pad": False}, "the storage holds no episodes; add some"),
        ([12, 7], {"rank": 2, "world_size": 3},
         "the storage's 2 episode(s) do not reach this rank; use world_size <= 2 or add "
         "episodes."),
        ([0, 0], {}, "its episodes hold no steps; add non-empty episodes."),
        ([3, 4], {"pad": False, "frame_stack": 2},
         "use pad=True (every step then anchors a window) or a shorter seq_len or a smaller "
         "frame_stack."),
    ],
    ids=["empty", "empty-unpadded", "rank-without-episodes", "zero-length", "unpadded"],
)
def test_no_window_error_suggests_what_the_settings_allow(lengths, options, fix):
    sampler = KnonikWindowSampler(10, seed=0, **options)
    with pytest.raises(ValueError, match=re.escape(fix)) as info:
        sampler.sample(FakeStorage(lengths), 2)
    if sampler.pad:  # every step already anchors a window: padding is no remedy
        assert "pad=True" not in str(info.value).split(": ", 2)[-1]


def test_window_index_round_trip():
    wi = WindowIndex(np.array(LENGTHS), 10, frame_stack=2, pad=False)
    ids = np.arange(len(wi))
    episodes, anchors = wi.locate(ids)
    assert np.array_equal(wi.window_id(episodes, anchors), ids)
    steps, mask = wi.steps(episodes, anchors)
    assert mask.all() and steps.shape == (len(wi), 11)


def test_errors_are_explicit():
    with pytest.raises(ValueError, match=re.escape("seq_len and frame_stack must be >= 1")):
        KnonikWindowSampler(0)
    with pytest.raises(ValueError, match=re.escape("rank must be in [0, world_size), got rank=2")):
        KnonikWindowSampler(10, rank=2, world_size=2)
    for kwargs, named in (({"seq_len": 2.5}, "seq_len must be an int, got 2.5 (float)"),
                          ({"seq_len": True}, "seq_len must be an int, got True"),
                          ({"seq_len": 4, "frame_stack": 2.0}, "frame_stack must be an int"),
                          ({"seq_len": 4, "seed": 1.5}, "seed must be an int, got 1.5"),
                          ({"seq_len": 4, "pool_size": 3.5}, "pool_size must be an int")):
        with pytest.raises(TypeError, match=re.escape(named)):  # 2.5 was truncated to 2
            KnonikWindowSampler(**kwargs)
    with pytest.raises(ValueError, match=re.escape("prefetch_depth must be >= 0, got -1")):
        KnonikWindowSampler(4, prefetch_depth=-1)
    assert KnonikWindowSampler(np.int64(4), seed=np.uint32(3)).seq_len == 4  # numpy ints
    with pytest.raises(ValueError, match=re.escape("no window of seq_len=50")):
        KnonikWindowSampler(50, pad=False).sample(FakeStorage(LENGTHS), 2)
    with pytest.raises(
        ValueError, match=re.escape("(lengths [12, 7, 20, 15, 9, 18, 3, 25]): use pad=True (every")
    ):
        KnonikWindowSampler(50, pad=False).sample(FakeStorage(LENGTHS), 2)
    state = KnonikWindowSampler(10, seed=1).state_dict()
    with pytest.raises(
        ValueError, match=re.escape("saved with seq_len=10 but this sampler has seq_len=5")
    ):
        KnonikWindowSampler(5).load_state_dict(state)
    sampler = KnonikWindowSampler(10, seed=1)
    sampler.sample(FakeStorage(LENGTHS), 2)
    restored = KnonikWindowSampler(10)
    restored.load_state_dict(sampler.state_dict())
    with pytest.raises(
        ValueError, match=re.escape("saved for a storage of 8 episodes / 109 steps")
    ):
        restored.sample(FakeStorage(LENGTHS[:3]), 2)
    with pytest.raises(ValueError, match=re.escape("saved for a storage of 8 episodes")):
        restored.load_state_dict(sampler.state_dict())  # as many more episodes, other lengths
        restored.sample(FakeStorage([*LENGTHS[:-1], 99, 5]), 2)
    # grown by appends since the save (an online run resumed: loads, collect, sample)
    restored.load_state_dict(sampler.state_dict())
    grown = FakeStorage([*LENGTHS, 30])
    assert restored.sample_windows(grown, 4).size == 4


def test_picklable():
    import pickle

    sampler = KnonikWindowSampler(10, seed=4, pool_size=2)
    storage = FakeStorage(LENGTHS)
    sampler.sample(storage, 4)
    clone = pickle.loads(pickle.dumps(sampler))
    assert torch.equal(clone.sample(storage, 8)[0], sampler.sample(storage, 8)[0])


def plain(value) -> bool:
    """Only dicts (str keys), lists, ints, bools, floats, strings and None."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and plain(v) for k, v in value.items())
    if isinstance(value, list):
        return all(plain(v) for v in value)
    return value is None or type(value) in (int, bool, float, str)


@pytest.mark.parametrize("mode", [*MODES, "capped"], ids=[*MODES, "capped"])
def test_state_is_plain_data_and_resumes_from_a_weights_only_checkpoint(mode, tmp_path):
    storage = FakeStorage(MANY, max_active_episodes=3 if mode == "capped" else None)
    options = MODES.get(mode, {})
    sampler = KnonikWindowSampler(10, seed=9, **options)
    for _ in range(3):  # mid-warm-up: the epoch's taken positions, the pool, the schedule
        sampler.sample(storage, 8)
    state = sampler.state_dict()
    assert plain(state)
    torch.save({"sampler": state}, tmp_path / "ckpt.pt")
    loaded = torch.load(tmp_path / "ckpt.pt", weights_only=True)["sampler"]
    resumed = KnonikWindowSampler(10, **options)
    resumed.load_state_dict(loaded)
    for size in (8, 8, 30, 1, 64):
        assert torch.equal(resumed.sample(storage, size)[0], sampler.sample(storage, size)[0])
        assert resumed.ran_out == sampler.ran_out
    assert resumed.state_dict() == sampler.state_dict()


def test_a_state_saved_before_drop_last_and_pool_passes_existed_loads():
    storage = FakeStorage(MANY, max_active_episodes=3)
    sampler = KnonikWindowSampler(10, seed=9, without_replacement=True)
    sampler.sample(storage, 8)
    state = sampler.state_dict()
    assert state["drop_last"] is False and state["pool"]["pass_drawn"] == 8
    del state["drop_last"], state["pool"]["pass_drawn"], state["pool"]["ran_out"]
    resumed = KnonikWindowSampler(10, without_replacement=True)
    resumed.load_state_dict(state)  # a pass begins where it was saved
    assert resumed.state_dict()["pool"]["pass_drawn"] == 0
    assert torch.equal(resumed.sample(storage, 8)[0], sampler.sample(storage, 8)[0])
    with pytest.raises(ValueError, match=re.escape("saved with drop_last=False but this sampler")):
        KnonikWindowSampler(10, without_replacement=True, drop_last=True).load_state_dict(state)


def test_load_state_dict_refuses_a_state_of_another_layout():
    state = KnonikWindowSampler(10, seed=1).state_dict()
    del state["warmup_schedule"], state["order"]
    state.update(warming=True, batches=0, taken=[], cursor=0)  # the earlier flat layout
    with pytest.raises(
        ValueError,
        match=re.escape(
            "KnonikWindowSampler.load_state_dict: the state lacks ['order', "
            "'warmup_schedule']: it is not a state_dict() of this version of "
            "KnonikWindowSampler; resume from a checkpoint this version wrote, or start "
            "the sampler afresh."
        ),
    ):
        KnonikWindowSampler(10).load_state_dict(state)


def test_ranks_without_a_seed_agree_on_one():
    # each rank drawing its own seed would overlap the shards and unbalance the batches
    seeds = {KnonikWindowSampler(10, rank=r, world_size=3).seed for r in range(3)}
    assert seeds == {0}
    storage = FakeStorage(LENGTHS)
    shares = [KnonikWindowSampler(10, rank=r, world_size=3).sampleable_count(storage)
              for r in range(3)]
    assert sum(shares) == sum(LENGTHS)  # disjoint and complete
    assert KnonikWindowSampler(10, seed=5, rank=1, world_size=2).seed == 5


def test_sampleable_count_is_the_rank_share_of_windows():
    storage = FakeStorage(LENGTHS)
    assert KnonikWindowSampler(10).sampleable_count(storage) == sum(LENGTHS)
    assert KnonikWindowSampler(10, pad=False).sampleable_count(storage) == 45
    shares = [
        KnonikWindowSampler(10, seed=2, rank=r, world_size=3).sampleable_count(storage)
        for r in range(3)
    ]
    assert sum(shares) == sum(LENGTHS) and 0 not in shares
    assert KnonikWindowSampler(10).sampleable_count(FakeStorage([])) == 0
    with pytest.raises(ValueError, match=re.escape("no window of seq_len=50")):
        KnonikWindowSampler(50, pad=False).sampleable_count(storage)
    # TorchRL's can_sample goes through the same count
    assert KnonikWindowSampler(10).can_sample(storage, 4)
    assert not KnonikWindowSampler(10).can_sample(FakeStorage([]), 4)


def test_pool_ramps_up_so_the_first_batch_needs_one_episode():
    storage = FakeStorage(LENGTHS)
    sampler = KnonikWindowSampler(4, seed=0, pool_size=4)
    first, _ = sampler.sample(storage, 8)
    touched = {owner(s) for s in first[:, 0].tolist()}
    # the first pool entry (7 steps: it retires within the batch, so its successor too)
    assert len(touched) == 2 and storage.prefetched[0][0] in touched
    assert len(storage.prefetched[0]) == 1  # nothing else competes with its decode
    sampler.sample(storage, 8)
    assert len(storage.prefetched[-1]) == 4 + 2  # then the whole pool decodes ahead
    big = FakeStorage(MANY)
    sampler = KnonikWindowSampler(4, seed=0, pool_size=4)
    first, _ = sampler.sample(big, 8)
    assert {many_owner(s) for s in first[:, 0].tolist()} == set(big.prefetched[0])
    assert len(big.prefetched[0]) == 1  # one episode: it keeps the largest first share
    for _ in range(6):
        batch, _ = sampler.sample(storage, 64)
    assert len({owner(s) for s in batch[:, 0].tolist()}) >= 3
    assert not warming(sampler)


# ------------------------------------------------------------------ warm-up
MANY = np.random.default_rng(0).integers(20, 40, 64).tolist()  # 64 episodes: 6 warm-up batches
MANY_STARTS = np.concatenate([[0], np.cumsum(MANY)[:-1]])
WARM_MODES = {
    "uniform": {},
    "epoch": {"without_replacement": True},
    "pool": {"pool_size": 16},
    "rank1of2": {"rank": 1, "world_size": 2},
    "epoch-rank0of3": {"without_replacement": True, "rank": 0, "world_size": 3},
}


def many_owner(step):
    return int(np.searchsorted(MANY_STARTS, step, side="right") - 1)


def rank_permutation(sampler, lengths):
    """The rank's episodes (storage ids) in the seeded order the warm-up grows along."""
    shard = RankShard(
        np.asarray(lengths), seq_len=sampler.seq_len, frame_stack=sampler.frame_stack,
        pad=sampler.pad, seed=sampler.seed, shuffle=sampler.shuffle, rank=sampler.rank,
        world_size=sampler.world_size,
    )
    return shard.episodes[shard.warmup_order].tolist()


@pytest.mark.parametrize("mode", list(WARM_MODES), ids=list(WARM_MODES))
def test_warmup_first_batches_touch_only_a_growing_prefix(mode):
    storage = FakeStorage(MANY)
    sampler = KnonikWindowSampler(10, seed=4, **WARM_MODES[mode])
    perm = rank_permutation(sampler, MANY)
    batches = [sampler.sample(storage, 8)[0] for _ in range(4)]
    for b, batch in enumerate(batches):
        touched = {many_owner(s) for s in batch[:, 0].tolist()}
        assert touched <= set(perm[: 2**b]), b  # 1, 2, 4, 8 episodes
    # the first hint is only the first batch's episode; then the permutation, in order
    assert storage.prefetched[0] == perm[:1]
    assert storage.prefetched[1][: len(perm[:2])] == perm[:2]
    assert warming(sampler)
    for _ in range(3):
        sampler.sample(storage, 8)
    assert not warming(sampler)  # 16, 32, then every episode: warm-up over


def test_warmup_prefix_holds_at_least_a_batch():
    storage = FakeStorage(LENGTHS)  # short episodes: one does not hold 30 windows
    sampler = KnonikWindowSampler(10, seed=0)
    perm = rank_permutation(sampler, LENGTHS)
    index, _ = sampler.sample(storage, 30)
    held = np.cumsum([LENGTHS[e] for e in perm])
    size = int(np.searchsorted(held, 30)) + 1
    assert {owner(s) for s in index[:, 0].tolist()} <= set(perm[:size])
    assert size < len(LENGTHS) and warming(sampler)


@pytest.mark.parametrize("mode", list(WARM_MODES), ids=list(WARM_MODES))
def test_warmup_is_deterministic_and_resumes_mid_warmup(mode):
    storage = FakeStorage(MANY)
    a = KnonikWindowSampler(10, seed=11, **WARM_MODES[mode])
    b = KnonikWindowSampler(10, seed=11, **WARM_MODES[mode])
    first = [a.sample(storage, 8)[0] for _ in range(2)]
    assert all(torch.equal(x, b.sample(storage, 8)[0]) for x in first)
    assert warming(a)
    state = a.state_dict()
    expected = [a.sample(storage, 8)[0] for _ in range(30)]  # the rest of the warm-up + more
    restored = KnonikWindowSampler(10, **WARM_MODES[mode])
    restored.load_state_dict(state)
    assert all(torch.equal(x, restored.sample(storage, 8)[0]) for x in expected)
    with pytest.raises(
        ValueError, match=re.escape("saved with warmup=True but this sampler has warmup=False")
    ):
        KnonikWindowSampler(10, warmup=False, **WARM_MODES[mode]).load_state_dict(state)


def test_uniform_exactly_after_the_warmup():
    storage = FakeStorage(MANY)
    sampler = KnonikWindowSampler(10, seed=3)
    while warming(sampler):
        sampler.sample(storage, 32)
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = sampler.state_dict()["rng"]
    for _ in range(3):  # the strict draw: uniform over every window start
        expected = rng.integers(0, sum(MANY), 32)
        assert np.array_equal(sampler.sample_windows(storage, 32), expected)
    index, _ = sampler.sample(storage, 60_000)
    assert len(set(index[:, 0].tolist())) == sum(MANY)  # every step starts some window
    per_episode = np.bincount([many_owner(s) for s in index[:, 0].tolist()], minlength=64)
    expected = 60_000 * np.asarray(MANY) / sum(MANY)  # ~940 each, sd ~30
    assert np.all(np.abs(per_episode - expected) < 0.2 * expected)


def epoch_windows(sampler, storage, count):
    """The first ``count`` window ids the sampler draws, in batches of 8."""
    drawn: list[int] = []
    while len(drawn) < count:
        drawn += sampler.sample_windows(storage, 8).tolist()
    return drawn[:count]


def test_warmup_keeps_each_window_once_per_epoch():
    storage = FakeStorage(MANY)
    sampler = KnonikWindowSampler(10, seed=2, without_replacement=True)
    n = sum(MANY)
    drawn: list[int] = []
    while not sampler.ran_out:
        drawn += sampler.sample_windows(storage, 8).tolist()
    assert sorted(drawn[:n]) == list(range(n))
    strict = epoch_windows(KnonikWindowSampler(10, seed=2, without_replacement=True,
                                               warmup=False), storage, 2 * n)
    assert drawn[:8] != strict[:8]  # the warm-up reordered epoch 0
    assert sampler.state_dict()["order"]["taken"] == []  # nothing drawn ahead is left
    while len(drawn) < 2 * n:  # the next batch begins epoch 1
        drawn += sampler.sample_windows(storage, 8).tolist()
    assert drawn[n : 2 * n] == strict[n : 2 * n]  # epoch 1: the plain permutation


@pytest.mark.parametrize("mode", ["uniform", "epoch", "pool"], ids=["uniform", "epoch", "pool"])
def test_warmup_false_samples_strictly_from_batch_0(mode):
    storage = FakeStorage(MANY)
    options = {"uniform": {}, "epoch": {"without_replacement": True}, "pool": {"pool_size": 16}}
    sampler = KnonikWindowSampler(10, seed=6, warmup=False, **options[mode])
    ids = sampler.sample_windows(storage, 32)
    n = sum(MANY)
    fresh = KnonikWindowSampler(10, seed=6, warmup=False, **options[mode]).state_dict()
    if mode == "uniform":  # the strict draw: uniform over every window start
        rng = np.random.Generator(np.random.PCG64())
        rng.bit_generator.state = fresh["rng"]
        assert np.array_equal(ids, rng.integers(0, n, 32))
    elif mode == "epoch":  # the start of epoch 0's permutation
        shard = RankShard(np.asarray(MANY), seq_len=10, seed=6)
        assert np.array_equal(ids, shard.epoch_permutation(0)[:32])
    else:  # the whole pool is live from the first batch, and decodes with the next ones
        assert len(storage.prefetched[0]) == 16 + 2
        episodes = {many_owner(s) for s in ids.tolist()}
        assert len(episodes) > 8
    assert not warming(sampler)


# ------------------------------------------------------------------ scale (issue 18)
def libero_like(episodes: int) -> np.ndarray:
    return np.random.default_rng(0).integers(100, 301, episodes).astype(np.int64)


@pytest.mark.parametrize(
    "episodes, options",
    [(300_000, {}), (100_000, {"without_replacement": True}),
     (100_000, {"without_replacement": True, "rank": 1, "world_size": 2})],
    ids=["uniform-300k", "epoch-100k", "epoch-100k-rank1of2"],
)
def test_first_40_batches_cost_no_more_than_the_episodes_once(episodes, options):
    """The bar of issue 18 at a smaller scale: setup O(episodes) once, then every batch
    (the warm-up's included) O(batch x log episodes): 40 batches of 32 well within 2 s
    (they took 63 s for 17 batches at 100k episodes without replacement), and every
    warm-up hint names a bounded number of episodes (it named all of them each batch)."""
    import time

    storage = FakeStorage(libero_like(episodes))
    sampler = KnonikWindowSampler(10, seed=0, **options)
    start = time.perf_counter()
    drawn = np.concatenate([sampler.sample_windows(storage, 32) for _ in range(40)])
    elapsed = time.perf_counter() - start
    assert elapsed < 2.0, f"{elapsed:.2f} s for the first 40 batches"
    assert not warming(sampler)  # the whole warm-up ran (log2(episodes) batches)
    assert max(len(h) for h in storage.prefetched) <= 1024
    assert drawn.min() >= 0 and drawn.max() < sum(storage.episode_lengths)
    if options.get("without_replacement"):
        assert len(set(drawn.tolist())) == drawn.size  # never a window twice in an epoch
        assert len(sampler.state_dict()["order"]["taken"]) <= drawn.size


def test_a_storage_changed_in_place_is_seen():
    lengths = np.array(LENGTHS, dtype=np.int64)
    storage = FakeStorage(lengths)
    sampler = KnonikWindowSampler(4, seed=0, pad=False)
    before = sampler.sampleable_count(storage)
    storage.episode_lengths[0] += 10  # the same array object, another total
    assert sampler.sampleable_count(storage) == before + 10


def test_replay_buffer_passes_each_cover_every_window_once(dataset_path):  # noqa: F811
    """``for batch in rb`` clears ``ran_out`` at each pass (TorchRL's ReplayBuffer.__iter__)."""
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.storages import KnonikStorage

    storage = KnonikStorage(dataset_path, cache="ram", keys=["actions"])
    sampler = KnonikWindowSampler(4, seed=0, without_replacement=True)
    windows = sum(STORED_LENGTHS)  # pad=True: every step anchors one window
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=windows // 9)
    every = sorted((e, s) for e, n in enumerate(STORED_LENGTHS) for s in range(n))
    try:
        for _ in range(3):
            batches = list(rb)
            assert len(batches) == 9 and sampler.ran_out
            starts = [(int(b["episode"][i, 0]), int(b["step"][i, 0]))
                      for b in batches for i in range(b.shape[0])]  # fmt: skip
            assert sorted(starts) == every
    finally:
        storage.close()
    position = sampler.state_dict()["order"]
    sampler.ran_out = False  # the flag alone: the epoch position stays
    assert not sampler.ran_out
    assert sampler.state_dict()["order"] == dict(position, ran_out=False)


def _passes(rb, count: int, limit: int = 100) -> list[list[tuple[int, int]]]:
    """``count`` passes of ``for batch in rb``: each the (episode, step) of its windows."""
    out = []
    for _ in range(count):
        starts: list[tuple[int, int]] = []
        for b, batch in enumerate(rb):
            assert b < limit, "the pass does not end"
            pairs = zip(batch["episode"][:, 0].tolist(), batch["step"][:, 0].tolist(), strict=True)
            starts += [(int(e), int(s)) for e, s in pairs]
        out.append(starts)
    return out


@pytest.mark.parametrize("cap", [None, 2], ids=["uncapped", "pool-cap2"])
@pytest.mark.parametrize("drop_last", [False, True], ids=["short-last", "drop-last"])
def test_each_pass_of_the_replay_buffer_is_one_epoch_with_any_batch_size(
    dataset_path, cap, drop_last  # noqa: F811
):
    """A batch size that does not divide the windows: no window twice in a pass, and the
    pass ends (an active pool's too: ``max_active_episodes`` made it endless)."""
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.storages import KnonikStorage

    storage = KnonikStorage(dataset_path, cache="ram", keys=["actions"], max_active_episodes=cap)
    windows = sum(STORED_LENGTHS)  # 81: pad=True, every step anchors one window
    sampler = KnonikWindowSampler(4, seed=0, without_replacement=True, drop_last=drop_last)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=8)
    every = [(e, s) for e, n in enumerate(STORED_LENGTHS) for s in range(n)]
    try:
        passes = _passes(rb, 3)
    finally:
        storage.close()
    for starts in passes:
        assert len(starts) == (80 if drop_last else windows)
        if cap is None:  # an exact permutation of the epoch
            assert len(set(starts)) == len(starts) and set(starts) <= set(every)
            if not drop_last:
                assert sorted(starts) == every
        else:  # the pool's stream, an epoch's worth per pass: each episode visit's windows once
            assert set(starts) <= set(every)
            assert len(set(starts)) > 0.8 * len(starts)


@pytest.mark.parametrize("cap", [None, 2], ids=["uncapped", "pool-cap2"])
def test_prefetching_buffers_still_pass_one_epoch(dataset_path, cap):  # noqa: F811
    """TorchRL's prefetch queues at most the sampler's ``_remaining_batches``: the epoch's."""
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.storages import KnonikStorage

    storage = KnonikStorage(dataset_path, cache="ram", keys=["actions"], max_active_episodes=cap)
    sampler = KnonikWindowSampler(4, seed=0, without_replacement=True)
    assert sampler._remaining_batches > 2**62  # nothing drawn yet: no known end
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=7, prefetch=3)
    try:
        passes = _passes(rb, 6)
    finally:
        storage.close()
    assert [len(p) for p in passes] == [sum(STORED_LENGTHS)] * 6  # 81 windows, not 2-4 epochs
    assert KnonikWindowSampler(4, seed=0)._remaining_batches > 2**62  # uniform: endless


def test_batch_size_is_checked_and_zero_draws_nothing():
    storage = FakeStorage(LENGTHS)
    for bad in (-2, True, 2.0):
        with pytest.raises(ValueError, match=re.escape(
            f"KnonikWindowSampler: batch_size must be an int >= 0 (windows per batch), got "
            f"{bad!r}."
        )):
            KnonikWindowSampler(4, seed=0).sample(storage, bad)
    for options in ({}, {"without_replacement": True}, {"pool_size": 2}):
        sampler = KnonikWindowSampler(4, seed=0, **options)
        sampler.sample(storage, 3)
        before = sampler.state_dict()
        index, info = sampler.sample(storage, 0)  # as TorchRL's samplers: an empty batch
        assert index.shape == (0, 4) and info["mask"].shape == (0, 4)
        assert sampler.sample_windows(storage, 0).shape == (0,)
        assert sampler.state_dict() == before


@pytest.mark.parametrize("drop_last", [True, False])
def test_capped_passes_without_replacement_stay_one_epoch_each(drop_last):
    """A one-entry pool (max_active_episodes=2) cuts its stream into passes of an epoch's
    windows. With drop_last the pass's remainder was left in the stream: it opened the
    next pass, whose boundary slid into the queue's next epoch pass after pass
    (unique windows per pass 56, 54, 52, 47, 44 of 56)."""
    storage = FakeStorage(LENGTHS, max_active_episodes=2)
    n, batch = sum(LENGTHS), 8  # 109 windows: 13 full batches, 5 windows skipped
    sampler = KnonikWindowSampler(3, seed=1, without_replacement=True, drop_last=drop_last)
    for _ in range(6):
        drawn = []
        while True:
            drawn += sampler.sample_windows(storage, batch).tolist()
            if sampler.ran_out:
                break
        assert len(set(drawn)) == len(drawn) == (n // batch * batch if drop_last else n)


def test_a_larger_ranks_epoch_is_the_smallest_ranks_so_no_pass_repeats_a_window():
    """Ranks split by episode hold different numbers of windows while a DDP pass is the
    smallest rank's: a larger rank's pass took the end of its epoch and the start of the
    next, drawing a window twice. Now every rank's epoch holds the smallest rank's count,
    as DistributedSampler(drop_last=True) evens ranks out."""
    from knonik_torchrl.loaders.dataloader import rank_window_counts

    storage = FakeStorage(LENGTHS)
    samplers = [KnonikWindowSampler(3, seed=4, rank=r, world_size=2, without_replacement=True,
                                    drop_last=True) for r in range(2)]  # fmt: skip
    counts = rank_window_counts(samplers[0], storage.episode_lengths)
    assert len(set(counts)) == 2  # uneven
    batches = min(counts) // 4
    for sampler in samplers:
        seen: list[int] = []
        for _ in range(4):  # passes of the same length on every rank
            drawn = np.concatenate([sampler.sample_windows(storage, 4) for _ in range(batches)])
            assert len(set(drawn.tolist())) == drawn.size  # never a window twice in a pass
            assert sampler.ran_out  # each pass ends its epoch
            seen += drawn.tolist()
        if counts[sampler.rank] > min(counts):  # the windows left out differ by epoch
            assert min(counts) < len(set(seen)) <= counts[sampler.rank]
