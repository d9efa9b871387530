"""Phase segmentation against the synthetic collector's own phase log."""

from __future__ import annotations

import numpy as np
import pytest
from curation_episodes import cached_episode

from knonik_torchrl.curation.phases import (
    PHASE_NAMES,
    boundary_agreement,
    phase_boundaries,
    phase_segments,
    segment_phases,
)

SEEDS = range(12)


def _agreement(drop=()):
    matched = total = 0
    for s in SEEDS:
        ep = {k: v for k, v in cached_episode(s).items() if k not in drop}
        m, t = boundary_agreement(segment_phases(ep).labels, ep["phase"], tolerance=3)
        matched, total = matched + m, total + t
    return matched / total


def test_agrees_with_the_phase_log():
    assert _agreement() == 1.0


def test_agrees_without_actions_from_gripper_state_and_height():
    assert _agreement(drop=("actions",)) >= 0.9


def test_all_five_phases_in_order():
    seg = segment_phases(cached_episode(0))
    assert [p["phase"] for p in seg.segments()] == list(PHASE_NAMES)
    starts = [seg.starts[n] for n in PHASE_NAMES]
    assert starts == sorted(starts) and starts[0] == 0


def test_no_grasp_is_all_approach():
    ep = cached_episode(0)
    a = ep["actions"].copy()
    a[:, -1] = -1
    seg = segment_phases({"actions": a, "obs/ee_pos": ep["obs/ee_pos"]})
    assert (seg.labels == 0).all() and seg.starts["grasp"] is None


def test_gripper_never_reopens():
    ep = cached_episode(0)
    cut = int(np.flatnonzero(ep["phase"] == 3)[0])
    seg = segment_phases({k: v[:cut] for k, v in ep.items()})
    assert seg.starts["release"] is None and seg.labels.max() == 2


@pytest.mark.parametrize("tol,expected", [(0, (0, 1)), (1, (1, 1))], ids=["exact", "tol1"])
def test_boundary_agreement_tolerance(tol, expected):
    assert boundary_agreement(np.array([0, 0, 1, 1]), np.array([0, 1, 1, 1]),
                              tolerance=tol) == expected


def test_boundaries_need_the_same_target_phase():
    assert boundary_agreement(np.array([0, 0, 2, 2]), np.array([0, 0, 1, 1])) == (0, 1)
    assert phase_boundaries(np.array([0, 1, 1, 3])) == [(1, 0, 1), (3, 1, 3)]
    assert phase_segments(np.array([1, 1])) == [{"phase": "grasp", "start": 0, "end": 2}]


def test_empty_episode_and_no_gripper_signal():
    empty = segment_phases({"actions": np.zeros((0, 7)), "obs/ee_pos": np.zeros((0, 3))})
    assert empty.labels.shape == (0,) and empty.starts["approach"] is None
    other = segment_phases({}, length=25)  # none of the keys it reads: all approach
    assert other.labels.tolist() == [0] * 25 and other.starts["approach"] == 0
