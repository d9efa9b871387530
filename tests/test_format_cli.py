"""``knonik info`` and ``knonik verify``: output and exit codes."""

from __future__ import annotations

import json

import pytest
from test_format_episode import build_file, split_file  # rewrite a header, CRC fixed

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


def test_verify_reports_every_episode(tmp_path, episode_factory, capsys):
    # a hostile header (non-integer offset) and a flipped byte do not stop the check
    path = tmp_path / "ds"
    with DatasetWriter(path, preset=FAST) as w:
        for seed in range(3):
            w.add_episode(episode_factory(length=5, size=16, seed=seed))
    ds = Dataset(path)
    hostile, flipped = ds.file(0), ds.file(2)
    obj, body = split_file(open(hostile, "rb").read())
    obj["arrays"]["actions"]["offset"] = "zero"
    open(hostile, "wb").write(build_file(obj, body))
    header = ds.read_header(2)
    entry = header.blobs["obs/ee_pos"]
    raw = bytearray(open(flipped, "rb").read())
    raw[entry.start(header.data_start) + entry.nbytes // 2] ^= 4
    open(flipped, "wb").write(bytes(raw))
    for deep in ([], ["--deep"]):
        assert main(["verify", *deep, str(path)]) == 1
        out, err = capsys.readouterr()
        assert (
            f"CORRUPT episode 0: {hostile}: key 'actions': corrupt header: field 'offset' is "
            "'zero', expected an integer >= 0\n"
        ) in out
        assert f"CORRUPT episode 2: {flipped}: key 'obs/ee_pos': checksum mismatch" in out
        mode = "deep" if deep else "checksums"
        assert out.endswith(f"{path}: 3 episode(s) verified ({mode}): 1 ok, 2 problem(s)\n")
        assert "Traceback" not in out + err and err == ""
    assert main(["verify", hostile]) == 1
    out = capsys.readouterr().out
    assert f"CORRUPT dataset: {hostile}: key 'actions': corrupt header: field 'offset'" in out
    assert out.endswith(f"{hostile}: 1 episode(s) verified (checksums): 0 ok, 1 problem(s)\n")


def test_verify_reports_unexpected_errors(dataset, monkeypatch, capsys):
    # whatever else checking a file raises is reported with the file, not a traceback
    original = Dataset.verify_episode

    def failing(self, i, *, deep=False):
        if i == 0:
            raise OSError(5, "Input/output error")
        return original(self, i, deep=deep)

    monkeypatch.setattr(Dataset, "verify_episode", failing)
    assert main(["verify", str(dataset)]) == 1
    out = capsys.readouterr().out
    assert (
        f"CORRUPT episode 0: {Dataset(dataset).file(0)}: unexpected OSError while checking: "
        "[Errno 5] Input/output error"
    ) in out
    assert "2 episode(s) verified (checksums): 1 ok, 1 problem(s)" in out


def test_verify_of_a_newer_formats_manifest_is_no_corruption(dataset, capsys):
    """A manifest of a format this version cannot read was reported CORRUPT (exit 1); info
    and upgrade said it is unsupported (exit 2)."""
    import os

    index = json.loads(open(os.path.join(dataset, "manifest.json")).read())
    index["format_version"] = 99
    with open(os.path.join(dataset, "manifest.json"), "w") as f:
        f.write(json.dumps(index))
    assert main(["verify", str(dataset)]) == 2
    err = capsys.readouterr().err
    assert "CORRUPT" not in err and "format" in err and "99" in err
