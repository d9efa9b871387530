"""Convert LIBERO/robomimic HDF5 (or another Knonik dataset) to a Knonik dataset, and back.

:func:`convert` encodes each demonstration with a preset (in worker processes when
``workers > 1``: :func:`~knonik_torchrl.format.encode_episode` is pure) and commits it
with :meth:`~knonik_torchrl.format.DatasetWriter.add_encoded`, one atomic episode at a
time. Every episode carries the metadata ``task``, ``task_id``, ``suite``,
``language_instruction``, ``demo_id`` and ``source_file``; a rerun skips the episodes
whose ``(source_file, demo_id)`` is already present, so an interrupted conversion
resumes.

:func:`export_hdf5` writes LIBERO's layout back: for a lossless dataset every array
equals the source bit for bit (HDF5 attributes are restored too).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.envs import hdf5
from knonik_torchrl.errors import EpisodeNotFoundError, InvalidEpisodeError

__all__ = ["ConvertReport", "convert", "export_hdf5", "attrs_to_json", "attrs_from_json"]

_FILE_ATTRS = "hdf5_file_attrs"
_DEMO_ATTRS = "hdf5_demo_attrs"
_DEMO_NAME = "hdf5_demo"


# --- attribute (de)serialisation -----------------------------------------------------
def _to_json(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return {"__ndarray__": value.tolist(), "dtype": value.dtype.str, "shape": value.shape}
    if isinstance(value, np.generic):
        return {"__npscalar__": value.item(), "dtype": value.dtype.str}
    if isinstance(value, bytes):
        return value.decode("utf-8")
    return value


def _from_json(value: Any) -> Any:
    if isinstance(value, dict) and "__ndarray__" in value:
        return np.asarray(value["__ndarray__"], dtype=np.dtype(value["dtype"])).reshape(
            value["shape"]
        )
    if isinstance(value, dict) and "__npscalar__" in value:
        return np.dtype(value["dtype"]).type(value["__npscalar__"])
    return value


def attrs_to_json(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """HDF5 attributes -> JSON-safe dict (numpy arrays and scalars keep their dtype).

    Examples:
        >>> d = attrs_to_json({"n": np.int64(3), "v": np.array([1.5, 2.0])})
        >>> back = attrs_from_json(d)
        >>> back["n"].dtype, back["v"].tolist()
        (dtype('int64'), [1.5, 2.0])
    """
    return {str(k): _to_json(v) for k, v in attrs.items()}


def attrs_from_json(obj: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`attrs_to_json`."""
    return {k: _from_json(v) for k, v in obj.items()}


# --- sources -------------------------------------------------------------------------
@dataclass(frozen=True)
class _Source:
    """One episode to convert: an HDF5 demo or a Knonik episode."""

    kind: str  # "hdf5" or "knonik"
    path: str  # HDF5 file or Knonik dataset directory
    item: str | int  # demo group name or episode index
    source_file: str
    demo_id: int


def _task_fields(file_attrs: Mapping[str, Any], path: Path) -> dict[str, Any]:
    """task / task_id / suite / language_instruction from a LIBERO file's attributes."""
    problem: dict[str, Any] = {}
    if "problem_info" in file_attrs:
        try:
            problem = json.loads(file_attrs["problem_info"])
        except (TypeError, ValueError):
            problem = {}
    instruction = file_attrs.get("language_instruction", problem.get("language_instruction"))
    bddl = str(file_attrs.get("bddl_file_name", ""))
    task = file_attrs.get("task_name")
    if task is None:
        task = Path(bddl).stem if bddl else path.stem.removesuffix("_demo")
    suite = file_attrs.get("suite")
    if suite is None and bddl:
        suite = Path(bddl).parent.name or None
    task_id = file_attrs.get("task_id")
    if task_id is None and suite:
        task_id = _lookup_task_id(str(suite), str(task))
    return {
        "task": str(task),
        "task_id": None if task_id is None else int(task_id),
        "suite": None if suite is None else str(suite),
        "language_instruction": None if instruction is None else str(instruction),
    }


def _lookup_task_id(suite: str, task: str) -> int | None:
    try:
        from knonik_torchrl.envs.libero import _require_libero

        _require_libero()
        from libero.libero import benchmark

        bench = benchmark.get_benchmark_dict()[suite]()
        names = [t.name for t in bench.tasks]
        return names.index(task) if task in names else None
    except Exception:  # simulator absent or suite unknown: the id stays unknown
        return None


def _hdf5_sources(src: Path) -> Iterator[tuple[_Source, dict[str, Any], bool]]:
    files = hdf5.iter_hdf5_files(src)
    root = src if src.is_dir() else src.parent
    for f in files:
        file_attrs = hdf5.read_file_attrs(f)
        fields = _task_fields(file_attrs, f)
        rel = str(f.relative_to(root))
        for k, demo in enumerate(hdf5.list_demos(f)):
            meta = {
                **fields,
                "demo_id": int(demo.split("_")[1]),
                "source_file": rel,
                _DEMO_NAME: demo,
            }
            if k == 0:  # once per source file, so the manifest stays small
                meta[_FILE_ATTRS] = attrs_to_json(file_attrs)
            yield _Source("hdf5", str(f), demo, rel, meta["demo_id"]), meta, True


def _knonik_sources(src: Path) -> Iterator[tuple[_Source, dict[str, Any], bool]]:
    from knonik_torchrl.format import Dataset

    ds = Dataset(src)
    for i in range(len(ds)):
        meta = dict(ds.episode(i).metadata)
        meta.setdefault("source_file", src.name)
        meta.setdefault("demo_id", i)
        source = _Source("knonik", str(src), i, str(meta["source_file"]), int(meta["demo_id"]))
        yield source, meta, False


def _is_knonik(src: Path) -> bool:
    from knonik_torchrl.format import MANIFEST

    return src.is_dir() and (src / MANIFEST).exists()


# --- worker --------------------------------------------------------------------------
def _read_arrays(source: _Source) -> dict[str, np.ndarray]:
    if source.kind == "hdf5":
        arrays = hdf5.read_demo(source.path, str(source.item))
    else:
        from knonik_torchrl.format import Dataset

        arrays = Dataset(source.path).read_episode(int(source.item))
    for key, value in arrays.items():
        if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf" or value.ndim == 0:
            raise InvalidEpisodeError(
                f"{source.path!r} {source.item}: key {key!r} has dtype "
                f"{getattr(value, 'dtype', type(value).__name__)} and shape "
                f"{getattr(value, 'shape', ())}; expected a numeric per-step array"
            )
    return arrays


def _encode_job(args: tuple[_Source, dict[str, Any], bool, str]) -> tuple[Any, float]:
    from knonik_torchrl.format import encode_episode

    source, meta, with_attrs, preset = args
    t0 = time.perf_counter()
    if with_attrs:
        demo_attrs = hdf5.read_demo_attrs(source.path, str(source.item))
        meta = {**meta, _DEMO_ATTRS: attrs_to_json(demo_attrs)}
    encoded = encode_episode(_read_arrays(source), preset=preset, metadata=meta)
    return encoded, time.perf_counter() - t0


# --- conversion ----------------------------------------------------------------------
@dataclass
class ConvertReport:
    """What :func:`convert` did."""

    episodes: int = 0  # converted in this run
    skipped: int = 0  # already present (resume)
    raw_bytes: int = 0  # decoded array bytes of the converted episodes
    source_bytes: int = 0  # on-disk bytes of the source files/dataset
    encoded_bytes: int = 0  # bytes of the written episode files
    seconds: float = 0.0

    @property
    def episodes_per_second(self) -> float:
        return self.episodes / self.seconds if self.seconds else 0.0

    @property
    def mb_per_second(self) -> float:
        """Decoded (raw) megabytes converted per second."""
        return self.raw_bytes / 1e6 / self.seconds if self.seconds else 0.0

    def summary(self) -> str:
        ratio = self.raw_bytes / self.encoded_bytes if self.encoded_bytes else 0.0
        return (
            f"converted {self.episodes} episodes ({self.skipped} already present) in "
            f"{self.seconds:.1f} s: {self.episodes_per_second:.2f} episodes/s, "
            f"{self.mb_per_second:.1f} MB/s raw\n"
            f"bytes: source on disk {self.source_bytes / 1e6:.1f} MB, raw arrays "
            f"{self.raw_bytes / 1e6:.1f} MB -> encoded {self.encoded_bytes / 1e6:.1f} MB "
            f"({ratio:.1f}x smaller than raw)"
        )


def _disk_bytes(src: Path) -> int:
    if _is_knonik(src):
        from knonik_torchrl.format import Dataset

        return int(Dataset(src).nbytes)
    return sum(f.stat().st_size for f in hdf5.iter_hdf5_files(src))


def convert(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    preset: str = "lossless",
    workers: int = 1,
    progress: bool = True,
) -> ConvertReport:
    """Convert LIBERO/robomimic HDF5 (a file or a directory) or a Knonik dataset.

    Args:
        src: an HDF5 file, a directory of HDF5 files, or a Knonik dataset directory.
        dst: the Knonik dataset to create or resume.

    Keyword Args:
        preset: ``"lossless"``, ``"lossy"``, ``"ultra"`` or any registered preset.
        workers: encoding processes.
        progress: show a tqdm bar.

    Returns:
        A :class:`ConvertReport` (episodes, bytes before/after, throughput).

    Raises:
        EpisodeNotFoundError: ``src`` does not exist or holds nothing to convert.
        ValueError: ``dst`` already holds a dataset written with another preset.
    """
    from tqdm import tqdm

    from knonik_torchrl.format import Dataset, DatasetWriter

    srcp, dstp = Path(src), Path(dst)
    if not srcp.exists():
        raise EpisodeNotFoundError(
            f"{str(srcp)!r} does not exist; expected an HDF5 file, a directory of them or "
            "a Knonik dataset"
        )
    if srcp.resolve() == dstp.resolve():
        raise ValueError(f"source and destination are the same directory {str(srcp)!r}")
    sources = list(_knonik_sources(srcp) if _is_knonik(srcp) else _hdf5_sources(srcp))
    done: set[tuple[str, int]] = set()
    if _is_knonik(dstp):
        existing = Dataset(dstp)
        if existing.preset != preset:
            raise ValueError(
                f"{str(dstp)!r} holds a dataset written with preset {existing.preset!r}, "
                f"not {preset!r}; convert into a new directory or pass --preset "
                f"{existing.preset}"
            )
        for i in range(len(existing)):
            m = existing.episode(i).metadata
            if "source_file" in m and "demo_id" in m:
                done.add((str(m["source_file"]), int(m["demo_id"])))
        writer = DatasetWriter(dstp, preset=preset, append=True)
    else:
        writer = DatasetWriter(dstp, preset=preset)
    report = ConvertReport(source_bytes=_disk_bytes(srcp))
    jobs = [(s, m, w, preset) for s, m, w in sources if (s.source_file, s.demo_id) not in done]
    report.skipped = len(sources) - len(jobs)
    added: list[int] = []
    t0 = time.perf_counter()
    bar = tqdm(total=len(jobs), desc=f"convert ({preset})", unit="ep", disable=not progress)
    pool = None
    try:
        if workers > 1 and len(jobs) > 1:
            pool = mp.get_context("spawn").Pool(workers)
            results: Iterator[tuple[Any, float]] = pool.imap(_encode_job, jobs, chunksize=1)
        else:
            results = map(_encode_job, jobs)
        with writer:
            for encoded, _ in results:
                added.append(writer.add_encoded(encoded))
                report.episodes += 1
                report.raw_bytes += int(encoded.raw_nbytes)
                bar.update(1)
                bar.set_postfix(MBps=f"{report.raw_bytes / 1e6 / (time.perf_counter() - t0):.2f}")
        if pool is not None:
            pool.close()
            pool.join()
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
    report.seconds = time.perf_counter() - t0
    if added:
        out = Dataset(dstp)
        report.encoded_bytes = sum(out.episode(i).nbytes for i in added)
    return report


# --- export --------------------------------------------------------------------------
def export_hdf5(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    progress: bool = True,
) -> list[Path]:
    """Write a Knonik dataset back to LIBERO's HDF5 layout, one file per source file.

    Episodes are grouped by their ``source_file`` metadata (or ``task`` when absent)
    and written as ``data/demo_<demo_id>``; the HDF5 attributes recorded at
    conversion are restored. For a lossless dataset every array is bit-exact.

    Args:
        src: a Knonik dataset directory.
        dst: output directory.

    Keyword Args:
        progress: show a tqdm bar.

    Returns:
        The written files.

    Raises:
        EpisodeNotFoundError: ``src`` is not a Knonik dataset.
    """
    from tqdm import tqdm

    from knonik_torchrl.format import Dataset

    srcp, dstp = Path(src), Path(dst)
    if not _is_knonik(srcp):
        raise EpisodeNotFoundError(
            f"{str(srcp)!r} is not a Knonik dataset (no manifest.json); expected the "
            "output of `knonik convert`"
        )
    ds = Dataset(srcp)
    groups: dict[str, list[int]] = {}
    for i in range(len(ds)):
        m = ds.episode(i).metadata
        name = m.get("source_file") or f"{m.get('task', 'episodes')}_demo.hdf5"
        groups.setdefault(str(name), []).append(i)
    written = []
    bar = tqdm(total=len(ds), desc="export-hdf5", unit="ep", disable=not progress)
    try:
        for name, indices in groups.items():
            file_attrs: dict[str, Any] = {}
            demos: dict[str, tuple[dict[str, np.ndarray], dict[str, Any]]] = {}
            for i in indices:
                m = ds.episode(i).metadata
                if _FILE_ATTRS in m:
                    file_attrs = attrs_from_json(m[_FILE_ATTRS])
                demo = str(m.get(_DEMO_NAME, f"demo_{m.get('demo_id', i)}"))
                demo_attrs = attrs_from_json(m.get(_DEMO_ATTRS, {}))
                demos[demo] = (ds.read_episode(i), demo_attrs)
                bar.update(1)
            if not file_attrs:
                first = ds.episode(indices[0]).metadata
                file_attrs = {
                    k: first[k]
                    for k in ("task", "suite", "language_instruction")
                    if first.get(k) is not None
                }
            written.append(hdf5.write_demos(dstp / name, demos, file_attrs=file_attrs))
    finally:
        bar.close()
    return written
