"""ResidencyBudget: the cache's admission and eviction rules, one table per rule, no threads.

Episodes are small ints; ``resident`` lists are least recently used first; a hint is
most wanted first. Unless a case says otherwise an episode decodes to 100 bytes and
holds 100 more while its decode is in flight.
"""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from knonik_torchrl.storages import ResidencyBudget
from knonik_torchrl.storages.budget import Admission, Plan, PoolLimits, Room


def budget(capacity=None, capacity_bytes=None, sizes=None, work=None):
    sizes, work = sizes or {}, work or {}
    return ResidencyBudget(
        capacity,
        capacity_bytes,
        nbytes=lambda e: sizes.get(e, 100),
        workspace=lambda e: work.get(e, 100),
    )


def case(name, *values):
    return pytest.param(*values, id=name)


# ------------------------------------------------------------------- caps
FITS = [
    case("count-counts-decodes-in-flight", budget(capacity=2), [0], [1], [2], True, False),
    case("count-resident-and-in-flight-once", budget(capacity=2), [0, 1], [1], [], True, True),
    case("bytes-in-flight-output-plus-workspace", budget(capacity_bytes=300), [0], [1], [], True,
         True),
    case("bytes-a-new-decode-adds-its-workspace", budget(capacity_bytes=300), [0], [1], [2], True,
         False),
    case("bytes-outputs-only", budget(capacity_bytes=300), [0], [1], [2], False, True),
    case("a-landed-decode-counts-its-output-once", budget(capacity_bytes=200), [0, 1], [1], [],
         True, True),
    case("new-already-resident-costs-nothing", budget(capacity=1), [0], [], [0], True, True),
    case("no-caps", ResidencyBudget(), list(range(50)), [60], [70], True, True),
]


@pytest.mark.parametrize("b, resident, in_flight, new, workspace, expected", FITS)
def test_fits(b, resident, in_flight, new, workspace, expected):
    assert b.fits(resident, in_flight, new, workspace=workspace) is expected


def test_held_counts_each_episode_once():
    b = budget(sizes={0: 10, 1: 20, 2: 30}, work={1: 5, 2: 7})
    assert b.held([0, 1], in_flight=[1, 2]) == 10 + 20 + 30 + 7  # 1 landed: no workspace


# ------------------------------------------------------------------ victims
VICTIMS = [
    case("lru-until-the-count-fits", budget(capacity=2), [0, 1, 2, 3], (), [], Room(), [0, 1]),
    case("unhinted-first", budget(capacity=2), [0, 1, 2, 3], (), [1, 0], Room(), [2, 3]),
    case("then-hinted-least-wanted-first", budget(capacity=2), [0, 1, 2, 3], (), [1, 0],
         Room(new=(9,)), [2, 3, 0]),
    case("keep-is-never-evicted", budget(capacity=2), [0, 1, 2, 3], {3}, [1, 0], Room(new=(9,)),
         [2, 0, 1]),
    case("stops-as-soon-as-there-is-room", budget(capacity=3), [0, 1, 2, 3], (), [],
         Room(new=(9,)), [0, 1]),
    case("decodes-in-flight-take-room", budget(capacity=3), [0, 1], (), [],
         Room(in_flight=frozenset({5, 6})), [0]),
    case("runs-out-with-room-unmet", budget(capacity=1), [0, 1], {0, 1}, [], Room(), []),
    case("bytes-a-large-episode-frees-more", budget(capacity_bytes=250, sizes={0: 200}),
         [0, 1, 2], (), [], Room(), [0]),
    case("bytes-lru-order-whatever-the-sizes", budget(capacity_bytes=250, sizes={0: 200}),
         [1, 0, 2], (), [], Room(), [1, 0]),
    case("count-only-ignores-bytes", budget(capacity=3, capacity_bytes=10), [0, 1, 2], (), [],
         Room(count_only=True), []),
    case("no-caps-no-victims", ResidencyBudget(), [0, 1, 2], (), [], Room(new=(9,)), []),
]


@pytest.mark.parametrize("b, resident, keep, hinted, need, expected", VICTIMS)
def test_choose_victims(b, resident, keep, hinted, need, expected):
    assert b.choose_victims(resident, keep=keep, hinted=hinted, need=need) == expected


# ---------------------------------------------------------------- admission
ADMIT = [
    case("serial-decode-when-only-its-output-fits", budget(capacity_bytes=300), [0, 1], [], [2],
         {0, 1}, Admission((), True)),
    case("a-second-decode-waits-for-the-first", budget(capacity_bytes=300), [0], [1], [2], {0},
         Admission((), False)),
    case("two-decodes-at-once-when-both-fit-whole", budget(capacity_bytes=400), [], [1], [2], (),
         Admission((), True)),
    case("an-oversized-episode-starts-into-an-empty-cache",
         budget(capacity_bytes=300, sizes={5: 1000}), [], [], [5], (), Admission((), True)),
    case("an-oversized-episode-never-beside-a-decode",
         budget(capacity_bytes=300, sizes={5: 1000}), [], [1], [5], (), Admission((), False)),
    case("an-oversized-episode-evicts-everything-first",
         budget(capacity_bytes=300, sizes={5: 1000}), [0, 1], [], [5], (),
         Admission((0, 1), True)),
    case("not-beside-resident-episodes-it-cannot-evict",
         budget(capacity_bytes=300, sizes={5: 1000}), [0], [], [5], {0}, Admission((), False)),
    case("victims-go-even-when-the-decode-may-not-start", budget(capacity=2), [0, 1], [2], [3],
         {1}, Admission((0,), False)),
    case("no-caps", ResidencyBudget(), [0, 1], [2], [3], (), Admission((), True)),
]


@pytest.mark.parametrize("b, resident, in_flight, new, keep, expected", ADMIT)
def test_admit(b, resident, in_flight, new, keep, expected):
    assert b.admit(resident, in_flight, new, keep=keep) == expected


# -------------------------------------------------------------------- hints
HINTS = [
    case("only-the-first-capacity-are-considered", budget(capacity=2), [], [], [5, 6, 7],
         Plan(start=(5, 6))),
    case("an-unhinted-episode-goes-for-a-hinted-one", budget(capacity=2), [5, 9], [], [6, 5],
         Plan(touch=(5,), victims=(9,), start=(6,))),
    case("a-hinted-episode-never-goes-for-another", budget(capacity=2), [5], [7], [5, 6],
         Plan(touch=(5,))),
    case("the-first-that-cannot-start-holds-back-the-rest",
         budget(capacity_bytes=250, sizes={0: 200, 1: 10, 2: 10}, work={0: 0, 1: 0, 2: 0}), [],
         [3], [0, 1, 2], Plan()),
    case("decodes-in-flight-are-left-alone", budget(capacity=3), [], [5], [5, 6],
         Plan(start=(6,))),
    case("hints-beyond-capacity-may-be-evicted", budget(capacity=2), [7, 4], [], [5, 6, 7],
         Plan(victims=(7, 4), start=(5, 6))),
]


@pytest.mark.parametrize("b, resident, in_flight, hint, expected", HINTS)
def test_plan_hint(b, resident, in_flight, hint, expected):
    assert b.plan_hint(resident, in_flight, hint) == expected


# ------------------------------------------------------------------ batches
BATCHES = [
    case("unhinted-first-then-hinted-least-wanted-first", budget(capacity=3), [0, 1, 2], [],
         [7, 8], [1, 0], Plan(victims=(2, 0), start=(7, 8))),
    case("its-own-episodes-start-whatever-the-caps-say", budget(capacity=1), [0], [], [5, 6], [0],
         Plan(victims=(0,), start=(5, 6))),
    case("resident-batch-episodes-are-marked-recently-used", budget(capacity=2), [3, 4], [], [3],
         [], Plan(touch=(3,))),
    case("batch-episodes-in-flight-are-left-alone", budget(capacity=2), [3], [4], [4], [],
         Plan()),
    case("the-batch-is-never-evicted-for-itself", budget(capacity=2), [3, 4], [], [3, 4, 5], [],
         Plan(touch=(3, 4), start=(5,))),
]


@pytest.mark.parametrize("b, resident, in_flight, batch, hint, expected", BATCHES)
def test_plan_batch(b, resident, in_flight, batch, hint, expected):
    assert b.plan_batch(resident, in_flight, batch, hint) == expected


# ------------------------------------------------------------------ landing
SETTLE = [
    case("unhinted-go-first-least-recently-used-first", budget(capacity=2, capacity_bytes=250),
         [0, 1, 2], 2, [], [0]),
    case("hinted-episodes-stay-over-the-byte-cap", budget(capacity_bytes=250), [0, 1, 2], 2,
         [0, 1], []),
    case("but-go-to-keep-the-count-cap-lru-first", budget(capacity=2), [0, 1, 2], 2, [0, 1],
         [0]),
    case("a-considered-hint-stays-over-the-byte-cap", budget(capacity=2, capacity_bytes=150),
         [0, 2], 2, [5, 0], []),
    case("a-hint-beyond-capacity-does-not", budget(capacity=2, capacity_bytes=150), [0, 2], 2,
         [5, 6, 0], [0]),
    case("the-landed-episode-is-never-a-victim", budget(capacity_bytes=250, sizes={2: 1000}), [2],
         2, [], []),
    case("no-caps", ResidencyBudget(), [0, 1, 2], 2, [], []),
]


@pytest.mark.parametrize("b, resident, landed, hint, expected", SETTLE)
def test_settle(b, resident, landed, hint, expected):
    assert b.settle(resident, landed, hint) == expected


# ---------------------------------------------------------------- invariants
@settings(max_examples=150, deadline=None)
@given(
    capacity=st.one_of(st.none(), st.integers(1, 4)),
    capacity_bytes=st.one_of(st.none(), st.integers(50, 600)),
    sizes=st.lists(st.integers(1, 300), min_size=8, max_size=8),
    work=st.lists(st.integers(0, 200), min_size=8, max_size=8),
    resident=st.lists(st.integers(0, 7), unique=True, max_size=5),
    in_flight=st.sets(st.integers(0, 7), max_size=2),
    hint=st.lists(st.integers(0, 7), max_size=6),
)
def test_a_hint_never_breaks_the_caps_beyond_one_workspace(
    capacity, capacity_bytes, sizes, work, resident, in_flight, hint
):
    b = ResidencyBudget(capacity, capacity_bytes, nbytes=sizes.__getitem__,
                        workspace=work.__getitem__)
    resident = [e for e in resident if e not in in_flight]
    plan = b.plan_hint(resident, in_flight, hint)
    rest = [e for e in resident if e not in plan.victims]
    assert not set(plan.victims) & set(b.considered(hint))  # never a hint for a hint
    assert set(plan.start) <= set(b.considered(hint)) - set(resident) - in_flight
    if not b.fits(resident, in_flight):
        return  # over budget already (a batch's own decodes): only the rules above hold
    flight = in_flight | set(plan.start)
    alone = not rest and not in_flight and len(plan.start) == 1  # served alone
    assert alone or b.fits(rest, flight, workspace=False)  # within the caps + one workspace
    if capacity is not None:
        assert len(set(rest) | flight) <= capacity


class _MembershipOnly:
    """A resident set that may be tested for membership but not iterated (a huge cache)."""

    def __init__(self, episodes):
        self._episodes = set(episodes)

    def __contains__(self, episode):
        return episode in self._episodes

    def __len__(self):
        return len(self._episodes)

    def __iter__(self):
        raise AssertionError("an uncapped plan iterated every resident episode")


@settings(max_examples=100, deadline=None)
@given(
    resident=st.lists(st.integers(0, 9), unique=True, max_size=6),
    in_flight=st.sets(st.integers(0, 9), max_size=3),
    episodes=st.lists(st.integers(0, 9), max_size=6),
)
def test_uncapped_plans_only_test_membership_and_match_the_general_rule(
    resident, in_flight, episodes
):
    resident = [e for e in resident if e not in in_flight]
    free, huge = ResidencyBudget(), ResidencyBudget(capacity=10**9)
    view = _MembershipOnly(resident)
    assert free.plan_hint(view, in_flight, episodes) == huge.plan_hint(
        resident, in_flight, episodes
    )
    batch = list(dict.fromkeys(episodes))
    assert free.plan_batch(view, in_flight, batch, episodes) == huge.plan_batch(
        resident, in_flight, batch, episodes
    )
    assert free.settle(view, batch[0] if batch else 0, episodes) == []


# ------------------------------------------------------------- construction
def test_mean_sized_caps_bytes_at_k_mean_episodes():
    b = ResidencyBudget.mean_sized(3, [10, 20], 100, nbytes=lambda e: 0)
    assert (b.capacity, b.capacity_bytes, b.mean_steps) == (3, 4500, 15.0)
    assert ResidencyBudget.mean_sized(1, [1, 2], 3, nbytes=len).capacity_bytes == 5  # 4.5 up
    assert ResidencyBudget.mean_sized(2, [], 3).capacity_bytes is None  # no episodes yet
    assert ResidencyBudget.mean_sized(None, [1, 2], 3).capped is False


@pytest.mark.parametrize(
    "b, reserve, expected",
    [
        case("k-minus-reserve-mean-episodes", ResidencyBudget.mean_sized(4, [10, 20], 8,
             nbytes=len), 1, PoolLimits(3, 45.0)),
        case("at-least-one-episode", ResidencyBudget.mean_sized(2, [10, 20], 8, nbytes=len), 5,
             PoolLimits(1, 15.0)),
        case("no-step-cap-without-a-mean", ResidencyBudget(capacity=4), 2, PoolLimits(2, None)),
        case("no-pool-without-a-count-cap", ResidencyBudget(), 0, None),
    ],
)
def test_pool_limits(b, reserve, expected):
    assert b.pool_limits(reserve) == expected


def test_invalid_caps_are_refused():
    with pytest.raises(ValueError, match=re.escape(
        "max_active_episodes must be an int >= 1 or None, got 0."
    )):
        ResidencyBudget(capacity=0)
    with pytest.raises(ValueError, match=re.escape(
        "capacity_bytes=10 needs to be >= 1 and an nbytes(episode) function (got nbytes=None)."
    )):
        ResidencyBudget(capacity_bytes=10)
