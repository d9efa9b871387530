"""Scripted collection in the real simulator, and collect -> convert -> export."""

from __future__ import annotations

import json
import re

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


# -- resume checks: the settings of an earlier run (no simulator) -----------------------
_SETTINGS = {"seed": 0, "camera_size": 32, "suite": "libero_object", "max_steps": 400,
             "max_attempts": 5}


def _write_part(out, task_id=0, demo=0, *, seed=0, attempt=0, size=32, steps=6):
    """A demonstration part as ``collect._run_job`` writes it (tiny arrays)."""
    from knonik_torchrl.envs.collect import PHASE_NAMES_JSON, _part_path
    from knonik_torchrl.envs.hdf5 import write_demos

    arrays = {"actions": np.zeros((steps, 7)), "states": np.zeros((steps, 4)),
              "obs/agentview_rgb": np.zeros((steps, size, size, 3), np.uint8)}
    attrs = {"num_samples": steps, "init_state": arrays["states"][0],
             "phase_names": PHASE_NAMES_JSON, "collector_seed": demo_seed(seed, task_id, demo,
                                                                          attempt),
             "collector_attempts": attempt + 1, "collector_index": demo,
             "collector_steps_total": steps * (attempt + 1)}
    return write_demos(_part_path(out, task_id, demo), {"demo_0": (arrays, attrs)})


def _record(out):
    return json.loads((out / ".parts" / "settings.json").read_text())


def test_resume_refuses_other_settings_naming_each(tmp_path):
    from knonik_torchrl.envs.collect import check_resume
    from knonik_torchrl.errors import InvalidArgumentError

    check_resume(tmp_path, dict(_SETTINGS))  # a first run records its settings
    assert _record(tmp_path) == {"version": 1, "settings": _SETTINGS}
    _write_part(tmp_path)
    check_resume(tmp_path, dict(_SETTINGS))  # same settings: resumes
    other = dict(_SETTINGS, seed=7, camera_size=48, suite="libero_spatial")
    record = tmp_path / ".parts" / "settings.json"
    expected = (
        f"--out {str(tmp_path)!r} holds demonstrations collected with other settings "
        f"(recorded in {str(record)!r}): seed 0 there, 7 now; camera_size 32 there, 48 now; "
        "suite 'libero_object' there, 'libero_spatial' now. Rerun with the same settings "
        "to resume, or pass another or an empty --out; nothing was collected"
    )
    with pytest.raises(InvalidArgumentError, match=re.escape(expected)):
        check_resume(tmp_path, other)
    with pytest.raises(ValueError, match=re.escape("max_steps 400 there, 300 now")):
        check_resume(tmp_path, dict(_SETTINGS, max_steps=300))
    with pytest.raises(ValueError, match=re.escape("max_attempts 5 there, 9 now.")):
        check_resume(tmp_path, dict(_SETTINGS, max_attempts=9))
    assert _record(tmp_path)["settings"] == _SETTINGS  # a refusal writes nothing


def test_resume_without_parts_takes_the_new_settings(tmp_path):
    from knonik_torchrl.envs.collect import check_resume

    check_resume(tmp_path, dict(_SETTINGS))
    (tmp_path / ".parts" / "task_00").mkdir()  # interrupted before any demo finished
    check_resume(tmp_path, dict(_SETTINGS, seed=3))
    assert _record(tmp_path)["settings"]["seed"] == 3


def test_resume_checks_failed_markers_too(tmp_path):
    from knonik_torchrl.envs.collect import _failed_path, check_resume

    check_resume(tmp_path, dict(_SETTINGS))
    marker = _failed_path(tmp_path, 2, 0)
    marker.parent.mkdir(parents=True)
    marker.write_text(json.dumps({"attempts": 5, "steps": 2000}))
    with pytest.raises(ValueError, match=re.escape("seed 0 there, 1 now. Rerun")):
        check_resume(tmp_path, dict(_SETTINGS, seed=1))


def test_resume_of_parts_without_record_checks_what_they_show(tmp_path):
    from knonik_torchrl.envs.collect import _failed_path, check_resume
    from knonik_torchrl.errors import InvalidArgumentError

    _write_part(tmp_path, 0, 0)
    _write_part(tmp_path, 0, 1, attempt=2, steps=9)  # an older collector: no record
    marker = _failed_path(tmp_path, 1, 0)
    marker.parent.mkdir(parents=True)
    marker.write_text(json.dumps({"attempts": 5, "steps": 2000}))
    bad = dict(_SETTINGS, seed=7, camera_size=48, max_steps=8, max_attempts=2)
    expected = (
        f"--out {str(tmp_path)!r} holds demonstrations of an older collector that recorded "
        "no settings, and they show other settings: seed: .parts/task_00/demo_00000.hdf5 "
        f"has collector_seed {demo_seed(0, 0, 0, 0)}, which seed 7 does not give; "
        "camera_size 32 there (.parts/task_00/demo_00000.hdf5), 48 now; max_steps: "
        ".parts/task_00/demo_00001.hdf5 has 9 steps, more than 8 now; max_attempts: "
        ".parts/task_00/demo_00001.hdf5 took 3 attempts, more than 2 now. Rerun with the "
        "same settings to resume"
    )
    with pytest.raises(InvalidArgumentError, match=re.escape(expected)):
        check_resume(tmp_path, bad)
    with pytest.raises(InvalidArgumentError, match=re.escape(
            "max_attempts 5 there (.parts/task_01/demo_00000.failed.json failed), 4 now.")):
        check_resume(tmp_path, dict(_SETTINGS, max_attempts=4))
    assert not (tmp_path / ".parts" / "settings.json").exists()
    check_resume(tmp_path, dict(_SETTINGS))  # they agree: resumed, and now recorded
    assert _record(tmp_path)["settings"] == _SETTINGS


def test_out_that_is_a_file_is_named(tmp_path):
    from knonik_torchrl.envs.collect import _out_dir
    from knonik_torchrl.errors import InvalidArgumentError

    file = tmp_path / "notes.txt"
    file.write_text("x")
    with pytest.raises(InvalidArgumentError, match=re.escape(
            f"--out {str(file)!r}: is a file, expected a directory; pass a new directory")):
        _out_dir(file)
    with pytest.raises(InvalidArgumentError, match=re.escape(
            f"--out {str(file / 'sub')!r}: {str(file)!r} above it is a file, expected a "
            "directory")):
        _out_dir(file / "sub")
    assert _out_dir(tmp_path / "a" / "b").is_dir()


def test_cli_out_that_is_a_file_exits_2(tmp_path, capsys):
    pytest.importorskip("libero", reason="needs the LIBERO task list (no simulator starts)")
    from knonik_torchrl.cli import main

    file = tmp_path / "notes.txt"
    file.write_text("x")
    assert main(["collect-libero", "--tasks", "0", "--demos", "1", "--out", str(file)]) == 2
    assert f"--out {str(file)!r}: is a file, expected a directory" in capsys.readouterr().err
    assert file.read_text() == "x"


@pytest.mark.libero
def test_rerun_with_other_seed_and_camera_size_is_refused(collected):
    """The reviewer's repro: nothing is simulated, the merged file stays as it was."""
    from knonik_torchrl.envs import collect_libero
    from knonik_torchrl.errors import InvalidArgumentError

    out, report = collected
    before = report.files[0].read_bytes()
    with pytest.raises(InvalidArgumentError, match=re.escape(
            "seed 0 there, 7 now; camera_size 64 there, 48 now. Rerun with the same")):
        collect_libero([0], 2, out, camera_size=48, seed=7, progress=False)
    assert report.files[0].read_bytes() == before
    assert not (out / ".parts" / "task_00" / "demo_00001.hdf5").exists()


# -- the worker pool shuts down on every path (a stand-in pool, no simulator) ----------
class _FakePool:
    def __init__(self, calls, fail_worker):
        self.calls, self.fail_worker = calls, fail_worker

    def imap_unordered(self, func, jobs, chunksize=1):
        for job in jobs:
            if self.fail_worker:
                raise RuntimeError("worker failed")
            yield {"task_id": job.task_id, "demo": job.demo, "success": True, "steps": 3}

    def close(self):
        self.calls.append("close")

    def terminate(self):
        self.calls.append("terminate")

    def join(self):
        self.calls.append("join")


@pytest.mark.parametrize("failure", [None, "worker", "merge"])
def test_pool_is_shut_down_on_success_and_on_error(tmp_path, monkeypatch, failure):
    from knonik_torchrl.envs import collect

    calls: list[str] = []

    class _Context:
        def Pool(self, workers):  # noqa: N802 (multiprocessing's name)
            calls.append(f"pool {workers}")
            return _FakePool(calls, failure == "worker")

    def merge(out, task_id, n_demos, suite, camera_size):
        if failure == "merge":
            raise OSError("disk gone")
        return out / "task.hdf5", n_demos, n_demos

    monkeypatch.setattr(collect, "check_tasks", lambda tasks, suite: None)
    monkeypatch.setattr(collect.mp, "get_context", lambda method: _Context())
    monkeypatch.setattr(collect, "_merge_task", merge)
    if failure is None:
        report = collect.collect_libero([0, 1], 2, tmp_path, workers=2, progress=False)
        assert report.steps == 12 and report.demos == {0: 2, 1: 2}
        assert calls == ["pool 2", "close", "join"]
    else:
        with pytest.raises((RuntimeError, OSError), match="worker failed|disk gone"):
            collect.collect_libero([0, 1], 2, tmp_path, workers=2, progress=False)
        assert calls == ["pool 2", "terminate", "close", "join"]
