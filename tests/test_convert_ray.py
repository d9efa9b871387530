"""`convert --engine ray`: the bytes of `--engine local`, resumable, on a 2-CPU local Ray.

One Ray instance serves the whole module (starting one takes seconds); ``convert`` uses
an instance already initialised in the process as it is.
"""

from __future__ import annotations

import hashlib
import re
import sys

import numpy as np
import pytest
from test_convert_sources import add_damaged_chunk

from knonik_torchrl.cli import main
from knonik_torchrl.envs import hdf5
from knonik_torchrl.envs.convert import convert
from knonik_torchrl.errors import CorruptEpisodeError, DependencyUnavailableError
from knonik_torchrl.format import Dataset, DatasetWriter

EPISODES = 5


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[distributed]'")
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def source(tmp_path_factory, episode_factory):
    """Two LIBERO-layout files of 3 and 2 demos (episodes of different lengths)."""
    root = tmp_path_factory.mktemp("ray_src")
    for f, count in enumerate((3, 2)):
        demos = {
            f"demo_{i}": (episode_factory(length=10 + 3 * i, size=32, seed=10 * f + i),
                          {"num_samples": np.int64(10 + 3 * i)})
            for i in range(count)
        }
        hdf5.write_demos(root / f"task{f}_demo.hdf5", demos, file_attrs={"problem_info": "{}"})
    return root


@pytest.fixture(scope="module")
def local_tree(source, tmp_path_factory):
    dst = tmp_path_factory.mktemp("ray_local") / "knk"
    convert(source, dst, progress=False)
    return _tree(dst)


def _tree(root) -> dict[str, str]:
    """SHA-256 of every episode file and of the manifest."""
    files = [root / "manifest.json", *sorted((root / "episodes").iterdir())]
    return {str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


@pytest.mark.slow
def test_ray_engine_writes_the_bytes_of_the_local_engine(ray_instance, source, local_tree,
                                                         tmp_path, capsys):
    dst = tmp_path / "knk"
    assert main(["convert", str(source), str(dst), "--engine", "ray", "--workers", "2"]) == 0
    assert f"converted {EPISODES} episodes (0 already present)" in capsys.readouterr().out
    assert len(local_tree) == EPISODES + 1
    assert _tree(dst) == local_tree


@pytest.mark.slow
def test_interrupted_ray_run_resumes(ray_instance, source, local_tree, tmp_path, monkeypatch):
    commit = DatasetWriter.add_encoded
    calls = []

    def killed_after_two(self, encoded, **kw):
        if len(calls) == 2:
            raise KeyboardInterrupt  # the driver dies between two atomic commits
        calls.append(1)
        return commit(self, encoded, **kw)

    monkeypatch.setattr(DatasetWriter, "add_encoded", killed_after_two)
    # tasks left in flight are not cancelled: ray.cancel racing a finishing task aborts
    # the driver (a RAY_CHECK in Ray's task manager, ray-project/ray#54798)
    cancelled = []
    monkeypatch.setattr(ray_instance, "cancel", lambda *a, **kw: cancelled.append(a))
    dst = tmp_path / "knk"
    with pytest.raises(KeyboardInterrupt):
        convert(source, dst, engine="ray", workers=2, progress=False)
    monkeypatch.undo()
    assert cancelled == []
    assert len(Dataset(dst)) == 2
    report = convert(source, dst, engine="ray", workers=2, progress=False)
    assert (report.episodes, report.skipped, report.engine) == (EPISODES - 2, 2, "ray")
    assert _tree(dst) == local_tree


@pytest.mark.slow
def test_a_failing_ray_task_raises_its_error(ray_instance, tmp_path):
    """A fault only the worker sees (a damaged compressed chunk: the up-front checks read
    metadata and small arrays only) comes back from Ray as the local engine raises it."""
    src = tmp_path / "bad_demo.hdf5"
    hdf5.write_demos(src, {"demo_0": ({"actions": np.zeros((30, 7))}, {})})
    add_damaged_chunk(src)
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            f"{str(src)!r} demo_0: key 'obs/blob' cannot be read (h5py: ")) as info:
        convert(src, tmp_path / "knk", engine="ray", progress=False)
    assert type(info.value) is CorruptEpisodeError  # as the local engine raises it


def test_missing_ray_is_named_before_anything_is_written(source, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(DependencyUnavailableError, match=re.escape(
            "--engine ray needs Ray, which is not installed here")) as info:
        convert(source, tmp_path / "knk", engine="ray", progress=False)
    assert "pip install 'knonik-torchrl[distributed]'" in str(info.value)
    assert isinstance(info.value, ImportError)
    assert not (tmp_path / "knk").exists()


def test_engine_errors(source, tmp_path, capsys):
    with pytest.raises(ValueError, match=re.escape(
            "unknown engine 'spark'; expected one of ['local', 'ray']")):
        convert(source, tmp_path / "a", engine="spark", progress=False)
    with pytest.raises(ValueError, match=re.escape(
            "ray_address='auto' applies only with engine='ray' (--engine ray)")):
        convert(source, tmp_path / "b", ray_address="auto", progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    with pytest.raises(SystemExit):
        main(["convert", str(source), str(tmp_path / "c"), "--engine", "spark"])
    assert "invalid choice: 'spark'" in capsys.readouterr().err


def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_ray_address_nothing_answers_at_fails_at_once(tmp_path, capsys):
    """Ray itself retries such an address for ever; nothing is written before the error."""
    import time

    pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[distributed]'")
    from knonik_torchrl.envs.engines import check_engine
    from knonik_torchrl.errors import ClusterUnavailableError

    address = f"127.0.0.1:{_closed_port()}"
    t0 = time.perf_counter()
    for given in (address, f"ray://{address}"):
        with pytest.raises(ClusterUnavailableError, match=re.escape(
                f"--ray-address {given!r}: nothing answers at 127.0.0.1:")):
            check_engine("ray", given)
    assert time.perf_counter() - t0 < 15
    src = tmp_path / "src"
    hdf5.write_demos(src / "x_demo.hdf5", {"demo_0": ({"actions": np.zeros((4, 7))}, {})})
    assert main(["convert", str(src), str(tmp_path / "out"), "--engine", "ray",
                 "--ray-address", address]) == 2
    assert "knonik convert: error: --ray-address" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_joining_ray_failures_are_library_errors():
    from knonik_torchrl.envs.engines import _join_ray
    from knonik_torchrl.errors import ClusterUnavailableError

    class Refusing:
        def __init__(self, exc):
            self.exc = exc

        def init(self, address):
            raise self.exc

    with pytest.raises(ClusterUnavailableError, match=re.escape(
            "--ray-address 'auto': Could not find any running Ray instance; start a cluster")):
        _join_ray(Refusing(ConnectionError("Could not find any running Ray instance")), "auto")
    with pytest.raises(DependencyUnavailableError, match=re.escape("pip install 'ray[client]'")):
        _join_ray(Refusing(ValueError("Ray Client requires pip package `ray[client]`.")),
                  "ray://h:10001")
    with pytest.raises(ValueError, match="other"):
        _join_ray(Refusing(ValueError("other")), "auto")
