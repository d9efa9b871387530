"""The parts KnonikWindowSampler composes, each on its own: no storage, no threads.

RankShard (the rank split and the seeded orders), UniformOrder, EpochOrder, the active
pool (PoolEntry, EpisodeQueue, pool_capacity, ActivePoolOrder), WarmupSchedule and the
named RNG streams.
"""

from __future__ import annotations

import json
import re
from collections import Counter

import numpy as np
import pytest

from knonik_torchrl.samplers import (
    ActivePoolOrder,
    EpochOrder,
    PoolCapacity,
    PoolEntry,
    RankShard,
    UniformOrder,
    WarmupSchedule,
    pool_capacity,
    streams,
)
from knonik_torchrl.samplers.pool import EpisodeQueue

LENGTHS = np.array([12, 7, 20, 15, 9, 18, 3, 25])


def shard_of(lengths=LENGTHS, **options) -> RankShard:
    options = {"seq_len": 4, "seed": 0, **options}
    return RankShard(np.asarray(lengths), **options)


def window_ids(shard: RankShard, drawn) -> list[int]:
    """Flat window ids (over the rank's episodes) of ``(sub_episode, anchor)`` arrays."""
    return shard.windows.window_id(*drawn).tolist()


# ------------------------------------------------------------------ streams
def test_stream_numbers_are_distinct_and_permutations_depend_on_the_key():
    numbers = [streams.DRAW_STREAM, streams.QUEUE_STREAM, streams.VISIT_STREAM,
               streams.EPOCH_STREAM, streams.RANK_STREAM]
    assert len(set(numbers)) == len(numbers)
    perm = streams.seeded_permutation(5, streams.EPOCH_STREAM, 0, n=50)
    assert sorted(perm.tolist()) == list(range(50))
    assert perm.tolist() == streams.seeded_permutation(5, streams.EPOCH_STREAM, 0, n=50).tolist()
    assert perm.tolist() != streams.seeded_permutation(5, streams.EPOCH_STREAM, 1, n=50).tolist()
    assert perm.tolist() != streams.seeded_permutation(5, streams.QUEUE_STREAM, 0, n=50).tolist()
    assert streams.seeded_permutation(5, 3, n=4, shuffle=False).tolist() == [0, 1, 2, 3]
    a, b = streams.draw_generator(5), streams.draw_generator(5)
    assert a.integers(0, 1000, 8).tolist() == b.integers(0, 1000, 8).tolist()


# ------------------------------------------------------------------ shard
@pytest.mark.parametrize("shuffle", [True, False], ids=["shuffled", "ordered"])
def test_rank_split_is_disjoint_complete_and_sorted(shuffle):
    shards = [shard_of(seed=3, shuffle=shuffle, rank=r, world_size=3) for r in range(3)]
    episodes = [s.episodes.tolist() for s in shards]
    assert sorted(sum(episodes, [])) == list(range(LENGTHS.size))
    assert all(e == sorted(e) for e in episodes)
    for shard in shards:
        assert shard.lengths.tolist() == LENGTHS[shard.episodes].tolist()
        assert shard.signature == (8, int(LENGTHS.sum()))
        assert shard.mean_length == pytest.approx(LENGTHS.mean())  # of the whole storage
    if not shuffle:
        assert episodes[0] == [0, 3, 6]
    # a function of the seed alone: every rank computes the same split
    again = shard_of(seed=3, shuffle=shuffle, rank=1, world_size=3, seq_len=9, pad=False)
    assert again.episodes.tolist() == episodes[1]


def test_shard_orders_are_seeded_permutations():
    shard = shard_of(pad=False)  # counts [9, 4, 17, 12, 6, 15, 0, 22]
    assert shard.counts.tolist() == [9, 4, 17, 12, 6, 15, 0, 22]
    assert sorted(shard.queue(2).tolist()) == list(range(8))
    assert shard.queue(0).tolist() != shard.queue(1).tolist()
    assert sorted(shard.visit_order(2, 0).tolist()) == list(range(17))
    assert shard.visit_order(2, 0).tolist() != shard.visit_order(2, 1).tolist()
    assert sorted(shard.epoch_permutation(0).tolist()) == list(range(len(shard.windows)))
    # the warm-up grows along the first queue pass, skipping episodes without windows
    queue = shard.queue(0).tolist()
    assert shard.warmup_order.tolist() == [e for e in queue if e != 6]
    # memoised orders are the same values when asked again, after other keys evicted them
    first = shard.visit_order(3, 0).tolist()
    for pass_ in range(5000):
        shard.visit_order(0, pass_)
    assert shard.visit_order(3, 0).tolist() == first
    ordered = shard_of(shuffle=False)
    assert ordered.epoch_permutation(4).tolist() == list(range(len(ordered.windows)))
    assert ordered.visit_order(1, 3).tolist() == list(range(7))


def test_storage_ids_map_sub_episodes_once_each_in_order():
    shard = shard_of(seed=1, rank=1, world_size=2)
    sub = [2, 0, 2, 1]
    assert shard.storage_ids(sub) == [int(shard.episodes[i]) for i in (2, 0, 1)]
    assert shard.storage_ids([]) == []


# ------------------------------------------------------------------ uniform
def test_uniform_order_is_uniform_over_windows_and_stateless():
    shard = shard_of()
    order = UniformOrder()
    ids = window_ids(shard, order.draw(shard, np.random.default_rng(0), 40_000, None))
    counts = Counter(ids)
    assert len(counts) == len(shard.windows)
    expected = 40_000 / len(shard.windows)
    assert max(counts.values()) < 1.5 * expected and min(counts.values()) > 0.5 * expected
    assert order.state_dict() == {} and not order.ran_out


def test_uniform_order_with_a_prefix_draws_only_its_windows():
    shard = shard_of()
    prefix = shard.warmup_order[:2].tolist()  # a prefix is a count into the warm-up order
    episodes, anchors = UniformOrder().draw(shard, np.random.default_rng(1), 4000, 2)
    assert set(episodes.tolist()) == set(prefix)
    assert all(0 <= a < shard.lengths[e] for e, a in zip(episodes, anchors, strict=True))
    share = np.mean(episodes == prefix[0])  # in proportion to window counts
    counts = shard.counts[prefix]
    assert share == pytest.approx(counts[0] / counts.sum(), abs=0.03)


# ------------------------------------------------------------------ epoch
def test_epoch_order_yields_each_window_once_and_runs_out_at_the_end():
    shard = shard_of()
    n = len(shard.windows)
    order = EpochOrder()
    drawn: list[int] = []
    sizes = []
    while not order.ran_out:
        sizes.append(len(got := window_ids(shard, order.draw(shard, None, 7, None))))
        drawn += got
    assert n % 7 and sizes == [7] * (n // 7) + [n % 7]  # the last batch: the windows left
    assert drawn == shard.epoch_permutation(0).tolist()  # no batch mixes two epochs
    assert window_ids(shard, order.draw(shard, None, 3, None)) == (
        shard.epoch_permutation(1)[:3].tolist())
    assert not order.ran_out and order.state_dict()["epoch"] == 1


def test_epoch_order_with_drop_last_skips_the_windows_left_after_the_last_full_batch():
    shard = shard_of()
    n = len(shard.windows)
    order = EpochOrder(drop_last=True)
    for epoch in range(2):
        batches = []
        while not order.ran_out:
            batches.append(window_ids(shard, order.draw(shard, None, 7, None)))
        assert [len(b) for b in batches] == [7] * (n // 7)
        assert sum(batches, []) == shard.epoch_permutation(epoch)[: 7 * (n // 7)].tolist()
        order.ran_out = False  # as ReplayBuffer.__iter__ does at each pass
    small = EpochOrder(drop_last=True)  # an epoch smaller than one batch comes whole
    assert sorted(window_ids(shard, small.draw(shard, None, n + 5, None))) == list(range(n))
    assert small.ran_out


def test_epoch_order_with_a_prefix_only_reorders_the_epoch():
    shard = shard_of()
    n = len(shard.windows)
    order = EpochOrder()
    prefix = int(np.searchsorted(shard.warmup_held, 6)) + 1  # episodes holding 6 windows
    first = order.draw(shard, None, 6, prefix)
    assert set(first[0].tolist()) <= set(shard.warmup_order[:prefix].tolist())
    state = order.state_dict()
    assert len(state["taken"]) + state["cursor"] == 6  # taken ahead, or skipped already
    rest: list[int] = []
    while not order.ran_out:
        rest += window_ids(shard, order.draw(shard, None, 5, None))
    epoch0 = window_ids(shard, first) + rest[: n - 6]
    assert sorted(epoch0) == list(range(n))  # still each window exactly once
    assert order.state_dict()["taken"] == []


def test_epoch_order_resumes_from_its_state_mid_warmup():
    shard = shard_of()
    a = EpochOrder()
    a.draw(shard, None, 5, 2)
    state = json.loads(json.dumps(a.state_dict()))
    assert state["taken"]  # positions drawn ahead of the cursor travel in the state
    b = EpochOrder()
    b.load_state_dict(state)
    for size in (3, 40, 60, 9):
        assert window_ids(shard, a.draw(shard, None, size, None)) == window_ids(
            shard, b.draw(shard, None, size, None)
        )
        assert a.ran_out == b.ran_out


# ------------------------------------------------------------------ active pool
@pytest.mark.parametrize(
    "pool_size, depth, cap, expected",
    [
        (None, None, None, None),
        (3, None, None, PoolCapacity(3, 2, None)),
        (3, 0, 8, PoolCapacity(3, 0, None)),  # pool_size wins over the storage cap
        (None, None, 1, PoolCapacity(1, 0, 10.0)),
        (None, None, 4, PoolCapacity(3, 1, 30.0)),
        (None, None, 8, PoolCapacity(6, 2, 60.0)),
        (None, 3, 2, PoolCapacity(1, 3, 10.0)),  # never below one episode
    ],
    ids=["none", "pool-size", "pool-size-wins", "cap1", "cap4", "cap8", "deep"],
)
def test_pool_capacity(pool_size, depth, cap, expected):
    from knonik_torchrl.storages import ResidencyBudget

    budget = None if cap is None else ResidencyBudget.mean_sized(
        cap, [5, 15], 1, nbytes=lambda e: (5, 15)[e])
    assert pool_capacity(pool_size, depth, budget) == expected
    uncapped = ResidencyBudget.mean_sized(None, [5, 15], 1)
    assert pool_capacity(None, depth, uncapped) is None


def test_episode_queue_skips_empty_episodes_and_wraps_passes():
    shard = shard_of(pad=False)  # episode 6 yields no window
    queue = EpisodeQueue()
    assert not queue.started
    ahead = queue.peek(shard, 10)
    assert queue.epoch == 0 and queue.pos == 0  # peeking takes nothing
    taken = [queue.next(shard) for _ in range(10)]
    assert taken == ahead and 6 not in taken
    assert taken[:7] == [e for e in shard.queue(0).tolist() if e != 6]
    assert taken[7:] == [e for e in shard.queue(1).tolist() if e != 6][:3]
    assert queue.started and queue.epoch == 1


def test_first_pool_is_staggered_and_later_fills_take_whole_visits():
    shard = shard_of()
    pool = ActivePoolOrder()
    pool.fill(shard, 4, None, warming=False)
    counts = [int(shard.counts[e.episode]) for e in pool.entries]
    assert [e.share for e in pool.entries] == [
        max(1, -(-c * (i + 1) // 4)) for i, c in enumerate(counts)
    ]
    warm = ActivePoolOrder()
    warm.fill(shard, 4, None, warming=True)  # the warm-up's first entries keep the most
    assert [e.share for e in warm.entries] == [
        max(1, -(-c * (4 - i) // 4)) for i, c in enumerate(counts)
    ]
    pool.entries.pop(0)
    pool.fill(shard, 4, None, warming=False)
    newcomer = pool.entries[-1]
    assert newcomer == PoolEntry(newcomer.episode, 0, int(shard.counts[newcomer.episode]), 0)


def test_pool_fill_respects_the_step_budget_but_keeps_one_entry():
    lengths = [4, 4, 4, 40, 4, 36, 4, 4, 30, 4]
    shard = shard_of(lengths, seq_len=2, seed=3)
    pool = ActivePoolOrder()
    for _ in range(30):
        pool.fill(shard, 3, 30.0, warming=False)
        held = [lengths[e.episode] for e in pool.entries]
        assert 1 <= len(held) <= 3 and (sum(held) <= 30 or len(held) == 1)
        pool.entries.pop(0)


def test_pool_holds_its_capacity_and_hints_the_pool_and_the_next_episodes():
    shard = shard_of()
    pool, rng, hints = ActivePoolOrder(), np.random.default_rng(0), []
    warmup = WarmupSchedule(warming=False)
    for _ in range(60):
        episodes, anchors = pool.draw(shard, rng, 8, PoolCapacity(3, 1), warmup, hints.append)
        assert len(pool.entries) <= 3
        assert ((anchors >= 0) & (anchors < shard.lengths[episodes])).all()
        assert len(set(episodes.tolist())) <= 3 + 2  # the pool, plus replacements
    assert hints and all(len(h) <= 3 + 1 for h in hints)
    state = pool.state_dict()
    assert state["queue_epoch"] >= 2
    assert all(set(e) == {"episode", "epoch", "share", "drawn"} for e in state["entries"])


def test_pool_visits_yield_each_window_exactly_once():
    shard = shard_of(seed=2)
    n = int(shard.counts.sum())
    pool, rng = ActivePoolOrder(), np.random.default_rng(1)
    drawn: list[int] = []
    while len(drawn) < 3 * n:  # one entry at a time: a pass is every window once
        drawn += window_ids(shard, pool.draw(shard, rng, 8, PoolCapacity(1, 0),
                                             WarmupSchedule(warming=False), None))
    for k in range(3):
        assert sorted(drawn[k * n : (k + 1) * n]) == list(range(n))


def test_pool_warmup_first_batch_hints_only_its_live_entries():
    shard = shard_of([30] * 8, seq_len=4)
    pool, hints = ActivePoolOrder(), []
    warmup = WarmupSchedule(episodes=1)
    episodes, _ = pool.draw(shard, np.random.default_rng(0), 8, PoolCapacity(4, 2), warmup,
                            hints.append)
    assert hints == [[pool.entries[0].episode]] and set(episodes.tolist()) == set(hints[0])
    assert warmup.warming and warmup.batches == 1
    pool.draw(shard, np.random.default_rng(0), 8, PoolCapacity(4, 2), warmup, hints.append)
    assert len(hints[-1]) == 4 + 2  # then the pool and the episodes decoded ahead


def test_pool_resumes_from_its_state():
    shard = shard_of(seed=4)
    capacity, warmup = PoolCapacity(3, 2), WarmupSchedule(warming=False)
    a, rng = ActivePoolOrder(), np.random.default_rng(9)
    for _ in range(5):
        a.draw(shard, rng, 8, capacity, warmup, None)
    state = json.loads(json.dumps(a.state_dict()))
    b, rng_b = ActivePoolOrder(), np.random.default_rng()
    b.load_state_dict(state)
    rng_b.bit_generator.state = rng.bit_generator.state
    for _ in range(20):
        ea, aa = a.draw(shard, rng, 8, capacity, warmup, None)
        eb, ab = b.draw(shard, rng_b, 8, capacity, warmup, None)
        assert ea.tolist() == eb.tolist() and aa.tolist() == ab.tolist()
    b.restart()
    assert b.entries == [] and b.queue.started  # the queue goes on where it was


# ------------------------------------------------------------------ warm-up
def test_warmup_prefix_doubles_holds_a_batch_and_ends_at_full_cover():
    counts = np.full(64, 30)
    schedule = WarmupSchedule(episodes=1)
    sizes = []
    while (size := schedule.prefix(counts, 8)) is not None:
        sizes.append(size)
        schedule.advance()
    assert sizes == [1, 2, 4, 8, 16, 32] and not schedule.warming
    schedule.advance()
    assert schedule.batches == 6  # counting stops with the warm-up
    short = WarmupSchedule(episodes=1)
    assert short.prefix(np.full(10, 3), 10) == 4  # 4 episodes hold the 10 windows
    assert WarmupSchedule(episodes=3).prefix(counts, 8) == 3


def test_warmup_live_bounds_the_pool_and_first_marks_batch_zero():
    schedule = WarmupSchedule(episodes=2)
    assert schedule.first
    assert schedule.live(16) == 2 and schedule.warming
    schedule.advance()
    assert not schedule.first and schedule.live(16) == 4
    schedule.batches = 3
    assert schedule.live(16) == 16 and not schedule.warming
    assert schedule.live(5) == 5
    off = WarmupSchedule(warming=False)
    assert off.prefix(np.full(4, 9), 2) is None and off.live(7) == 7 and not off.first
    off.stop()
    assert not off.warming


def test_warmup_state_round_trips():
    schedule = WarmupSchedule(episodes=2, batches=3)
    other = WarmupSchedule(episodes=2)
    other.load_state_dict(json.loads(json.dumps(schedule.state_dict())))
    assert other == schedule


# ------------------------------------------------------------------ lazy epochs (issue 18)
@pytest.mark.parametrize("n", [0, 1, 2, 3, 7, 64, 65, 1000, 4097], ids=lambda n: f"n{n}")
@pytest.mark.parametrize("shuffle", [True, False], ids=["shuffled", "ordered"])
def test_seeded_bijection_is_a_permutation_read_by_slot(n, shuffle):
    perm = streams.SeededBijection(5, streams.EPOCH_STREAM, 2, n=n, shuffle=shuffle)
    values, slots = perm.scan(0, perm.slots)
    assert sorted(values.tolist()) == list(range(n)) and n <= perm.slots < max(4 * n, 4)
    assert perm.slot_of(values).tolist() == slots.tolist()  # the exact inverse
    chunked = np.concatenate([perm.scan(s, s + 5)[0] for s in range(0, perm.slots, 5)] or [[]])
    assert chunked.tolist() == values.tolist() == perm.order().tolist()
    if shuffle and n > 8:
        assert values.tolist() != list(range(n))
        other = streams.SeededBijection(5, streams.EPOCH_STREAM, 3, n=n).order()
        assert other.tolist() != values.tolist()  # another key, another order
    if not shuffle:
        assert values.tolist() == list(range(n))


def test_seeded_bijection_orders_are_uniform_over_seeds():
    firsts = Counter()
    pairs = Counter()
    for seed in range(3000):
        order = streams.SeededBijection(seed, streams.EPOCH_STREAM, 0, n=6).order().tolist()
        firsts[order[0]] += 1
        pairs[tuple(order[:2])] += 1
    assert min(firsts.values()) > 0.8 * 500 and max(firsts.values()) < 1.2 * 500
    assert len(pairs) == 30 and min(pairs.values()) > 0.6 * 100  # 30 ordered pairs, ~100 each


def test_epoch_order_never_materialises_the_windows():
    """A trillion windows: only O(batch x log episodes) work and memory per batch."""
    shard = shard_of([10**12, 3 * 10**11, 7, 5 * 10**11], seq_len=4)
    order = EpochOrder()
    drawn = []
    for prefix in (1, 2, 3, None, None):
        drawn += window_ids(shard, order.draw(shard, None, 32, prefix))
    assert len(set(drawn)) == len(drawn) == 5 * 32
    assert all(0 <= w < len(shard.windows) for w in drawn)
    assert len(order.state_dict()["taken"]) <= 3 * 32


@pytest.mark.parametrize("lengths, batch", [(LENGTHS, 7), ([3] * 40, 32), ([2, 50, 1, 9], 5)],
                         ids=["mixed", "short-episodes", "uneven"])
@pytest.mark.parametrize("world_size", [1, 2], ids=["1rank", "2ranks"])
def test_epochs_with_warmup_yield_each_window_once_and_resume(lengths, batch, world_size):
    """Warm-up prefixes (the fallback to the cursor included), epochs, ranks, resume."""
    per_rank = []
    for rank in range(world_size):
        shard = shard_of(lengths, seed=3, rank=rank, world_size=world_size)
        n = shard.epoch_windows  # the smallest rank's windows: every rank's epoch as long
        assert n == min(len(shard_of(lengths, seed=3, rank=r, world_size=world_size).windows)
                        for r in range(world_size))
        order, schedule, drawn = EpochOrder(), WarmupSchedule(episodes=1), []
        resumed = None
        while len(drawn) < 3 * n:
            prefix = schedule.prefix_held(shard.warmup_held, batch)
            schedule.advance()
            if resumed is None and len(drawn) > n // 3:  # resume a copy from the state
                resumed = EpochOrder()
                resumed.load_state_dict(json.loads(json.dumps(order.state_dict())))
            ids = window_ids(shard, order.draw(shard, None, batch, prefix))
            if resumed is not None:
                assert window_ids(shard, resumed.draw(shard, None, batch, prefix)) == ids
            drawn += ids
        for k in range(3):  # each epoch: every window once (a larger rank: n of them)
            epoch = drawn[k * n : (k + 1) * n]
            assert len(set(epoch)) == n and set(epoch) <= set(range(len(shard.windows)))
            if n == len(shard.windows):
                assert sorted(epoch) == list(range(n))
        k = -(-schedule.batches * batch // n)  # the first epoch begun after the warm-up
        if k < 3:  # the plain permutation there (its first n windows)
            assert drawn[k * n : (k + 1) * n] == shard.epoch_permutation(k)[:n].tolist()
        per_rank.append(set(shard.episodes.tolist()))
    assert sum(len(e) for e in per_rank) == len(set().union(*per_rank))  # disjoint ranks


def test_epoch_order_refuses_a_state_of_the_earlier_layout():
    with pytest.raises(ValueError, match=re.escape(
        "EpochOrder.load_state_dict: the state has layout None, expected 'bijection-1'")):
        EpochOrder().load_state_dict({"epoch": 0, "cursor": 3, "taken": [], "ran_out": False})


def test_warmup_prefix_held_matches_prefix():
    counts = np.array([5, 1, 1, 9, 2, 2, 30, 4])
    for batch in (1, 6, 8, 20):
        a, b = WarmupSchedule(episodes=1), WarmupSchedule(episodes=1)
        while True:
            size = a.prefix(counts, batch)
            assert size == b.prefix_held(np.cumsum(counts), batch)
            if size is None:
                break
            a.advance()
            b.advance()
