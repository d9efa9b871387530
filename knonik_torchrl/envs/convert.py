"""Convert LIBERO/robomimic HDF5 (or another Knonik dataset) to a Knonik dataset, and back.

:func:`convert` encodes each demonstration with a preset (in worker processes when
``workers > 1``, or one Ray task per episode with ``engine="ray"``:
:func:`~knonik_torchrl.format.encode_episode` is pure; see
:mod:`~knonik_torchrl.envs.engines`) and commits it with
:meth:`~knonik_torchrl.format.DatasetWriter.add_encoded`, one atomic episode at a
time and in source order whatever order the encodes finish in, so every engine and
worker count writes the same bytes. Every episode carries the metadata ``task``,
``task_id``, ``suite``, ``language_instruction``, ``demo_id``, ``source_file`` and
``source_fingerprint`` (:func:`~knonik_torchrl.envs.hdf5.demo_fingerprint`: keys,
dtypes, shapes, actions and small arrays, read without a camera frame); a rerun (with
either engine) skips the episodes whose ``(source_file, demo_id, source_fingerprint)``
is already present, so an interrupted or killed conversion resumes, and a different
file of the same name (robomimic names every file ``image.hdf5``) is converted as new
episodes (:attr:`ConvertReport.differing`). Episodes written before fingerprints were
recorded match on ``(source_file, demo_id)`` and their length.

Every source file is opened and every demo checked against the first one (or the
destination's schema) from h5py's metadata before anything is encoded
(:mod:`~knonik_torchrl.envs.convert_sources`); errors name the file and demo. A file
with robomimic filter keys (``mask/train``...) records each demo's in its metadata
(``hdf5_filter_keys``); :func:`export_hdf5` writes ``mask/<name>`` back.

:func:`export_hdf5` writes LIBERO's layout back: for a lossless dataset every array
equals the source bit for bit (HDF5 attributes are restored too).

Names that come from data never become paths as they are. A source HDF5 file must hold
its arrays itself (no external or virtual links to other files; soft and hard links to
a dataset of the same file are read as that dataset); export file names derived from
metadata are reduced to one plain file name inside the output directory, and an
existing output file is replaced only with ``overwrite=True``.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import hashlib
import json
import os
import re
import time
import unicodedata
import warnings
from collections.abc import Generator, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.envs import hdf5
from knonik_torchrl.envs.codec_plan import plan_conversion
from knonik_torchrl.envs.convert_sources import (
    FILTER_KEYS,
    FINGERPRINT,
    Reference,
    ResumeIndex,
    check_demo,
    check_destination,
    check_schema,
    demo_key,
    step_specs,
    with_context,
)
from knonik_torchrl.envs.engines import check_engine
from knonik_torchrl.errors import (
    CodecError,
    CorruptEpisodeError,
    DatasetExistsError,
    EpisodeNotFoundError,
    InvalidArgumentError,
    InvalidEpisodeError,
    KnonikError,
    SchemaMismatchError,
)
from knonik_torchrl.format.io import is_url
from knonik_torchrl.format.presets import CodecPlan

__all__ = ["ConvertReport", "convert", "export_hdf5", "attrs_to_json", "attrs_from_json"]

_FILE_ATTRS = "hdf5_file_attrs"
_DEMO_ATTRS = "hdf5_demo_attrs"
_DEMO_NAME = "hdf5_demo"


# --- attribute (de)serialisation -----------------------------------------------------
def _plain(dtype: np.dtype, values: np.ndarray) -> bool:
    """Whether ``values`` of ``dtype`` read back exactly from ``tolist()`` JSON (ints,
    bools, unicode, finite floats)."""
    return dtype.kind in "biuU" or (dtype.kind == "f" and bool(np.isfinite(values).all()))


def _utf8(items: list[bytes]) -> list[str] | None:
    try:
        return [b.decode("utf-8") for b in items]
    except UnicodeDecodeError:
        return None


def _to_json(value: Any) -> Any:
    """One attribute value as JSON that :func:`_from_json` turns back into the same value
    and type: numbers and text readable, anything else (NaN, complex, raw bytes) as
    base64 of its bytes, tagged with its dtype."""
    if isinstance(value, np.ndarray | np.generic):
        array, scalar = np.asarray(value), isinstance(value, np.generic)
        tag = {"dtype": array.dtype.str} if scalar else {
            "dtype": array.dtype.str, "shape": list(array.shape)}
        if array.dtype.kind == "O":  # h5py's variable-length strings
            return {"__ndarray__": [_to_json(v) for v in array.ravel().tolist()], **tag}
        flat = array.ravel()
        if _plain(array.dtype, flat):
            return {("__npscalar__" if scalar else "__ndarray__"): array.tolist(), **tag}
        text = _utf8(flat.tolist()) if array.dtype.kind == "S" else None
        if text is not None:  # fixed-length byte strings of text
            return {"__bytes__": text[0] if scalar else text, "encoding": "utf-8", **tag}
        raw = base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")
        return {"__bytes__": raw, "encoding": "base64", **tag}
    if isinstance(value, bytes):
        text = _utf8([value])
        return text[0] if text is not None else {
            "__bytes__": base64.b64encode(value).decode("ascii"), "encoding": "base64"}
    if isinstance(value, float) and not np.isfinite(value):
        return {"__float__": repr(value)}
    return value


def _from_json(value: Any) -> Any:
    if not isinstance(value, dict):
        return value
    if "__float__" in value:
        return float(value["__float__"])
    if "__bytes__" in value:
        data, dtype = value["__bytes__"], value.get("dtype")
        if dtype is None:  # a Python bytes value
            return base64.b64decode(data)
        shape = value.get("shape")
        if value["encoding"] == "utf-8":
            items = [t.encode("utf-8") for t in (data if shape is not None else [data])]
            array = np.array(items, dtype=np.dtype(dtype))
        else:
            array = np.frombuffer(base64.b64decode(data), dtype=np.dtype(dtype)).copy()
        return array.reshape(shape) if shape is not None else array[0]
    if "__ndarray__" in value:
        dtype = np.dtype(value["dtype"])
        if dtype.kind == "O":
            objects = np.empty(len(value["__ndarray__"]), dtype=object)
            objects[:] = [_from_json(v) for v in value["__ndarray__"]]
            return objects.reshape(value["shape"])
        return np.asarray(value["__ndarray__"], dtype=dtype).reshape(value["shape"])
    if "__npscalar__" in value:
        return np.dtype(value["dtype"]).type(value["__npscalar__"])
    return value


def attrs_to_json(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """HDF5 attributes -> JSON-safe dict: numpy arrays and scalars keep their dtype and
    shape, NaN and inf, byte strings (fixed-length ``S`` arrays, non-UTF-8 bytes) and
    variable-length strings come back exactly; Python ``bytes`` of UTF-8 text are kept
    as text (``str``).

    Examples:
        >>> d = attrs_to_json({"n": np.int64(3), "v": np.array([1.5, np.nan]),
        ...                    "names": np.array([b"agentview", b"wrist"])})
        >>> json.dumps(d["v"])[:30], d["names"]["__bytes__"]
        ('{"__bytes__": "AAAAAAAA+D8AAAA', ['agentview', 'wrist'])
        >>> back = attrs_from_json(json.loads(json.dumps(d)))
        >>> back["n"].dtype, back["v"].tolist(), back["names"].tolist()
        (dtype('int64'), [1.5, nan], [b'agentview', b'wrist'])
    """
    return {str(k): _to_json(v) for k, v in attrs.items()}


def attrs_from_json(obj: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`attrs_to_json`."""
    return {k: _from_json(v) for k, v in obj.items()}


# --- sources -------------------------------------------------------------------------
def _check_plan_keys(
    plan: CodecPlan | None,
    sources: Sequence[tuple[Any, dict[str, Any], bool]],
    schema: Mapping[str, Any] | None,
    preset: Any = None,
) -> None:
    """Refuse a given codec plan naming a key the sources lack, or planning a lossy chain
    for a key ``preset`` stores bit-exact, before anything is written (the plan would be
    recorded in a new destination, and every later run would fail on it).

    Raises:
        InvalidArgumentError: names the unknown keys and the keys the sources have, or
            the key, its chain and the fix.
    """
    if plan is None or not plan.chains or not sources:
        return
    first = sources[0][0]
    if first.kind == "hdf5":
        scan = hdf5.scan_file(first.path)
        specs = dict(next(d for d in scan.demos if d.name == first.item).specs)
        where = f"{first.path!r} {first.item}"
    else:
        from knonik_torchrl.format import ArraySpec, Dataset

        specs = {k: ArraySpec(s.dtype, (1, *s.shape))
                 for k, s in Dataset(first.path).schema.items()}  # fmt: skip
        where = repr(first.path)
    keys = set(specs)
    if schema:
        keys, where = set(schema), "the destination dataset"
    if preset is not None:
        for key in sorted(set(plan.chains) & set(specs)):
            try:
                preset.policy_for(key, specs[key])
            except CodecError as exc:
                raise InvalidArgumentError(f"codec plan: {exc}; nothing was written") from None
    unknown = sorted(set(plan.chains) - keys)
    if unknown:
        raise InvalidArgumentError(
            f"codec plan: key(s) {unknown} are not in the data ({where} has keys "
            f"{sorted(keys)}); name the keys as the source stores them"
        )



@dataclass(frozen=True)
class _Source:
    """One episode to convert: an HDF5 demo or a Knonik episode."""

    kind: str  # "hdf5" or "knonik"
    path: str  # HDF5 file or Knonik dataset directory
    item: str | int  # demo group name or episode index
    source_file: str
    demo_id: int | str  # convert_sources.demo_key of the source's demo_id
    length: int | None = None  # steps, as the source's metadata says

    @property
    def label(self) -> str:
        """``'{path}' {demo}: ``, the prefix of errors about this source."""
        item = self.item if self.kind == "hdf5" else f"episode {self.item}"
        return f"{self.path!r} {item}: "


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


def _check_self_contained(path: Path) -> None:
    """Refuse an HDF5 file whose ``data`` (or ``mask``) group reads anything from outside
    the file.

    HDF5 lets a file name other files: external links, virtual datasets mapping other
    files, datasets whose raw bytes live in external files (any file, read as array
    data). A soft link or a second hard link to a dataset of the same file is read as
    that dataset (the key keeps the link's name); one to a group is refused (it can loop
    or repeat a subtree exponentially), as is a soft link whose target is missing.

    Raises:
        CorruptEpisodeError: naming the file, the object and what it points to.
    """
    import h5py

    copy = ("convert reads only arrays stored in the file itself (copy the data into the "
            "file, e.g. with h5copy, or convert the file it points to)")

    def refuse(key: str, what: str, fix: str = copy) -> CorruptEpisodeError:
        return CorruptEpisodeError(f"{str(path)!r} {key}: {what}; {fix}")

    group_link = ("convert reads only arrays stored in the file itself and follows links "
                  "only to datasets (replace the link with a copy of the group, e.g. with "
                  "h5copy, or delete it)")
    with hdf5.open_file(path) as f:
        stack: list[tuple[h5py.Group, str, str]] = [(f, "", "mask"), (f, "", "data")]
        seen: dict[Any, str] = {}
        while stack:
            group, prefix, name = stack.pop()
            key = f"{prefix}{name}"
            link = group.get(name, getlink=True)
            if link is None:  # only "data"/"mask": the reader names a missing data group
                continue
            if isinstance(link, h5py.ExternalLink):
                raise refuse(key, f"an HDF5 external link to {link.filename!r}:{link.path!r}")
            item = group.get(name)
            if isinstance(link, h5py.SoftLink):
                if item is None:
                    raise refuse(key, f"an HDF5 soft link to {link.path!r}, which does not "
                                      "exist", "delete the link or restore its target")
                if not isinstance(item, h5py.Dataset):
                    raise refuse(key, f"an HDF5 soft link to the group {link.path!r}",
                                 group_link)
                if item.file.filename != f.filename:  # its path crosses an external link
                    raise refuse(key, f"an HDF5 soft link to {link.path!r} in "
                                      f"{item.file.filename!r}")
            if item in seen:
                if isinstance(item, h5py.Dataset):
                    continue  # a dataset read twice: checked at its first link
                raise refuse(key, f"a second link to the group {seen[item]!r}", group_link)
            seen[item] = key
            if isinstance(item, h5py.Group):
                stack.extend((item, f"{key}/", child) for child in item)
            elif isinstance(item, h5py.Dataset) and item.is_virtual:
                files = sorted({m.file_name for m in item.virtual_sources()})
                raise refuse(key, f"a virtual dataset mapping {files}")
            elif isinstance(item, h5py.Dataset) and item.external:
                files = sorted({str(e[0]) for e in item.external})
                raise refuse(key, f"a dataset whose bytes are stored in external files {files}")


def _no_demos(scan: hdf5.FileScan) -> EpisodeNotFoundError:
    held = list(scan.groups[:10]) + (["..."] if len(scan.groups) > 10 else [])
    has = f"its data group holds {held}" if held else "its data group is empty"
    return EpisodeNotFoundError(
        f"{scan.path!r} holds no demo group: {has}; expected data/demo_<i> groups "
        "(robomimic/LIBERO layout): rename them demo_0, demo_1, ... or move the file out "
        "of the source"
    )


def _hdf5_sources(
    src: Path, schema: Mapping[str, Any] | None
) -> Iterator[tuple[_Source, dict[str, Any], bool]]:
    """Every demo of every file, each checked (from h5py metadata) before any is yielded,
    so a bad file or demo fails before anything is encoded."""
    files = hdf5.iter_hdf5_files(src)
    root = src if src.is_dir() else src.parent
    scans = []
    for f in files:
        _check_self_contained(f)
        scan = hdf5.scan_file(f)
        if not scan.demos:
            raise _no_demos(scan)
        scans.append(scan)
    reference = None if not schema else Reference(schema, "the destination dataset's schema")
    out = []
    for f, scan in zip(files, scans, strict=True):
        fields = _task_fields(scan.attrs, f)
        rel = str(f.relative_to(root))
        for k, demo in enumerate(scan.demos):
            length = check_demo(str(f), demo, reference)
            if reference is None:
                reference = Reference(step_specs(demo), f"{str(f)!r} {demo.name} (the first demo)")
            meta = {
                **fields,
                "demo_id": int(demo.name.split("_")[1]),
                "source_file": rel,
                _DEMO_NAME: demo.name,
                FINGERPRINT: demo.fingerprint,
            }
            if scan.filter_keys:  # robomimic's mask/<name>: restored by export_hdf5
                meta[FILTER_KEYS] = list(demo.filter_keys)
            if k == 0:  # once per source file, so the manifest stays small
                meta[_FILE_ATTRS] = attrs_to_json(scan.attrs)
            source = _Source("hdf5", str(f), demo.name, rel, meta["demo_id"], length)
            out.append((source, meta, True))
    yield from out


def _knonik_sources(
    src: Path, schema: Mapping[str, Any] | None
) -> Iterator[tuple[_Source, dict[str, Any], bool]]:
    from knonik_torchrl.format import Dataset

    ds = Dataset(src)
    if len(ds) and schema:
        check_schema(ds.schema, Reference(schema, "the destination dataset's schema"),
                     f"{str(src)!r}: ")
    for i in range(len(ds)):
        info = ds.episode(i)
        meta = dict(info.metadata)
        meta.setdefault("source_file", src.name)
        meta.setdefault("demo_id", i)
        meta.setdefault(FINGERPRINT, f"knk:{info.checksum}")  # kept when it came from HDF5
        source = _Source("knonik", str(src), i, str(meta["source_file"]),
                         demo_key(meta["demo_id"]), int(info.length))
        yield source, meta, False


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


def _encode_job(args: tuple[_Source, dict[str, Any], bool, Any]) -> tuple[Any, float]:
    from knonik_torchrl.format import encode_episode

    source, meta, with_attrs, preset = args
    t0 = time.perf_counter()
    try:
        if with_attrs:
            demo_attrs = hdf5.read_demo_attrs(source.path, str(source.item))
            meta = {**meta, _DEMO_ATTRS: attrs_to_json(demo_attrs)}
        encoded = encode_episode(_read_arrays(source), preset=preset, metadata=meta)
    except KnonikError as exc:  # name the file and demo, keep the class
        named = with_context(exc, source.label)
        if named is exc:
            raise
        raise named from exc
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
    engine: str = "local"  # where the episodes were encoded: "local" or "ray"
    codec_plan: dict[str, Any] | None = None  # CodecPlan.to_json() of the plan used, if any
    # "file:demo" of source demos whose source_file and demo_id an episode already had,
    # with other content (another file of the same name): converted as new episodes
    differing: list[str] = dataclasses.field(default_factory=list)

    @property
    def episodes_per_second(self) -> float:
        return self.episodes / self.seconds if self.seconds else 0.0

    @property
    def mb_per_second(self) -> float:
        """Decoded (raw) megabytes converted per second."""
        return self.raw_bytes / 1e6 / self.seconds if self.seconds else 0.0

    def summary(self) -> str:
        ratio = self.raw_bytes / self.encoded_bytes if self.encoded_bytes else 0.0
        if not self.encoded_bytes:
            size = "nothing encoded"
        elif ratio >= 1:
            size = f"{ratio:.1f}x smaller than raw"
        else:
            size = f"{1 / ratio:.2f}x larger than raw"
        return (
            f"converted {self.episodes} episodes ({self.skipped} already present) in "
            f"{self.seconds:.1f} s ({self.engine}): {self.episodes_per_second:.2f} episodes/s, "
            f"{self.mb_per_second:.1f} MB/s raw\n"
            f"bytes: source on disk {self.source_bytes / 1e6:.1f} MB, raw arrays "
            f"{self.raw_bytes / 1e6:.1f} MB -> encoded {self.encoded_bytes / 1e6:.1f} MB "
            f"({size})"
        ) + _differing_summary(self.differing) + _plan_summary(self.codec_plan)


def _differing_summary(differing: list[str]) -> str:
    if not differing:
        return ""
    more = f" and {len(differing) - 5} more" if len(differing) > 5 else ""
    return (
        f"\n{len(differing)} source demo(s) have the source_file and demo_id of an episode "
        f"already present but other content (source_fingerprint): converted as new "
        f"episodes: {differing[:5]}{more}"
    )


def _plan_summary(plan: dict[str, Any] | None) -> str:
    if plan is None:
        return ""
    lines = CodecPlan.from_json(plan).describe().replace("\n", "\n  ")
    return f"\ncodec plan ({plan['source']}):\n  {lines}"


def _disk_bytes(src: Path) -> int:
    from knonik_torchrl.format import Dataset, is_dataset

    if is_dataset(src):
        return int(Dataset(src).nbytes)
    return sum(f.stat().st_size for f in hdf5.iter_hdf5_files(src))


def convert(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    preset: str = "lossless",
    workers: int = 1,
    progress: bool = True,
    engine: str = "local",
    ray_address: str | None = None,
    codec_plan: str | Mapping[str, Any] | CodecPlan = "auto",
    plan_episodes: int = 3,
    storage_options: Mapping[str, Any] | None = None,
) -> ConvertReport:
    """Convert LIBERO/robomimic HDF5 (a file or a directory) or a Knonik dataset.

    Args:
        src: an HDF5 file, a directory of HDF5 files, or a Knonik dataset directory (a
            local path: a URL is refused).
        dst: the Knonik dataset to create or resume.

    Keyword Args:
        preset: ``"lossless"``, ``"lossy"``, ``"ultra"`` or any registered preset.
        workers: encoding processes (``engine="ray"``: the CPUs of the local Ray
            instance started when no ``ray_address`` is given).
        progress: show a tqdm bar.
        engine: ``"local"`` (this machine's processes) or ``"ray"`` (one Ray task per
            episode; :mod:`~knonik_torchrl.envs.engines`). The dataset written is the
            same, bit for bit.
        ray_address: the Ray cluster to run on (``"auto"``, ``"ray://head:10001"``...);
            ``None`` starts a local instance. Its nodes read ``src`` at the same path.
        codec_plan: how camera codecs are chosen (:mod:`~knonik_torchrl.envs.codec_plan`):
            ``"auto"`` (the plan ``dst`` records, else the chains its episodes use, else
            a full search on ``plan_episodes`` sample episodes, then one encode per
            stream; a new dataset records its plan), ``"search"`` (every candidate on
            every episode, as before), or ``{key: chain}`` / a ``CodecPlan``.
        plan_episodes: sample episodes an ``"auto"`` plan is chosen on.
        storage_options: options of ``dst``'s filesystem when it is a URL (``s3://``...;
            see :class:`~knonik_torchrl.format.Dataset`). ``src`` is read locally.

    Returns:
        A :class:`ConvertReport` (episodes, bytes before/after, throughput, codec plan).

    Raises:
        EpisodeNotFoundError: ``src`` does not exist or holds nothing to convert.
        ValueError: ``dst`` already holds a dataset written with another preset; an
            unknown ``engine``; ``ray_address`` without ``engine="ray"``; an unknown
            ``codec_plan``.
        CodecError: ``codec_plan`` gives a lossy chain to a lossless preset.
        DependencyUnavailableError: ``engine="ray"`` and Ray is not installed.
    """
    from tqdm import tqdm

    from knonik_torchrl.format import Dataset, DatasetWriter, get_preset, is_dataset

    started = time.perf_counter()

    check_engine(engine, ray_address)  # before anything is written
    if is_url(src):  # Path() would turn s3://b/ds into s3:/b/ds
        raise InvalidArgumentError(
            f"{os.fspath(src)!r}: convert reads its source from a local path (an HDF5 file, "
            "a directory of them or a Knonik dataset); copy a dataset from a store to a "
            "local directory first (DST may be a URL, with --storage-options)"
        )
    srcp, dstp = Path(src), (os.fspath(dst) if is_url(dst) else Path(dst))
    remote: dict[str, Any] = {"storage_options": storage_options}
    if not srcp.exists():
        raise EpisodeNotFoundError(
            f"{str(srcp)!r} does not exist; expected an HDF5 file, a directory of them or "
            "a Knonik dataset"
        )
    if isinstance(dstp, Path) and srcp.resolve() == dstp.resolve():
        raise InvalidArgumentError(
            f"source and destination are the same directory {str(srcp)!r}; convert into "
            "another directory"
        )
    check_destination(dstp, storage_options)  # a file, or holding something else: refuse now
    existing, writer = None, None
    if is_dataset(dstp, **remote):
        existing = Dataset(dstp, **remote)
        if existing.preset != preset:
            raise SchemaMismatchError(
                f"{str(dstp)!r} holds a dataset written with preset {existing.preset!r}, "
                f"not {preset!r}; convert into a new directory or pass --preset "
                f"{existing.preset}"
            )
    schema = dict(existing.schema) if existing is not None and len(existing) else None
    # every source file opened and every demo checked before anything is encoded
    sources = list(_knonik_sources(srcp, schema) if is_dataset(srcp)
                   else _hdf5_sources(srcp, schema))
    if existing is not None:
        writer = DatasetWriter(dstp, preset=None, append=True, **remote)  # its recorded plan
    report = ConvertReport(source_bytes=_disk_bytes(srcp), engine=engine)
    jobs = _pending_jobs(sources, existing, preset, report)
    bar = tqdm(total=len(jobs), desc=f"convert ({preset}, {engine})", unit="ep",
               disable=not progress)
    try:
        run = plan_conversion(
            _encode_job, jobs, get_preset(preset), codec_plan, existing=existing,
            recorded=None if writer is None else writer.preset, plan_episodes=plan_episodes,
            label=lambda job: f"{job[0].source_file}:{job[0].item}", engine=engine,
            workers=workers, ray_address=ray_address)
    except BaseException:
        bar.close()
        raise
    if codec_plan != "auto":  # a given plan: its keys must be the sources' (typos)
        _check_plan_keys(run.plan, sources, schema, run.preset)
    report.codec_plan = None if run.plan is None else run.plan.to_json()
    if writer is None:  # a new dataset records the plan in its manifest (preset_config)
        writer = DatasetWriter(dstp, preset=run.preset, **remote)
    results = run.results(_encode_job, jobs, engine=engine, workers=workers,
                          ray_address=ray_address)
    commit_in_order(results, writer, report, bar, labels=[job[0].label for job in jobs])
    if is_dataset(srcp):
        _carry_quarantine(srcp, dstp, remote)
    report.seconds = time.perf_counter() - started  # the sample's search included
    return report


def _carry_quarantine(src: Path, dst: Path | str, remote: Mapping[str, Any]) -> None:
    """A Knonik source's quarantine list follows its episodes into ``dst`` (matched by
    source fingerprint, as resume matches them; entries are only added: a release in the
    source is not undone in ``dst``), so curated-out episodes stay out of training."""
    from knonik_torchrl.format import Dataset

    source = Dataset(src)
    prints = {str(source.episode(i).metadata.get(FINGERPRINT, f"knk:{source.episode(i).checksum}"))
              for i in source.quarantined}  # fmt: skip
    if not prints:
        return
    out = Dataset(dst, **remote)
    add = [i for i in range(len(out)) if out.episode(i).metadata.get(FINGERPRINT) in prints]
    if add:
        out.update_quarantine(add=add)


def _pending_jobs(
    sources: list[tuple[_Source, dict[str, Any], bool]], existing: Any, preset: str,
    report: ConvertReport,
) -> list[tuple[_Source, dict[str, Any], bool, str]]:
    """The encode jobs of the sources ``existing`` does not hold yet (resume: the
    :class:`~knonik_torchrl.envs.convert_sources.ResumeIndex` rule); counts the skipped
    ones and names the differing ones in ``report``."""
    resume = ResumeIndex() if existing is None else ResumeIndex.of(existing)
    jobs = []
    for source, meta, with_attrs in sources:
        state = resume.decide(source.source_file, source.demo_id, meta.get(FINGERPRINT),
                              source.length)
        if state == "present":
            report.skipped += 1
            continue
        if state == "differs":
            report.differing.append(f"{source.path}:{source.item}")
        # Workers (a Ray node's included) open the sources by absolute path.
        jobs.append((dataclasses.replace(source, path=os.path.abspath(source.path)), meta,
                     with_attrs, preset))
    return jobs


def commit_in_order(
    results: Generator[tuple[Any, float], None, None], writer: Any, report: ConvertReport,
    bar: Any, *, labels: list[str] | None = None,
) -> ConvertReport:
    """Commit ``(encoded, seconds)`` results as they come (in source order, one atomic
    commit each: a killed run leaves a prefix to resume); fill ``report``; close
    ``results``, ``writer`` and the tqdm ``bar``. ``labels[i]`` (``"'{path}' {demo}: "``)
    prefixes an error the writer raises for result ``i``."""
    from knonik_torchrl.format import Dataset

    added: list[int] = []
    t0 = time.perf_counter()
    try:
        with contextlib.closing(results), writer:
            for k, (encoded, _) in enumerate(results):
                try:
                    added.append(writer.add_encoded(encoded))
                except KnonikError as exc:
                    named = exc if labels is None else with_context(exc, labels[k])
                    if named is exc:
                        raise
                    raise named from exc
                report.episodes += 1
                report.raw_bytes += int(encoded.raw_nbytes)
                bar.update(1)
                bar.set_postfix(MBps=f"{report.raw_bytes / 1e6 / (time.perf_counter() - t0):.2f}")
    finally:
        bar.close()
    report.seconds = time.perf_counter() - t0
    if added:
        out = Dataset(writer.path, storage_options=getattr(writer, "storage_options", None))
        report.encoded_bytes = sum(out.episode(i).nbytes for i in added)
    return report


# --- export --------------------------------------------------------------------------
_MAX_NAME_BYTES = 200  # file systems allow 255; write_demos adds ".<name>.tmp-<pid>"
_HDF5_SUFFIXES = (".hdf5", ".h5")
_DEMO_GROUP = re.compile(r"demo_[0-9]+")


def _fit_name(stem: str, suffix: str, tag: str = "") -> str:
    """``stem + tag + suffix``, the stem cut (at a character) to fit ``_MAX_NAME_BYTES``."""
    budget = _MAX_NAME_BYTES - len((tag + suffix).encode("utf-8"))
    stem = stem.encode("utf-8")[:budget].decode("utf-8", "ignore").rstrip()
    return f"{stem}{tag}{suffix}"


def _export_file_name(raw: object) -> str | None:
    """The plain file name an export writes for ``raw`` (e.g. a ``source_file``), or None.

    Keeps the last path component (``/`` and ``\\`` both separate) that is not ``.``
    or ``..``; replaces characters of Unicode category C (control, NUL, format,
    surrogate, private use, unassigned) by ``_``; strips surrounding white space and
    leading dots (no hidden files); appends ``.hdf5`` unless the name ends in ``.hdf5``
    or ``.h5``; cuts a name over 200 UTF-8 bytes short and appends a hash of the whole
    ``raw``. None when nothing is left.

    Examples:
        >>> _export_file_name("libero_object/pick_up_the_soup_demo.hdf5")
        'pick_up_the_soup_demo.hdf5'
        >>> _export_file_name("../../escaped.hdf5"), _export_file_name("/etc/x\\x00y")
        ('escaped.hdf5', 'x_y.hdf5')
        >>> _export_file_name(".."), _export_file_name("")
        (None, None)
    """
    text = str(raw).replace("\\", "/")
    parts = [p for p in text.split("/") if p not in ("", ".", "..")]
    if not parts:
        return None
    name = "".join("_" if unicodedata.category(c)[0] == "C" else c for c in parts[-1])
    name = re.sub(r"^[\s.]+|\s+$", "", name)  # no hidden file, no "." or ".."
    if not name:
        return None
    if Path(name).suffix not in _HDF5_SUFFIXES:
        name += ".hdf5"
    if len(name.encode("utf-8")) > _MAX_NAME_BYTES:
        suffix = Path(name).suffix
        digest = hashlib.sha256(str(raw).encode("utf-8", "surrogatepass")).hexdigest()[:12]
        name = _fit_name(name[: -len(suffix)], suffix, f"-{digest}")
    return name


def _name_candidates(meta: Mapping[str, Any]) -> list[tuple[str, str]]:
    """``(field, file name wanted)`` in order of preference; the first is the group key."""
    out = []
    if meta.get("source_file"):
        out.append(("source_file", str(meta["source_file"])))
    if meta.get("task"):
        out.append(("task", f"{meta['task']}_demo.hdf5"))
    task_id = meta.get("task_id")
    if isinstance(task_id, int) and not isinstance(task_id, bool):
        out.append(("task_id", f"task_{task_id:02d}.hdf5"))
    out.append(("default", "episodes_demo.hdf5"))
    return out


@dataclass(frozen=True)
class _ExportFile:
    """One output file of :func:`export_hdf5`: its name and the episodes it holds."""

    name: str
    indices: tuple[int, ...]
    field: str  # the metadata field that grouped these episodes ("source_file", "task", ...)
    value: str  # that field's value, as the metadata holds it
    reason: str = ""  # why ``name`` differs from the name the metadata asks for


def _fold(name: str) -> str:
    """Collision key: names that are one file on a case-insensitive or normalising FS."""
    return unicodedata.normalize("NFC", name).casefold()


def _plan_export(metas: list[Mapping[str, Any]]) -> list[_ExportFile]:
    """Group episodes into output files with distinct plain names (pure: no I/O).

    Episodes sharing the first of their :func:`_name_candidates` share a file, as they
    always did. Groups whose wanted name is already a plain file name claim it first;
    the others get the first candidate that sanitises to a name, made unique with
    ``-2``, ``-3``... Files come in order of first appearance.
    """
    groups: dict[str, list[int]] = {}
    for i, meta in enumerate(metas):
        groups.setdefault(_name_candidates(meta)[0][1], []).append(i)
    wanted: dict[str, str] = {}
    for raw, indices in groups.items():
        sanitised = map(_export_file_name, (c[1] for c in _name_candidates(metas[indices[0]])))
        wanted[raw] = next(n for n in sanitised if n)  # the default candidate always is one
    taken: set[str] = set()
    names: dict[str, str] = {}
    for raw, name in wanted.items():  # honest names first
        if name == raw and _fold(name) not in taken:
            names[raw] = name
            taken.add(_fold(name))
    files = []
    for raw, name in wanted.items():
        if raw not in names:
            suffix = Path(name).suffix
            unique, n = name, 2
            while _fold(unique) in taken:
                unique, n = _fit_name(name[: -len(suffix)], suffix, f"-{n}"), n + 1
            names[raw] = unique
            taken.add(_fold(unique))
        if name != raw:
            reason = "is not a plain file name"
        elif names[raw] != raw:
            reason = "names the same file as another group"
        else:
            reason = ""
        meta = metas[groups[raw][0]]
        field = _name_candidates(meta)[0][0]
        value = str(meta[field]) if field in ("source_file", "task") else raw
        files.append(_ExportFile(names[raw], tuple(groups[raw]), field, value, reason))
    return files


def _demo_names(metas: list[tuple[int, Mapping[str, Any]]]) -> tuple[list[str], list[str]]:
    """The ``data/demo_<n>`` group of each episode of one file, and why it was changed.

    ``hdf5_demo`` (the group name recorded at conversion), else ``demo_<demo_id>`` (a
    ``demo_id`` that is itself ``"demo_<digits>"`` is the name), else ``demo_<episode
    index>``; a name that is not ``demo_<digits>`` falls through to the next, and a name
    taken by an earlier episode moves past the largest one.
    """
    wanted, notes = [], []
    for i, meta in metas:
        demo_id = str(meta.get("demo_id", i))
        by_id = demo_id if _DEMO_GROUP.fullmatch(demo_id) else f"demo_{demo_id}"
        original = str(meta.get(_DEMO_NAME, by_id))
        for name in (original, by_id, f"demo_{i}"):
            if _DEMO_GROUP.fullmatch(name):
                break
        wanted.append(name)
        notes.append("" if name == original else f"{original!r} is not a demo group name")
    used: set[str] = set()
    duplicates = []
    for k, name in enumerate(wanted):
        if name in used:
            duplicates.append(k)
        used.add(name)
    free = max(int(n.split("_")[1]) for n in used) + 1
    for k in duplicates:
        notes[k] = f"{wanted[k]!r} is taken by another episode of the file"
        wanted[k], free = f"demo_{free}", free + 1
    return wanted, notes


def _filter_key_masks(metas: list[Mapping[str, Any]], demos: list[str]) -> dict[str, list[str]]:
    """robomimic's ``mask/<name>`` of one exported file: for each filter key recorded in
    the episodes' ``hdf5_filter_keys``, the demo groups written for them, in file order.

    Examples:
        >>> _filter_key_masks([{"hdf5_filter_keys": ["train"]}, {"hdf5_filter_keys": ["valid"]},
        ...                    {"hdf5_filter_keys": ["train"]}, {}], ["demo_0", "demo_3", "demo_5", "demo_6"])
        {'train': ['demo_0', 'demo_5'], 'valid': ['demo_3']}
    """  # noqa: E501
    masks: dict[str, list[str]] = {}
    for meta, demo in zip(metas, demos, strict=True):
        names = meta.get(FILTER_KEYS)
        for name in names if isinstance(names, list) else ():
            masks.setdefault(str(name), []).append(demo)
    return masks


def _exists_error(path: Path, others: int = 0) -> DatasetExistsError:
    more = f" (and {others} more output file(s) in {str(path.parent)!r})" if others else ""
    return DatasetExistsError(
        f"{str(path)!r} already exists{more}; not replacing it: pass --overwrite "
        "(overwrite=True) to replace existing exports, or export into an empty directory"
    )


def export_hdf5(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    progress: bool = True,
    storage_options: Mapping[str, Any] | None = None,
) -> list[Path]:
    """Write a Knonik dataset back to LIBERO's HDF5 layout, one file per source file.

    Episodes are grouped by their ``source_file`` metadata (else ``task``, else
    ``task_id`` as ``task_XX.hdf5``) and written as ``data/demo_<demo_id>``; the HDF5
    attributes recorded at conversion are restored, and so are robomimic's filter keys
    (``mask/<name>``, from each episode's ``hdf5_filter_keys``, listing the demo groups
    written). For a lossless dataset every array is bit-exact.

    Every file lands directly in ``dst``: a name that is not one plain file name
    (``..``, an absolute path, separators, control characters, over 200 bytes) is
    reduced to one (see :func:`_export_file_name`) with a warning, and groups whose
    names collide (also case-insensitively) get ``-2``, ``-3``... Two episodes of one
    file with the same demo group keep both (the later one renamed, with a warning).

    Args:
        src: a Knonik dataset directory.
        dst: output directory.

    Keyword Args:
        overwrite: replace output files that already exist. Without it nothing is
            written when any output file (or a link at its name) exists.
        progress: show a tqdm bar.
        storage_options: options of ``src``'s filesystem when it is a URL (``s3://``...).

    Returns:
        The written files.

    Raises:
        EpisodeNotFoundError: ``src`` is not a Knonik dataset.
        DatasetExistsError: an output file exists and ``overwrite`` is False.
    """
    from tqdm import tqdm

    from knonik_torchrl.format import MANIFEST, Dataset, is_dataset

    srcp, dstp = (os.fspath(src) if is_url(src) else Path(src)), Path(dst)
    if not is_dataset(srcp, storage_options=storage_options):
        raise EpisodeNotFoundError(
            f"{str(srcp)!r} is not a Knonik dataset (no {MANIFEST}); expected the "
            "output of `knonik convert`"
        )
    ds = Dataset(srcp, storage_options=storage_options)
    metas = [ds.episode(i).metadata for i in range(len(ds))]
    files = _plan_export(metas)
    for out in files:
        if out.reason:
            warnings.warn(
                f"{str(srcp)!r} episodes {list(out.indices[:5])}"
                f"{'...' if len(out.indices) > 5 else ''}: {out.field} {out.value!r} "
                f"{out.reason}; exporting them to {str(dstp / out.name)!r}",
                stacklevel=2,
            )
    if not overwrite:
        existing = [dstp / f.name for f in files if os.path.lexists(dstp / f.name)]
        if existing:
            raise _exists_error(existing[0], len(existing) - 1)
    written = []
    bar = tqdm(total=len(ds), desc="export-hdf5", unit="ep", disable=not progress)
    try:
        for out in files:
            path = dstp / out.name
            demo_names, notes = _demo_names([(i, metas[i]) for i in out.indices])
            file_attrs: dict[str, Any] = {}
            demos: dict[str, tuple[dict[str, np.ndarray], dict[str, Any]]] = {}
            masks = _filter_key_masks([metas[i] for i in out.indices], demo_names)
            for i, demo, note in zip(out.indices, demo_names, notes, strict=True):
                m = metas[i]
                if note:
                    warnings.warn(
                        f"{str(srcp)!r} episode {i}: demo group {note}; writing it as "
                        f"data/{demo} of {str(path)!r}",
                        stacklevel=2,
                    )
                if _FILE_ATTRS in m:
                    file_attrs = attrs_from_json(m[_FILE_ATTRS])
                demo_attrs = attrs_from_json(m.get(_DEMO_ATTRS, {}))
                # robomimic's SequenceDataset reads each demo's length from num_samples
                demo_attrs.setdefault("num_samples", np.int64(ds.episode(i).length))
                demos[demo] = (ds.read_episode(i), demo_attrs)
                bar.update(1)
            if not file_attrs:
                first = metas[out.indices[0]]
                file_attrs = {
                    k: first[k]
                    for k in ("task", "suite", "language_instruction")
                    if first.get(k) is not None
                }
            try:
                written.append(hdf5.write_demos(path, demos, file_attrs=file_attrs,
                                                overwrite=overwrite, masks=masks))
            except DatasetExistsError:  # created since the check above
                raise _exists_error(path) from None
    finally:
        bar.close()
    return written
