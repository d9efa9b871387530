"""Task completion from rewards, dones and the ``success`` metadata."""

from __future__ import annotations

import numpy as np

from knonik_torchrl.curation.completion import completion_score, episode_success
from knonik_torchrl.curation.faults import fail_episode
from knonik_torchrl.curation.thresholds import ScoreThresholds


def _ep(rewards, dones=None):
    out = {"actions": np.zeros((len(rewards), 7)), "rewards": np.asarray(rewards, np.uint8)}
    if dones is not None:
        out["dones"] = np.asarray(dones, np.uint8)
    return out


def test_success_from_rewards_then_dones_then_metadata():
    assert episode_success(_ep([0] * 11 + [1])) is True
    assert episode_success(_ep([0] * 12, [0] * 11 + [1])) is False  # rewards win
    assert episode_success({"dones": np.array([0, 1])}) is True
    assert episode_success(_ep([0] * 11 + [1]), {"success": False}) is False
    assert episode_success({"actions": np.zeros((3, 7))}) is None


def test_failed_and_unknown():
    s = completion_score(_ep([0] * 20))
    assert s.value == 0.0 and "task_failed" in s.reasons
    unknown = completion_score({"actions": np.zeros((20, 7))})
    assert unknown.value == 1.0 and unknown.measures["success"] == -1
    assert not completion_score(_ep([0] * 20), thresholds=ScoreThresholds(
        require_success=False)).reasons


def test_too_short():
    s = completion_score(_ep([1] * 4))
    assert "too_short" in s.reasons and "min_length=10" in s.reasons["too_short"]


def test_fail_episode_truncates_and_zeroes():
    ep = _ep([0] * 19 + [1], [0] * 19 + [1])
    bad = fail_episode(ep, keep=0.5)
    assert len(bad["actions"]) == 10 and bad["rewards"].sum() == 0 and bad["dones"].sum() == 0
    assert ep["rewards"][-1] == 1  # the input is unchanged
