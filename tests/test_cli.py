"""The ``knonik`` entry point: dispatch, help, and the ``bench`` runner."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from knonik_torchrl.cli import _parse_bool, _parse_key_values, _parse_range, build_parser, main
from knonik_torchrl.curation import ScoreThresholds
from knonik_torchrl.errors import KnonikError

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


@pytest.mark.parametrize(
    "text, message",
    [("0-x", "'0-x' in '0-x' is not a number or a range of numbers; expected e.g. '0-9' or "
      "'0,3,5'"),
     ("1,-3", "'-3' in '1,-3' is not a number or a range of numbers"),
     ("5-2", "'5-2' in '5-2' runs backwards; write LOW-HIGH, e.g. '2-5'"),
     ("0-10,0-2000000000000", "'0-10,0-2000000000000' names 2000000000012 ids, more than "
      "1000000; give a smaller range")],
    ids=["not-a-number", "negative", "backwards", "too-large"],
)
def test_parse_range_errors_are_usage_errors(text, message):
    import argparse

    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(message)):
        _parse_range(text)


@pytest.mark.parametrize("text", ["true", "TRUE", "Yes", "1", " yes "])
def test_parse_bool_true(text):
    assert _parse_bool(text) is True


@pytest.mark.parametrize("text", ["false", "False", "NO", "0"])
def test_parse_bool_false(text):
    assert _parse_bool(text) is False


@pytest.mark.parametrize("text", ["on", "off", "2", "", "t", "nope"])
def test_parse_bool_refuses_anything_else(text):
    with pytest.raises(ValueError, match=re.escape(
            f"{text!r} is not a boolean: use true/false, yes/no or 1/0")):
        _parse_bool(text)


def test_key_values_typed_by_field():
    parsed = _parse_key_values(
        "--set",
        ["max-idle-steps=30", " jump_factor =8", "require_success=No", "max_idle_steps=40"],
        ScoreThresholds,
    )
    assert parsed == {"max_idle_steps": 40, "jump_factor": 8.0, "require_success": False}
    assert type(parsed["jump_factor"]) is float
    assert _parse_key_values("--set", None, ScoreThresholds) == {}


@pytest.mark.parametrize(
    "item, message",
    [("jump_factor", "--set 'jump_factor': expected KEY=VALUE with KEY a field of "
      "ScoreThresholds"),
     ("bogus=1", "--set 'bogus=1': 'bogus' is not a settable field of ScoreThresholds; use "
      "one of ['black_max_mean', "),
     ("value_ranges=1", "'value_ranges' is not a settable field of ScoreThresholds"),
     ("max_idle_steps=2.5", "--set 'max_idle_steps=2.5': '2.5' is not an integer"),
     ("jump_factor=x", "--set 'jump_factor=x': 'x' is not a number"),
     ("require_success=maybe", "--set 'require_success=maybe': 'maybe' is not a boolean: use "
      "true/false, yes/no or 1/0")],
    ids=["no-equals", "unknown", "not-scalar", "not-int", "not-float", "not-bool"],
)
def test_key_values_errors_name_the_option_and_value(item, message):
    with pytest.raises(KnonikError, match=re.escape(message)):
        _parse_key_values("--set", [item], ScoreThresholds)


def test_both_key_value_options_share_the_bool_rule(tmp_path, capsys):
    from knonik_torchrl.cli import _policy_overrides

    assert _policy_overrides(["gmm-low-noise-eval=YES", "gmm_modes=3"]) == {
        "gmm_low_noise_eval": True, "gmm_modes": 3}
    # --set used to read any unknown word as False; now it is a usage error
    assert main(["score", str(tmp_path), "--set", "require_success=flase"]) == 2
    assert capsys.readouterr().err == (
        "knonik score: error: --set 'require_success=flase': 'flase' is not a boolean: use "
        "true/false, yes/no or 1/0\n"
    )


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


def test_a_reader_that_leaves_early_ends_the_command_quietly():
    """`knonik info DS | head`: a closed pipe is not an error worth a traceback."""
    script = (
        "import sys\n"
        "from knonik_torchrl import cli\n"
        "def flood(args):\n"
        "    for _ in range(200000):\n"
        "        print('x' * 80)\n"
        "    return 0\n"
        "cli._cmd_info = flood\n"
        "sys.exit(cli.main(['info', 'unused']))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.read(100)
    proc.stdout.close()  # the reader leaves
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 1 and "Traceback" not in err and "BrokenPipe" not in err
