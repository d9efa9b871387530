"""Scripted collection in the real simulator, and collect -> convert -> export."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from knonik_torchrl.envs.collect import demo_seed


def test_demo_seed_is_stable_and_distinct():
    seeds = {demo_seed(0, t, i, a) for t in range(3) for i in range(5) for a in range(3)}
    assert len(seeds) == 45
    assert demo_seed(7, 1, 2, 0) == demo_seed(7, 1, 2, 0)
    assert all(0 <= s < 2**32 for s in seeds)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    from knonik_torchrl.envs import collect_libero

    out = tmp_path_factory.mktemp("collect")
    report = collect_libero([0], 1, out, camera_size=64, seed=0, progress=False)
    return out, report


@pytest.mark.libero
def test_scripted_demo_succeeds_in_libero_layout(collected):
    out, report = collected
    assert report.demos == {0: 1} and report.success_rate(0) > 0
    path = report.files[0]
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert data.attrs["num_demos"] == 1
        assert "alphabet soup" in data.attrs["language_instruction"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"]
        assert "bddl_file_content" in data.attrs and "env_args" in data.attrs
        demo = data["demo_0"]
        n = demo.attrs["num_samples"]
        assert data.attrs["total"] == n and 60 < n < 400
        for key in ("agentview_rgb", "eye_in_hand_rgb"):
            assert demo[f"obs/{key}"].shape == (n, 64, 64, 3)
            assert demo[f"obs/{key}"].dtype == np.uint8
        for key, width in (("ee_pos", 3), ("ee_ori", 3), ("ee_states", 6),
                           ("gripper_states", 2), ("joint_states", 7)):
            assert demo[f"obs/{key}"].shape == (n, width)
        assert demo["actions"].shape == (n, 7) and demo["robot_states"].shape == (n, 9)
        assert demo["states"].shape[0] == n
        assert demo["rewards"][-1] == 1 and demo["dones"][-1] == 1
        phase = demo["phase"][()]
        assert phase.dtype == np.int8
        assert json.loads(demo.attrs["phase_names"])[0] == "approach"
        # the phases run in order 0 -> 4, each present
        assert list(np.unique(phase)) == [0, 1, 2, 3, 4]
        assert np.all(np.diff(phase) >= 0)


@pytest.mark.libero
def test_resume_redoes_nothing(collected):
    from knonik_torchrl.envs import collect_libero

    out, _ = collected
    again = collect_libero([0], 1, out, camera_size=64, seed=0, progress=False)
    assert again.steps == 0 and again.demos == {0: 1}


@pytest.mark.libero
def test_collect_convert_export_roundtrip_bit_exact(collected, tmp_path):
    from knonik_torchrl.envs import hdf5
    from knonik_torchrl.envs.convert import convert, export_hdf5
    from knonik_torchrl.format import Dataset

    out, report = collected
    convert(out, tmp_path / "knk", preset="lossless", progress=False)
    meta = Dataset(tmp_path / "knk").episode(0).metadata
    assert (meta["task_id"], meta["suite"], meta["demo_id"]) == (0, "libero_object", 0)
    (back,) = export_hdf5(tmp_path / "knk", tmp_path / "back", progress=False)
    src = report.files[0]
    a, b = hdf5.read_demo(src, "demo_0"), hdf5.read_demo(back, "demo_0")
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), k


@pytest.mark.libero
def test_seeded_reset_reproduces_demo_start_and_orientation(collected):
    """Determinism (a demo's seed gives back its first state) and image orientation
    (the env renders a stored state exactly as the collector stored it)."""
    from knonik_torchrl.envs import hdf5, make_libero_env, observation_from_raw

    _, report = collected
    path = report.files[0]
    demo = hdf5.read_demo(path, "demo_0", keys=["states", "obs/agentview_rgb"])
    seed = int(hdf5.read_demo_attrs(path, "demo_0")["collector_seed"])
    env = make_libero_env(0, camera_size=64, random_placements=True)
    try:
        env.set_seed(seed)
        td = env.reset()
        np.testing.assert_array_equal(env._env.get_sim_state(), demo["states"][0])
        first = demo["obs/agentview_rgb"][0]
        np.testing.assert_array_equal(td["obs", "agentview_rgb"].numpy(), first)
        raw = env._env.regenerate_obs_from_state(demo["states"][5])
        frame = observation_from_raw(raw)["agentview_rgb"]
        diff = np.abs(frame.astype(int) - demo["obs/agentview_rgb"][5].astype(int))
        assert diff.mean() < 2.0  # same orientation and scene (a flip would be ~50)
    finally:
        env.close()
