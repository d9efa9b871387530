"""``knonik info`` and ``knonik verify``: output and exit codes."""

from __future__ import annotations

import json

import pytest

from knonik_torchrl.cli import main
from knonik_torchrl.format import Dataset, DatasetWriter, Preset, StreamPolicy
from knonik_torchrl.format.codecs import Bytes, Zstd

FAST = Preset(
    "cli-fast", rgb=StreamPolicy(((Bytes(), Zstd(3)),)), array=StreamPolicy(((Bytes(), Zstd(3)),))
)


@pytest.fixture
def dataset(tmp_path, episode_factory):
    path = tmp_path / "ds.knk"  # dataset directories may be named like episode files
    with DatasetWriter(path, preset=FAST) as w:
        for seed in range(2):
            w.add_episode(episode_factory(length=5, size=16, seed=seed))
    return path


def test_info(dataset, capsys):
    assert main(["info", str(dataset)]) == 0
    out = capsys.readouterr().out
    assert "episodes: 2   steps: 10" in out
    assert "obs/agentview_rgb    uint8    (16, 16, 3)  bytes+zstd x2" in out
    assert main(["info", "--json", str(dataset)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 2 and info["keys"]["actions"]["shape"] == [7]
    assert main(["info", str(Dataset(dataset).file(0))]) == 0
    assert "episode: " in capsys.readouterr().out


def test_verify_ok_and_corrupt(dataset, capsys):
    assert main(["verify", str(dataset)]) == 0
    assert "2 episode(s) verified (checksums): ok" in capsys.readouterr().out
    assert main(["verify", "--deep", str(dataset)]) == 0
    file = Dataset(dataset).file(1)
    raw = bytearray(open(file, "rb").read())
    raw[-100] ^= 4
    open(file, "wb").write(bytes(raw))
    assert main(["verify", str(dataset)]) == 1
    out = capsys.readouterr().out
    assert "CORRUPT episode 1: " in out and "1 problem(s)" in out
    assert main(["verify", file]) == 1
    (dataset / "manifest.json").write_text("{")
    assert main(["verify", str(dataset)]) == 1


def test_usage_errors(tmp_path, capsys):
    assert main(["verify", str(tmp_path)]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    assert main(["info", str(tmp_path / "missing")]) == 2
    (tmp_path / "empty.knk").mkdir()
    assert main(["verify", str(tmp_path / "empty.knk")]) == 2
    assert main(["info", str(tmp_path / "empty.knk")]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["verify"])
    assert exc.value.code == 2
