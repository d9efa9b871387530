"""Execute the study notebooks against the committed study and save them with outputs.

A reader who opens ``notebooks/*.ipynb`` on the web then sees the figures and tables of
``benchmarks/results/study_cpu`` without running anything. Rerun after each committed
cell of the study::

    python benchmarks/execute_notebooks.py              # all three notebooks, in place
    python benchmarks/execute_notebooks.py --study DIR  # another study directory

The test suite executes the same notebooks against its own small study (in memory, never
saved) and checks that the committed outputs come from the committed study.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NAMES = ["storage", "loader", "policy_quality"]


def execute(name: str, study: Path, timeout: int = 300) -> Path:
    """Run ``notebooks/<name>.ipynb`` top to bottom against ``study``; write it back."""
    import nbclient
    import nbformat

    path = ROOT / "notebooks" / f"{name}.ipynb"
    nb = nbformat.read(path, as_version=4)
    os.environ["KNONIK_STUDY_DIR"] = os.path.relpath(study, ROOT / "notebooks")
    os.environ.setdefault("MPLBACKEND", "Agg")
    client = nbclient.NotebookClient(
        nb, timeout=timeout, kernel_name="python3",
        resources={"metadata": {"path": str(ROOT / "notebooks")}},
    )  # fmt: skip
    client.execute()
    for cell in nb.cells:  # reproducible files: no execution counts or timings
        if cell.cell_type == "code":
            cell.execution_count = None
            cell.metadata.pop("execution", None)
            for out in cell.get("outputs", []):
                if "execution_count" in out:
                    out["execution_count"] = None
    nbformat.write(nb, path)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", default=str(ROOT / "benchmarks/results/study_cpu"))
    parser.add_argument("names", nargs="*", default=NAMES)
    args = parser.parse_args(argv)
    for name in args.names:
        print(f"executed {execute(name, Path(args.study).resolve())}")


if __name__ == "__main__":
    main()
