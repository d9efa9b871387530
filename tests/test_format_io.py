"""format/io.py: the one atomic-write helper (``open_atomic`` / ``write_atomic``) and its users."""

from __future__ import annotations

import ast
import errno
import os
import re
import stat
from pathlib import Path

import pytest

from knonik_torchrl.errors import DiskFullError
from knonik_torchrl.format.io import TEMP_NAME, open_atomic, write_atomic

PACKAGE = Path(__file__).resolve().parents[1] / "knonik_torchrl"


def _record(monkeypatch: pytest.MonkeyPatch) -> dict[str, list]:
    """Count ``os.fsync`` and record ``os.replace`` calls (both still do their work)."""
    calls: dict[str, list] = {"fsync": [], "replace": []}
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        calls["fsync"].append(fd)
        return real_fsync(fd)

    def replace(src, dst):
        calls["replace"].append((os.fspath(src), os.fspath(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return calls


def test_open_atomic_publishes_only_a_complete_fsynced_file(tmp_path, monkeypatch):
    target = tmp_path / "new" / "dir" / "out.json"  # parents are created
    calls = _record(monkeypatch)
    with open_atomic(target) as f:
        f.write(b'{"a": 1}')
        assert not target.exists()
        (temp,) = os.listdir(target.parent)
        assert TEMP_NAME.match(temp)["target"] == "out.json"
    assert target.read_bytes() == b'{"a": 1}'
    assert len(calls["fsync"]) == 2  # the file, then its directory (the rename)
    assert calls["replace"] == [(str(target.parent / temp), str(target))]
    assert os.listdir(target.parent) == ["out.json"]


def test_open_atomic_error_keeps_the_old_content(tmp_path):
    target = tmp_path / "a.json"
    write_atomic(target, b"old")
    with pytest.raises(RuntimeError, match="boom"), open_atomic(target) as f:
        f.write(b"new")
        raise RuntimeError("boom")
    assert target.read_bytes() == b"old" and os.listdir(tmp_path) == ["a.json"]


def test_write_atomic_honours_the_umask(tmp_path):
    before = os.umask(0o027)
    try:
        write_atomic(tmp_path / "x.json", b"{}")
    finally:
        os.umask(before)
    assert stat.S_IMODE(os.stat(tmp_path / "x.json").st_mode) == 0o640


def test_write_atomic_full_disk_names_the_file(tmp_path, monkeypatch):
    target = tmp_path / "a.json"
    write_atomic(target, b"old")

    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(DiskFullError, match=re.escape(
            f"{target}: no space left on device ({os.strerror(errno.ENOSPC)}): writing it "
            "needs 3 bytes")):
        write_atomic(target, b"new")
    monkeypatch.undo()
    assert target.read_bytes() == b"old" and os.listdir(tmp_path) == ["a.json"]


# -- the package's whole-file writers go through the helper -----------------------------------
def _study_json(path: Path) -> None:
    from knonik_torchrl.study.runner import _write_json

    _write_json(path, {"steps": 1})


def _ablation(path: Path) -> None:
    from knonik_torchrl.study.ablations import write_ablation

    write_ablation(path, {"fetch_s": [0.1]})


def _checkpoint(path: Path) -> None:
    from knonik_torchrl.policies import BCTransformerPolicy, get_policy_config
    from knonik_torchrl.trainers.checkpoint import load_checkpoint, save_checkpoint

    tiny = get_policy_config("cpu-small").replace(
        image_size=16, resnet_widths=(8, 16), embed_size=16, language_dim=8,
        language_hidden=8, transformer_layers=1, transformer_heads=2,
        transformer_head_size=8, transformer_mlp=16, gmm_hidden=16,
    )
    save_checkpoint(path, BCTransformerPolicy(tiny), epoch=3)
    assert load_checkpoint(path)["epoch"] == 3


WRITERS = {"study-json": _study_json, "ablation": _ablation, "checkpoint": _checkpoint}


@pytest.mark.parametrize("writer", list(WRITERS))
def test_package_writers_use_open_atomic(tmp_path, monkeypatch, writer):
    target = tmp_path / "out" / "result.json"
    calls = _record(monkeypatch)
    WRITERS[writer](target)
    (src, dst), *_ = calls["replace"]
    match = TEMP_NAME.match(os.path.basename(src))  # create_temp's name, not "<name>.tmp"
    assert dst == str(target) and match is not None and match["target"] == target.name
    assert len(calls["fsync"]) >= 2  # the file and its directory
    assert os.listdir(target.parent) == [target.name]


#: ``(module, function)`` that still rename files into place themselves, and why. Every
#: other file the package writes whole goes through ``open_atomic`` / ``write_atomic``.
RENAME_EXCEPTIONS = {
    ("format/io.py", "open_atomic"): "the helper itself",
    ("envs/hdf5.py", "_publish"): "h5py writes to a path, not a file object; without "
    "overwrite it publishes with os.link so that an existing file is never replaced",
    ("study/runner.py", "_stage_demos"): "h5py copies demo groups into a path",
    ("storages/entries.py", "write_entry"): "decoded-cache entries: no fsync on purpose "
    "(a lost entry is decoded again), mode set by the cache",
    ("storages/disk_budget.py", "_evict"): "moves a whole decoded-episode directory out of "
    "readers' sight before removing it; nothing is written",
    ("envs/collect.py", "_run_job"): "not migrated yet (collector's failure marker)",
    ("envs/lerobot_export.py", "export_lerobot"): "moves a whole export directory, built "
    "beside its destination (its files written through open_atomic), into place",
    ("format/staging.py", "_hold"): "publishes an empty writer-lock file only once it is "
    "locked (no data: what matters is that no one sees it unlocked)",
    ("trainers/offline.py", "_write_json"): "not migrated yet (rewritten in parallel)",
}


def _renames(path: Path) -> list[tuple[str, str | None]]:
    """``(function, call)`` of each ``os.replace`` / ``os.rename`` / ``p.replace(q)`` call."""
    found = []

    def visit(node: ast.AST, function: str | None) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            function = node.name
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            name, owner = node.func.attr, node.func.value
            via_os = isinstance(owner, ast.Name) and owner.id == "os"
            one_arg = len(node.args) == 1 and not node.keywords  # Path.replace(target)
            if name in ("replace", "rename") and (via_os or one_arg):
                found.append((function, ast.unparse(node)))
        for child in ast.iter_child_nodes(node):
            visit(child, function)

    visit(ast.parse(path.read_text()), None)
    return found


def test_no_hand_rolled_tmp_and_rename_outside_the_helper():
    found = [
        f"{path.relative_to(PACKAGE)}:{function}: {call}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for function, call in _renames(path)
        if (str(path.relative_to(PACKAGE)), function) not in RENAME_EXCEPTIONS
    ]
    assert found == [], "write through knonik_torchrl.format.io.open_atomic instead"
