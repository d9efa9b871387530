"""Sensor checks: frozen, black and jumping frames, NaN, ranges, stuck sensors, timestamps."""

from __future__ import annotations

import numpy as np
import pytest
from curation_episodes import cached_episode

from knonik_torchrl.curation.faults import drop_sensor, freeze_camera
from knonik_torchrl.curation.sensors import camera_keys, sensor_score


@pytest.fixture()
def ep():
    return cached_episode(2)


def test_clean_episode_has_consistent_sensors(ep):
    s = sensor_score(ep)
    assert s.value == 1.0 and not s.reasons
    assert camera_keys(ep) == ["obs/agentview_rgb", "obs/eye_in_hand_rgb"]


@pytest.mark.parametrize("key", ["obs/agentview_rgb", "obs/eye_in_hand_rgb"])
def test_frozen_camera_names_the_camera(ep, key):
    s = sensor_score(freeze_camera(ep, key=key))
    assert set(s.reasons) == {"frozen_camera"} and s.value == 0.0
    assert s.reasons["frozen_camera"].startswith(key)


def test_static_scene_with_a_still_robot_is_not_frozen(ep):
    still = {k: np.repeat(v[:1], 40, axis=0) for k, v in ep.items()}
    assert "frozen_camera" not in sensor_score(still).reasons


def test_frozen_without_proprio_uses_the_other_camera(ep):
    no_pos = {k: v for k, v in freeze_camera(ep).items() if k != "obs/ee_pos"}
    assert "frozen_camera" in sensor_score(no_pos).reasons


def test_black_frames(ep):
    bad = dict(ep, **{"obs/eye_in_hand_rgb": ep["obs/eye_in_hand_rgb"].copy()})
    bad["obs/eye_in_hand_rgb"][30:34] = 0
    assert "black_frames" in sensor_score(bad).reasons


def test_frame_jump(ep):
    bad = dict(ep, **{"obs/agentview_rgb": ep["obs/agentview_rgb"].copy()})
    bad["obs/agentview_rgb"][50:] = 255 - bad["obs/agentview_rgb"][50:]
    s = sensor_score(bad)
    assert "frame_jump" in s.reasons and "at step 50" in s.reasons["frame_jump"]


@pytest.mark.parametrize("key", ["obs/ee_pos", "obs/joint_states", "actions", "states"])
def test_nan_run_names_the_key(ep, key):
    s = sensor_score(drop_sensor(ep, key=key))
    assert "nan_values" in s.reasons and s.reasons["nan_values"].startswith(key)


def test_inf_is_caught_too(ep):
    bad = dict(ep, **{"obs/gripper_states": ep["obs/gripper_states"].copy()})
    bad["obs/gripper_states"][7, 0] = np.inf
    assert "nan_values" in sensor_score(bad).reasons


def test_out_of_range_actions(ep):
    bad = dict(ep, actions=ep["actions"] * 3.0)
    s = sensor_score(bad)
    assert "out_of_range" in s.reasons and "actions" in s.reasons["out_of_range"]


def test_zeroed_sensor_is_a_dropout(ep):
    bad = dict(ep, **{"obs/joint_states": ep["obs/joint_states"].copy()})
    bad["obs/joint_states"][40:50] = 0.0
    assert "sensor_dropout" in sensor_score(bad).reasons


def test_stuck_position_while_commanded_to_move(ep):
    bad = dict(ep, **{"obs/ee_pos": ep["obs/ee_pos"].copy()})
    moving = int(np.flatnonzero(np.abs(ep["actions"][:, :3]).max(axis=1) > 0.9)[0])
    bad["obs/ee_pos"][moving : moving + 8] = bad["obs/ee_pos"][moving]
    assert "sensor_dropout" in sensor_score(bad).reasons


def test_timestamp_gap(ep):
    t = np.arange(len(ep["actions"])) * 0.05
    assert "timestamp_gap" not in sensor_score(dict(ep, timestamps=t)).reasons
    t[40:] += 0.5
    assert "timestamp_gap" in sensor_score(dict(ep, timestamps=t)).reasons


def _moving_gray(T=30, level=10.0, channels=None):
    t = np.arange(T)[:, None, None]
    xx = np.arange(32)[None, None, :]
    frames = np.clip(level + 8 * np.sin(0.3 * xx + 0.5 * t), 0, 255).astype(np.uint8)
    frames = np.broadcast_to(frames, (T, 32, 32)).copy()
    return frames if channels is None else np.repeat(frames[..., None], channels, axis=-1)


@pytest.mark.parametrize("channels", [None, 1, 3, 4], ids=["HW", "HW1", "RGB", "RGBA"])
def test_grey_and_rgba_cameras_read_as_their_grey_level(channels):
    from knonik_torchrl.curation._signals import to_gray

    frames = _moving_gray(channels=channels)
    assert np.allclose(to_gray(frames), _moving_gray().astype(np.float32), atol=0.01)
    # a dim (mean ~10 grey levels) camera is not black, whatever its channel count
    s = sensor_score({"obs/cam": frames, "actions": np.zeros((30, 7))})
    assert "black_frames" not in s.reasons, s.reasons


def test_zeros_of_a_still_arm_are_no_dropout():
    T = 40
    actions = np.zeros((T, 7))
    force = np.zeros((T, 3))
    force[25:] = 1.5  # a contact sensor: 0 until the gripper touches something
    assert "sensor_dropout" not in sensor_score({"actions": actions, "obs/force": force}).reasons
    actions[:, 0] = 0.8  # the same zeros while the arm is commanded to move: a dropout
    s = sensor_score({"actions": actions, "obs/force": force})
    assert s.reasons["sensor_dropout"] == (
        "obs/force: all zeros for 25 steps (0-25) while the arm was commanded to move")


def test_default_ranges_only_on_libero_shapes(ep):
    wide = np.full((len(ep["actions"]), 4), 3.0)  # 4-d actions in other units
    assert "out_of_range" not in sensor_score(dict(ep, actions=wide)).reasons
    assert "value_ranges" not in sensor_score({"actions": wide}).checked
