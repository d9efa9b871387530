"""The ``knonik`` entry point: dispatch, help, and the ``bench`` runner."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from knonik_torchrl.cli import _parse_range, build_parser, main

REPO = Path(__file__).resolve().parents[1]


def test_every_subcommand_has_help(capsys):
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    assert {"info", "verify", "convert", "export-hdf5", "collect-libero", "train", "eval",
            "demo", "score", "annotate", "bench"} <= set(commands)
    assert main([]) == 2  # no command: help and a usage exit code


def test_parse_range():
    assert _parse_range("0-2,7") == [0, 1, 2, 7]
    with pytest.raises(Exception, match=re.escape("empty range ''")):
        _parse_range("")


def test_bench_runs_a_script_with_its_arguments(tmp_path, capsys):
    (tmp_path / "bench_codecs.py").write_text(
        "import sys\nprint('args', sys.argv[1:])\nsys.exit(3 if '--fail' in sys.argv else 0)\n"
    )
    assert main(["bench", "--benchmarks-dir", str(tmp_path), "codecs", "--quick"]) == 0
    assert "args ['--quick']" in capsys.readouterr().out
    assert main(["bench", "--benchmarks-dir", str(tmp_path), "codecs", "--fail"]) == 3


def test_bench_outside_a_checkout_names_the_missing_script(tmp_path, capsys):
    assert main(["bench", "--benchmarks-dir", str(tmp_path), "loader"]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path}/bench_loader.py not found" in err


def test_bench_scripts_exist_for_every_name():
    from knonik_torchrl.cli import _BENCHMARKS

    for name in _BENCHMARKS:
        script = "study.py" if name == "study" else f"bench_{name}.py"
        assert (REPO / "benchmarks" / script).is_file(), script
