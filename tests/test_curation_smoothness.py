"""Smoothness: action roughness, path jerk, gripper chatter, idle stretches."""

from __future__ import annotations

import numpy as np
import pytest
from curation_episodes import cached_episode

from knonik_torchrl.curation.faults import jitter_actions
from knonik_torchrl.curation.smoothness import (
    action_roughness,
    gripper_switches,
    path_jerk,
    smoothness_score,
)
from knonik_torchrl.curation.thresholds import ScoreThresholds


def test_scripted_actions_are_smooth():
    ep = cached_episode(0)
    s = smoothness_score(ep)
    assert not s.reasons and s.value > 0.9
    assert s.measures["gripper_switches"] == 2
    assert action_roughness(ep["actions"]) < 0.01


@pytest.mark.parametrize("std", [0.02, 0.05, 0.2], ids=["std0.02", "std0.05", "std0.2"])
def test_jitter_is_jerky(std):
    ep = jitter_actions(cached_episode(0), std=std, seed=1)
    s = smoothness_score(ep)
    assert "jerky_actions" in s.reasons and s.value < 0.5


def test_roughness_of_white_noise_is_about_1_9_std():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 0.1, (2000, 7))
    assert 0.17 < action_roughness(a) < 0.21


def test_jerky_path():
    ep = cached_episode(0)
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.005, ep["obs/ee_pos"].shape)
    shaky = dict(ep, **{"obs/ee_pos": ep["obs/ee_pos"] + noise})
    assert "jerky_motion" in smoothness_score(shaky).reasons
    assert path_jerk(ep["obs/ee_pos"]) < ScoreThresholds().max_path_jerk


def test_gripper_chatter():
    ep = cached_episode(0)
    a = ep["actions"].copy()
    a[::3, -1] *= -1
    assert gripper_switches(a) > 8
    assert "gripper_chatter" in smoothness_score(dict(ep, actions=a)).reasons


def test_idle_stretch():
    ep = cached_episode(0)
    pause = {k: np.concatenate([v[:30], np.repeat(v[30:31], 80, axis=0), v[30:]])
             for k, v in ep.items()}
    s = smoothness_score(pause)
    assert "idle" in s.reasons and s.measures["idle_steps"] >= 79
    assert "idle" not in smoothness_score(pause, ScoreThresholds(max_idle_steps=100)).reasons
