"""Fault injectors: pure, deterministic, and shaped like the input."""

from __future__ import annotations

import numpy as np
import pytest
from curation_episodes import cached_episode

from knonik_torchrl.curation.faults import FAULTS, near_duplicate


@pytest.mark.parametrize("name", sorted(FAULTS), ids=sorted(FAULTS))
def test_injectors_are_pure_and_deterministic(name):
    ep = cached_episode(0)
    before = {k: v.copy() for k, v in ep.items()}
    inject, _ = FAULTS[name]
    a, b = inject(ep), inject(ep)
    assert all(np.array_equal(ep[k], before[k], equal_nan=True) for k in ep)
    assert set(a) == set(ep)
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    assert all(a[k].dtype == ep[k].dtype or ep[k].dtype.kind == "f" for k in a)
    lengths = {len(v) for v in a.values()}
    assert len(lengths) == 1


def test_near_duplicate_differs_slightly():
    ep = cached_episode(0)
    nd = near_duplicate(ep, trim=2)
    assert len(nd["actions"]) == len(ep["actions"]) - 2
    assert nd["rewards"][-1] == ep["rewards"][-1] == 1
    assert not np.array_equal(nd["obs/agentview_rgb"], ep["obs/agentview_rgb"][2:])
    diff = np.abs(nd["obs/agentview_rgb"].astype(int) - ep["obs/agentview_rgb"][2:]).mean()
    assert 1 < diff < 8
