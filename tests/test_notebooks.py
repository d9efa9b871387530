"""The three study notebooks execute (nbclient) against a study produced in this run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from study_fixtures import tiny_study  # noqa: F401  (session fixture)

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
NAMES = ["storage", "loader", "policy_quality"]


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_notebook_executes(name, tiny_study, monkeypatch):  # noqa: F811
    monkeypatch.setenv("KNONIK_STUDY_DIR", str(tiny_study))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    tables = [o for o in outputs if "text/markdown" in o.get("data", {})]
    assert images, f"{name}.ipynb drew no figure"
    assert tables, f"{name}.ipynb showed no table"
    # The notebook read the study it was pointed at.
    assert str(tiny_study) in "".join(o["data"]["text/markdown"] for o in tables)


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_notebook_holds_no_logic(name):
    """Code cells only import, load, display tables and call figure functions."""
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        for line in cell.source.splitlines():
            s = line.strip()
            assert not s.startswith(("def ", "class ", "for ", "while ", "lambda")), (
                f"{name}.ipynb: move logic into knonik_torchrl.study: {s!r}"
            )


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_committed_outputs_come_from_the_committed_study(name):
    """Notebooks are committed executed (benchmarks/execute_notebooks.py), so a reader
    sees the figures: every output is from ``benchmarks/results/study_cpu``, none an error."""
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert outputs, f"{name}.ipynb has no outputs: run benchmarks/execute_notebooks.py"
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs)
    text = "".join(o.get("data", {}).get("text/markdown", "") for o in outputs)
    assert "../benchmarks/results/study_cpu" in text, (
        f"{name}.ipynb was executed against another study; rerun benchmarks/execute_notebooks.py"
    )
    assert "/tmp" not in text and "pytest-of" not in text


def test_notebooks_default_to_the_committed_study():
    for name in NAMES:
        nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
        params = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
        assert len(params) == 1
        assert "KNONIK_STUDY_DIR" in params[0].source
        assert os.path.normpath("benchmarks/results/study_cpu") in os.path.normpath(
            params[0].source
        )
