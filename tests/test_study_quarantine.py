"""knonik_torchrl.study.quarantine: corrupted copies, scoring, and the two arms of
``benchmarks/bench_quarantine.py`` (synthetic episodes, no simulator)."""

from __future__ import annotations

import re

import pytest
from curation_episodes import cached_episode, write_dataset

from knonik_torchrl.format import Dataset
from knonik_torchrl.study.quarantine import CORRUPTION_PLAN, build_corrupted, make_arms

PLAN = [("failed_episode", {"keep": 0.3}), ("jittered_actions", {"std": 0.3, "seed": 1})]


@pytest.fixture(scope="module")
def arms(tmp_path_factory):
    root = tmp_path_factory.mktemp("quarantine")
    clean = write_dataset(root / "clean", [cached_episode(s, size=32) for s in range(4)],
                          metadata={"task_id": 0})
    truth = build_corrupted(clean, root / "corrupted", plan=PLAN, seed=0)
    return truth, make_arms(root / "corrupted", root / "without")


def test_corrupted_copies_are_appended(arms):
    truth, a = arms
    assert [e["fault"] for e in truth] == [None] * 4 + ["failed_episode", "jittered_actions"]
    assert len({e["source_episode"] for e in truth[4:]}) == 2
    assert Dataset(a.with_quarantine).episode(5).metadata["injected_fault"] == "jittered_actions"


def test_arms_differ_exactly_in_the_quarantined_episodes(arms):
    pytest.importorskip("torchrl")
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

    truth, a = arms
    corrupted = {e["episode"] for e in truth if e["fault"] is not None}
    assert corrupted <= set(a.quarantined)
    assert Dataset(a.without).quarantined == frozenset()
    seen = {}
    for name, path in (("A", a.without), ("B", a.with_quarantine)):
        storage = KnonikStorage(path, cache="ram", keys=["actions"])
        rb = TensorDictReplayBuffer(storage=storage, sampler=KnonikWindowSampler(4, seed=0),
                                    batch_size=64)
        seen[name] = (set(storage.episode_ids.tolist()),
                      {int(e) for _ in range(10) for e in rb.sample()["episode"].flatten()})
        storage.close()
    (ids_a, sampled_a), (ids_b, sampled_b) = seen["A"], seen["B"]
    assert ids_a == set(range(6))
    assert ids_a - ids_b == set(a.quarantined) and ids_b <= ids_a
    assert not sampled_b & set(a.quarantined)
    assert sampled_a & corrupted


def test_plan_longer_than_the_clean_episodes(tmp_path):
    clean = write_dataset(tmp_path / "clean", [cached_episode(0, size=32)])
    with pytest.raises(ValueError, match=re.escape(f"{len(CORRUPTION_PLAN)} corruptions need")):
        build_corrupted(clean, tmp_path / "out")


def test_subset_of_episodes_is_re_encoded(tmp_path):
    clean = write_dataset(tmp_path / "clean", [cached_episode(s, size=32) for s in range(3)],
                          preset="lossy")
    truth = build_corrupted(clean, tmp_path / "out", episodes=[0, 2],
                            plan=[("failed_episode", {"keep": 0.3})], seed=1)
    out = Dataset(tmp_path / "out")
    assert [e["source_episode"] for e in truth[:2]] == [0, 2] and len(out) == 3
    assert out.preset == "lossy" and truth[2]["source_episode"] in (0, 2)
    assert len(out.read_episode(2)["actions"]) < len(cached_episode(truth[2]["source_episode"],
                                                                    size=32)["actions"])
