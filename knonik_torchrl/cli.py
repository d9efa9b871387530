"""The ``knonik`` command line.

This module only parses arguments and calls library functions. Each area of the
library registers its subcommands in one ``_register_*`` function below; heavy
imports happen inside the command functions so ``knonik --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from knonik_torchrl.errors import KnonikError

Command = Callable[[argparse.Namespace], int]
Subparsers = "argparse._SubParsersAction[argparse.ArgumentParser]"


def _parse_range(text: str) -> list[int]:
    """Parse ``"0-9"``, ``"0,3,5"`` or ``"0-2,7"`` into a sorted list of ints."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            out.update(range(int(lo), int(hi) + 1))
        else:
            out.add(int(part))
    if not out:
        raise argparse.ArgumentTypeError(f"empty range {text!r}; expected e.g. '0-9' or '0,3,5'")
    return sorted(out)


# --- format: info, verify (issue: format) -----------------------------------------
def _register_format(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    pass


# --- LIBERO data: collect-libero, convert, export-hdf5 -------------------------------
def _register_libero(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    pass


# --- training and evaluation: train, eval, demo -------------------------------------
def _register_training(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    pass


# --- curation: score, annotate --------------------------------------------------------
def _register_curation(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    pass


# --- benchmarks: bench ------------------------------------------------------------------
def _register_bench(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    pass


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="knonik",
        description="Compressed robot-learning episodes for TorchRL: convert, inspect, "
        "verify, collect LIBERO demonstrations, train and evaluate policies.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for register in (
        _register_format,
        _register_libero,
        _register_training,
        _register_curation,
        _register_bench,
    ):
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``knonik`` console script; returns the process exit code.

    Exit codes: 0 success, 1 a check failed (e.g. ``verify`` found corruption),
    2 bad usage or input.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Command | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return func(args)
    except KnonikError as exc:
        print(f"knonik {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
