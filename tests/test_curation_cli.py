"""``knonik score`` and ``knonik annotate``."""

from __future__ import annotations

import json

import pytest
from curation_episodes import cached_episode, write_dataset
from test_curation_bddl import TEXT

from knonik_torchrl.cli import build_parser, main
from knonik_torchrl.curation.faults import fail_episode, jitter_actions
from knonik_torchrl.format import Dataset


def _lowdim(ep):
    return {k: v for k, v in ep.items() if not k.endswith("_rgb")}


@pytest.fixture()
def dataset(tmp_path):
    eps = [_lowdim(cached_episode(s)) for s in range(3)]
    eps.append(fail_episode(eps[0]))
    eps.append(jitter_actions(eps[1]))
    return write_dataset(tmp_path / "ds", eps)


def test_score_dry_run_then_write(dataset, capsys, tmp_path):
    assert main(["score", dataset]) == 0
    out = capsys.readouterr().out
    assert "task_failed" in out and "jerky_actions" in out and "dry run" in out
    assert Dataset(dataset).quarantined == frozenset()
    report = tmp_path / "r.json"
    assert main(["score", dataset, "--write", "--json", str(report)]) == 0
    assert Dataset(dataset).quarantined == {3, 4}
    data = json.loads(report.read_text())
    assert data["summary"]["quarantined"] == [3, 4]
    assert data["episodes"][3]["flags"] == ["task_failed"]


def test_score_thresholds_from_the_command_line(dataset, capsys):
    assert main(["score", dataset, "--allow-failed", "--max-action-roughness", "5",
                 "--write"]) == 0
    assert Dataset(dataset).quarantined == frozenset()
    assert main(["score", dataset, "--set", "max_action_roughness=5", "--quarantine",
                 "task_failed", "--write"]) == 0
    assert Dataset(dataset).quarantined == {3}
    capsys.readouterr()
    assert main(["score", dataset, "--set", "bogus=1"]) == 2
    assert "field of ScoreThresholds" in capsys.readouterr().err
    assert main(["score", dataset, "--set", "max_idle_steps=abc"]) == 2


def test_annotate(dataset, capsys, tmp_path):
    bddl = tmp_path / "p.bddl"
    bddl.write_text(TEXT)
    assert main(["annotate", dataset, "--bddl", str(bddl)]) == 0
    out = capsys.readouterr().out
    assert "5 episodes annotated with the template describer" in out
    assert "phase boundaries within 3 steps" in out
    meta = Dataset(dataset).episode(0).metadata["annotation"]
    assert meta["target_object"] == "alphabet soup"


def test_annotate_with_an_unusable_vlm_fails_cleanly(dataset, capsys, tmp_path, monkeypatch):
    from knonik_torchrl.curation import vlm

    monkeypatch.setattr(vlm, "transformers_available", lambda: False)
    assert main(["annotate", dataset, "--vlm", str(tmp_path)]) == 2
    assert "transformers" in capsys.readouterr().err


def test_help_says_the_built_in_annotator_runs_without_a_model():
    sub = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    text = " ".join(sub["annotate"].format_help().split())
    assert "built-in annotator needs no model" in text
    assert "nothing is downloaded" in text
    assert "--write" in sub["score"].format_help()


@pytest.mark.parametrize("command", ["score", "annotate"])
def test_a_json_report_that_cannot_be_written_fails_before_any_work(dataset, capsys, tmp_path,
                                                                     command):
    report = tmp_path / "missing" / "r.json"
    args = [command, dataset, "--json", str(report)] + (["--write"] if command == "score" else [])
    assert main(args) == 2
    assert capsys.readouterr().err == (
        f"knonik {command}: error: --json {str(report)!r}: the folder "
        f"{str(report.parent)!r} does not exist; create it first or name a file in an "
        "existing one\n")
    ds = Dataset(dataset)
    assert ds.quarantined == frozenset()
    assert not any({"curation", "annotation"} & set(ds.episode(i).metadata)
                   for i in range(len(ds)))
    assert main([command, dataset, "--json", str(tmp_path)]) == 2
    assert "is a directory; name a file" in capsys.readouterr().err


def test_score_names_the_checks_it_could_not_run(dataset, capsys):
    assert main(["score", dataset]) == 0
    out = capsys.readouterr().out
    assert ("checks not run for lack of keys: cameras on 5/5 episodes (needs a uint8 image "
            "key (T, H, W[, C]))") in out


def test_score_warns_when_a_flag_hits_every_episode(tmp_path, capsys):
    eps = [fail_episode(_lowdim(cached_episode(s))) for s in range(3)]
    path = write_dataset(tmp_path / "failed", eps)
    assert main(["score", path]) == 0
    err = capsys.readouterr().err
    assert "knonik score: warning: 'task_failed' flagged all 3 scored episodes" in err
    assert main(["score", path, "--allow-failed"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_score_value_ranges_from_the_command_line(dataset, capsys):
    assert main(["score", dataset, "--set", "value_ranges.actions=-0.01,0.01",
                 "--quarantine", "out_of_range", "--write"]) == 0
    out = capsys.readouterr().out
    assert "outside value_ranges['actions']=(-0.01, 0.01)" in out
    assert Dataset(dataset).quarantined == set(range(5))
    assert main(["score", dataset, "--set", "value_ranges.actions=1"]) == 2
    assert capsys.readouterr().err == (
        "knonik score: error: --set 'value_ranges.actions=1': expected value_ranges.KEY=LO,HI "
        "with two numbers LO <= HI, e.g. value_ranges.actions=-3,3\n")


def test_quarantine_a_change_already_made_needs_no_write_access(dataset, capsys, monkeypatch):
    import errno
    import os

    assert main(["quarantine", dataset, "--add", "2"]) == 0
    real_open = os.open

    def refuse(file, flags, *args, **kwargs):  # a read-only mount
        if str(file).endswith(".manifest.lock"):
            raise PermissionError(errno.EROFS, "Read-only file system", str(file))
        return real_open(file, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", refuse)
    capsys.readouterr()
    assert main(["quarantine", dataset, "--add", "2", "--remove", "0"]) == 0  # holds already
    assert "1 of 5 episodes quarantined" in capsys.readouterr().out
    assert main(["quarantine", dataset, "--add", "1"]) == 2  # a real change needs the lock
    assert "cannot open the manifest lock for writing" in capsys.readouterr().err
    assert Dataset(dataset).quarantined == {2}


def test_quarantine_by_hand_lists_adds_releases_and_survives_a_rescore(dataset, capsys):
    assert main(["score", dataset, "--write"]) == 0
    capsys.readouterr()
    assert main(["quarantine", dataset]) == 0
    out = capsys.readouterr().out
    assert "2 of 5 episodes quarantined" in out and "task_failed" in out
    assert main(["quarantine", dataset, "--add", "0-1", "--remove", "4"]) == 0
    assert "3 of 5 episodes quarantined (was 2)" in capsys.readouterr().out
    assert Dataset(dataset).quarantined == {0, 1, 3}
    assert main(["quarantine", dataset, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["quarantined"]
    assert [(r["episode"], r["by"]) for r in rows] == [(0, "hand"), (1, "hand"), (3, "score")]
    assert main(["score", dataset, "--write"]) == 0  # 0 and 1 stay; the scorer's 4 is back
    assert Dataset(dataset).quarantined == {0, 1, 3, 4}
    capsys.readouterr()
    assert main(["quarantine", dataset, "--add", "9"]) == 2  # names the range
    assert "quarantine id 9 out of range; the dataset has 5 episodes" in capsys.readouterr().err
    assert main(["quarantine", dataset, "--remove", "9"]) == 2  # also when nothing would change
    assert "quarantine id 9 out of range" in capsys.readouterr().err
    assert main(["quarantine", dataset, "--add", "1-2", "--remove", "2"]) == 2
    assert "quarantine ids [2] are both added and released" in capsys.readouterr().err
    assert Dataset(dataset).quarantined == {0, 1, 3, 4}
    assert main(["quarantine", dataset, "--clear", "--add", "1"]) == 2
    assert main(["quarantine", dataset, "--clear"]) == 0
    assert Dataset(dataset).quarantined == frozenset()


def test_quarantine_add_makes_a_scorers_entry_the_hands(dataset, capsys):
    """--add of an episode the scorer listed already changed nothing, so a re-score that
    no longer flags it released it, against --add's word."""
    assert main(["score", dataset, "--write"]) == 0
    assert Dataset(dataset).quarantined == {3, 4}  # 3 failed, 4 jittered: the scorer's
    assert main(["quarantine", dataset, "--add", "3"]) == 0
    capsys.readouterr()
    assert main(["quarantine", dataset, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["quarantined"]
    assert [(r["episode"], r["by"]) for r in rows] == [(3, "hand"), (4, "score")]
    assert Dataset(dataset).episode(3).metadata["curation"]["flags"] == ["task_failed"]
    assert main(["score", dataset, "--write", "--allow-failed"]) == 0  # 3 is not flagged now
    assert 3 in Dataset(dataset).quarantined
