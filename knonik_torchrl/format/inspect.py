"""Summaries and integrity checks behind ``knonik info`` and ``knonik verify``."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from knonik_torchrl.errors import (
    DependencyUnavailableError,
    KnonikError,
    ObjectStoreError,
    StorageURLError,
    UnsupportedFormatVersionError,
)
from knonik_torchrl.format.dataset import Dataset, verify_episode_bytes
from knonik_torchrl.format.io import FileSystem, get_filesystem, join
from knonik_torchrl.format.manifest import MANIFEST
from knonik_torchrl.format.staging import staged_summary, staging_problems

__all__ = ["dataset_info", "format_info", "verify_path", "VerifyReport"]


def _is_episode_file(fs: FileSystem, path: str) -> bool:
    """A lone ``.knk`` file (a dataset directory may also be named ``*.knk``)."""
    local = fs.local_path(path)
    if local is not None:
        return os.path.isfile(local)
    return path.endswith(".knk") and not fs.exists(join(path, MANIFEST))


def _ratio(raw: int, disk: int) -> float | None:
    """``raw / disk``; ``None`` for nothing on disk (JSON has no NaN)."""
    return raw / disk if disk else None


def _fmt_ratio(ratio: float | None) -> str:
    return "-" if ratio is None else f"{ratio:.2f}x"


def dataset_info(
    path: str | os.PathLike[str], *, storage_options: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """A JSON-able summary of a dataset directory or a single ``.knk`` file.

    ``storage_options`` configure the filesystem of a URL (see :class:`Dataset`).

    Examples:
        >>> import tempfile, numpy as np
        >>> from knonik_torchrl.format import DatasetWriter
        >>> d = tempfile.mkdtemp()
        >>> with DatasetWriter(d) as w:
        ...     w.add_episode({"actions": np.zeros((8, 7))})
        0
        >>> info = dataset_info(d)
        >>> info["episodes"], info["steps"], info["keys"]["actions"]["codecs"]
        (1, 8, {'shuffle+lzma': 1})
    """
    fs, p = get_filesystem(path, storage_options)
    if _is_episode_file(fs, p):
        data = fs.read_bytes(p)
        header = verify_episode_bytes(p, data)
        keys = {
            key: {
                "dtype": e.spec.dtype,
                "shape": list(e.spec.shape[1:]),
                "codecs": {"+".join(c["name"] for c in e.codecs): 1},
                "chain": e.codecs,
                "nbytes": e.nbytes,
                "raw_nbytes": e.raw_nbytes,
                "ratio": _ratio(e.raw_nbytes, e.nbytes),
            }
            for key, e in header.blobs.items()
        }
        raw_total = sum(e.raw_nbytes for e in header.blobs.values())
        return {
            "path": p,
            "kind": "episode",
            "preset": header.preset,
            "episodes": 1,
            "steps": header.length,
            "quarantined": 0,
            "nbytes": len(data),
            "raw_nbytes": raw_total,
            "ratio": _ratio(raw_total, len(data)),
            "metadata": dict(header.metadata),
            "keys": keys,
        }
    ds = Dataset(p, storage_options=storage_options)
    codecs: dict[str, Counter[str]] = {k: Counter() for k in ds.schema}
    for i in range(len(ds)):
        for key, chain in ds.episode(i).codecs.items():
            codecs.setdefault(key, Counter())["+".join(chain)] += 1
    disk, raw = ds.key_nbytes(), ds.key_raw_nbytes()
    keys = {
        key: {
            "dtype": spec.dtype,
            "shape": list(spec.shape),
            "codecs": dict(codecs[key]),
            "nbytes": disk[key],
            "raw_nbytes": raw[key],
            "ratio": _ratio(raw[key], disk[key]),
        }
        for key, spec in ds.schema.items()
    }
    return {
        "path": p,
        "kind": "dataset",
        "preset": ds.preset,
        "episodes": len(ds),
        "steps": ds.num_steps,
        "quarantined": len(ds.quarantined),
        "nbytes": ds.nbytes,
        "raw_nbytes": ds.raw_nbytes,
        "ratio": _ratio(ds.raw_nbytes, ds.nbytes),
        "keys": keys,
        "staged": staged_summary(local) if (local := fs.local_path(p)) is not None else None,
    }


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"  # pragma: no cover


def format_info(info: dict[str, Any]) -> str:
    """Render :func:`dataset_info` as a table."""
    lines = [
        f"{info['kind']}: {info['path']}",
        f"preset: {info['preset']}   episodes: {info['episodes']}   steps: {info['steps']}   "
        f"quarantined: {info['quarantined']}",
        f"on disk: {_size(info['nbytes'])}   raw: {_size(info['raw_nbytes'])}   "
        f"ratio: {_fmt_ratio(info['ratio'])}",
    ]
    staged = info.get("staged")
    if staged and staged["trajectories"]:
        lines.append(
            f"staged: {staged['trajectories']} unfinished trajectory file(s), "
            f"{staged['steps']} step(s), {_size(staged['nbytes'])} (not sampled; a writable "
            "KnonikStorage commits them, or continues them with resume_staged='continue')"
        )
    for problem in (staged or {}).get("damaged", []):
        lines.append(f"staged: DAMAGED {problem}")
    lines.append("")
    rows = [("key", "dtype", "step shape", "codecs", "on disk", "raw", "ratio")]
    for key, k in info["keys"].items():
        codecs = ", ".join(f"{c} x{n}" if n > 1 else c for c, n in k["codecs"].items())
        rows.append(
            (
                key,
                k["dtype"],
                str(tuple(k["shape"])),
                codecs,
                _size(k["nbytes"]),
                _size(k["raw_nbytes"]),
                _fmt_ratio(k["ratio"]),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        lines.append(
            "  ".join(
                c.ljust(w) if i < 4 else c.rjust(w)
                for i, (c, w) in enumerate(zip(r, widths, strict=True))
            )
        )
    return "\n".join(lines)


@dataclass
class VerifyReport:
    """Result of :func:`verify_path`: how many episodes were checked and what failed.

    ``problems`` holds ``(episode index, message)``; the index is ``None`` for a problem
    of the dataset as a whole (its manifest) or of a lone episode file. ``staging``
    holds the damaged staging files' messages.
    """

    path: str
    checked: int
    problems: list[tuple[int | None, str]]
    #: damaged staging files (steps a writable storage would commit), each named
    staging: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems and not self.staging

    @property
    def passed(self) -> int:
        """Episodes checked without a problem."""
        return max(self.checked - len({index for index, _ in self.problems}), 0)


def _problem(file: str, exc: Exception) -> str:
    """The message of an error met while checking ``file``.

    A :class:`KnonikError` names the file already. Anything else means a hostile or
    damaged file reached code that did not expect it: it is reported the same way
    (with its type, so that it can be fixed) instead of stopping the check.
    """
    if isinstance(exc, KnonikError):
        return str(exc)
    return f"{file}: unexpected {type(exc).__name__} while checking: {exc}"


#: Errors of the store, not of the data: :func:`verify_path` raises them.
_STORE_ERRORS = (ObjectStoreError, StorageURLError, DependencyUnavailableError)


def verify_path(
    path: str | os.PathLike[str],
    *,
    deep: bool = False,
    storage_options: Mapping[str, Any] | None = None,
) -> VerifyReport:
    """Check every episode of a dataset (or one ``.knk`` file); never raises on corruption.

    ``deep`` decodes every blob as well as checking its checksum. A bad episode does
    not stop the others from being checked; every problem is in the report.
    ``storage_options`` configure the filesystem of a URL (see :class:`Dataset`).

    Raises:
        EpisodeNotFoundError: ``path`` is neither a dataset nor an episode file.
        UnsupportedFormatVersionError: the manifest is of a format this version cannot read.
        ObjectStoreError, StorageURLError: the store cannot be reached, refuses access
            or the URL/options are wrong: not reported as corrupt data.

    Examples:
        >>> import tempfile, numpy as np
        >>> from knonik_torchrl.format import DatasetWriter
        >>> d = tempfile.mkdtemp()
        >>> with DatasetWriter(d) as w:
        ...     w.add_episode({"actions": np.zeros((8, 7))})
        0
        >>> report = verify_path(d)
        >>> report.ok, report.checked, report.passed
        (True, 1, 1)
    """
    fs, p = get_filesystem(path, storage_options)
    if _is_episode_file(fs, p):
        try:
            verify_episode_bytes(p, fs.read_bytes(p), deep=deep)
        except Exception as exc:  # reported, see _problem
            if isinstance(exc, (FileNotFoundError, *_STORE_ERRORS)):
                raise
            return VerifyReport(p, 1, [(None, _problem(p, exc))])
        return VerifyReport(p, 1, [])
    try:
        ds = Dataset(p, storage_options=storage_options)
    except Exception as exc:  # reported, see _problem
        # a newer format's manifest is not damage: this version cannot judge it (exit 2)
        if isinstance(exc, (FileNotFoundError, UnsupportedFormatVersionError, *_STORE_ERRORS)):
            raise
        return VerifyReport(p, 0, [(None, _problem(join(p, MANIFEST), exc))])
    problems: list[tuple[int | None, str]] = []
    for i in range(len(ds)):
        try:
            ds.verify_episode(i, deep=deep)
        except Exception as exc:  # reported, see _problem
            if isinstance(exc, _STORE_ERRORS):
                raise  # not the data's fault: every later episode would fail alike
            try:
                file = ds.file(i)
            except Exception:  # a manifest entry without a usable file name
                file = f"{p}: episode {i}"
            problems.append((i, _problem(file, exc)))
    local = fs.local_path(p)  # staged steps a writable storage would commit
    staging = staging_problems(local) if local is not None else []
    return VerifyReport(p, len(ds), problems, staging)
