"""make_libero_env in the real simulator (``libero`` marker) and its pure helpers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from knonik_torchrl.envs.libero import OBS_KEYS, observation_from_raw, quat2axisangle


def _raw(size: int = 8) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    return {
        "agentview_image": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
        "robot0_eef_pos": rng.normal(size=3),
        "robot0_eef_quat": q / np.linalg.norm(q),
        "robot0_gripper_qpos": rng.normal(size=2),
        "robot0_joint_pos": rng.normal(size=7),
    }


def test_observation_mapping_keys_dtypes_orientation():
    raw = _raw()
    obs = observation_from_raw(raw)
    assert tuple(obs) == OBS_KEYS
    assert obs["agentview_rgb"].dtype == np.uint8 and obs["agentview_rgb"].shape == (8, 8, 3)
    # images are kept as rendered (OpenGL convention, as LIBERO's datasets store them)
    np.testing.assert_array_equal(obs["agentview_rgb"], raw["agentview_image"])
    np.testing.assert_array_equal(obs["eye_in_hand_rgb"], raw["robot0_eye_in_hand_image"])
    np.testing.assert_array_equal(obs["ee_states"][:3], raw["robot0_eef_pos"])
    np.testing.assert_array_equal(obs["ee_states"][3:], obs["ee_ori"])
    for k in ("ee_pos", "ee_ori", "gripper_states", "joint_states"):
        assert obs[k].dtype == np.float64


def test_quat2axisangle_matches_rotation_angle():
    angle = 0.7
    q = np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])
    np.testing.assert_allclose(quat2axisangle(q), [0.0, 0.0, angle])
    before = q.copy()
    quat2axisangle(q)
    np.testing.assert_array_equal(q, before)  # input untouched (robosuite's mutates)


@pytest.mark.libero
def test_env_specs_and_observation_layout():
    from torchrl.envs.utils import check_env_specs

    from knonik_torchrl.envs import make_libero_env, task_info

    env = make_libero_env(0, camera_size=64, init_state_id=3, max_episode_steps=4)
    try:
        check_env_specs(env)
        rollout = env.rollout(10)  # one reset; stops at the truncation after 4 steps
        assert rollout.shape == (4,)
        assert rollout["next", "truncated"][-1].item()  # max_episode_steps truncates
        assert rollout["obs", "agentview_rgb"].shape == (4, 64, 64, 3)
        assert rollout["obs", "eye_in_hand_rgb"].dtype == torch.uint8
        assert rollout["obs", "ee_pos"].dtype == torch.float64
        assert rollout["obs", "joint_states"].shape == (4, 7)
        instruction = task_info(0)["language_instruction"]
        assert env.instruction == instruction == rollout[0]["language_instruction"]
        assert env._current_init_state_index == 3
        # the env emits exactly what the collector would store for this raw observation
        mapped = observation_from_raw(env.last_raw_obs)
        for k in OBS_KEYS:
            np.testing.assert_array_equal(rollout["next", "obs", k][-1].numpy(), mapped[k])
    finally:
        env.close()


@pytest.mark.libero
def test_parallel_env_reset_and_step():
    from knonik_torchrl.envs import make_libero_env

    env = make_libero_env(1, camera_size=32, num_workers=2, max_episode_steps=3)
    try:
        td = env.reset()
        assert td["obs", "agentview_rgb"].shape == (2, 32, 32, 3)
        assert env.observation_spec.is_in(td.select(*env.observation_spec.keys(True, True)))
        td = env.step(env.rand_action(td))
        assert td["next", "obs", "ee_pos"].shape == (2, 3)
    finally:
        env.close()
