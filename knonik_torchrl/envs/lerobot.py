"""LeRobot v3 datasets in and out: :func:`import_lerobot` and :func:`export_lerobot`.

**Import** (``knonik convert SRC DST`` when ``SRC/meta/info.json`` exists): every episode
of a local LeRobot v3 dataset becomes one Knonik episode. Feature names become keys with
``.`` -> ``/`` (``observation.images.front`` -> ``observation/images/front``,
``action`` -> ``action``); ``rename={feature: key}`` overrides a name, and two features
that would share a key (``a.b`` and ``a/b``) or a key layout the storage cannot hold
(``observation.state`` next to ``observation.state.vel``) are refused naming the rename
that fixes them. Cameras (``video`` features) are decoded with PyAV from the mp4 files
at exactly the times LeRobot's own loader reads them — ``from_timestamp`` of the
episode's row in ``meta/episodes`` plus each frame's ``timestamp`` — to ``(T, H, W, 3)``
uint8 RGB (``image`` features from their PNG/JPEG bytes); numeric columns keep their
declared dtype and shape (shape ``(1,)`` columns become ``(T,)`` arrays), ``timestamp``
and ``frame_index`` included. ``index``, ``episode_index`` and ``task_index`` become
metadata: ``task`` / ``language_instruction`` (the episode's first task string),
``tasks`` (all, in order of appearance; when any episode has several, every episode
gets a per-step ``task_index`` key holding positions in its ``tasks``), ``task_id``
(LeRobot's index of the first task), ``episode_index``,
``demo_id`` (= episode index), ``source_file`` (the dataset directory's name), ``fps``,
string features under ``lerobot_strings``, and on episode 0 the whole source
``info.json`` (``lerobot_info``) with the name mapping (``lerobot_keys``). With the
``lossless`` preset the decoded frames are kept bit for bit. As ``convert`` does, the
episodes are encoded in ``workers`` processes and a rerun resumes, skipping the
``(source_file, demo_id)`` pairs already present.

:func:`export_lerobot` (``knonik export-lerobot``) writes the other way; see
:mod:`~knonik_torchrl.envs.lerobot_export`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Generator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from knonik_torchrl.envs import lerobot_meta as meta
from knonik_torchrl.envs import lerobot_video as video
from knonik_torchrl.envs.convert import ConvertReport, commit_in_order
from knonik_torchrl.envs.convert_sources import (
    FINGERPRINT,
    ResumeIndex,
    check_destination,
)
from knonik_torchrl.envs.engines import check_engine, run_in_order
from knonik_torchrl.envs.lerobot_export import export_lerobot
from knonik_torchrl.errors import (
    CorruptEpisodeError,
    EpisodeNotFoundError,
    InvalidArgumentError,
    SchemaMismatchError,
)

__all__ = ["export_lerobot", "import_lerobot", "is_lerobot_dataset"]

is_lerobot_dataset = meta.is_lerobot_dataset



# --- import: one episode per job ---------------------------------------------------------
@dataclass(frozen=True)
class _ImportJob:
    """Everything a worker needs to read and encode one LeRobot episode (plain data)."""

    root: str
    row: dict[str, Any]  # the episode's meta/episodes row
    data_file: str
    videos: dict[str, str]  # feature name -> mp4 file
    features: dict[str, dict[str, Any]]
    keys: dict[str, str]  # feature name -> Knonik key
    tasks: dict[int, str]
    preset: str
    tolerance_s: float
    task_key: bool  # store a per-step 'task_index' key (some episode has several tasks)
    metadata: dict[str, Any] = field(default_factory=dict)


def _flat_values(column: Any, where: str) -> tuple[Any, int]:
    """The innermost values of a (nested) list column and how many values per row."""
    import pyarrow as pa

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if isinstance(arr.type, pa.ExtensionType):
        arr = arr.storage
    per_row = 1
    while pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or (
            pa.types.is_fixed_size_list(arr.type)):
        if arr.null_count:
            break
        lengths = np.asarray(arr.value_lengths())
        if len(lengths) and (lengths != lengths[0]).any():
            raise CorruptEpisodeError(f"{where}: rows hold lists of different lengths "
                                      f"{sorted(set(lengths.tolist()))[:5]}")
        per_row *= int(lengths[0]) if len(lengths) else 0
        arr = arr.flatten()
    if arr.null_count:
        raise CorruptEpisodeError(f"{where}: {arr.null_count} missing (null) values; every "
                                  "frame needs a value")
    return arr, per_row


def _stored_dtype(arrow_type: Any) -> np.dtype | None:
    """The numpy dtype of a numeric or bool Arrow type, else ``None`` (strings, dates...)."""
    import pyarrow as pa

    if not (pa.types.is_integer(arrow_type) or pa.types.is_floating(arrow_type)
            or pa.types.is_boolean(arrow_type)):  # fmt: skip
        return None
    return np.dtype(arrow_type.to_pandas_dtype())


def _exact_cast(stored: np.dtype, declared: np.dtype) -> bool:
    """Whether every ``stored`` value is exactly a ``declared`` value (an exact widening).

    numpy's "safe" casts, less int64/uint64 -> float64 (53-bit mantissa).

    Examples:
        >>> [_exact_cast(np.dtype(a), np.dtype(b)) for a, b in [
        ...     ("float32", "float64"), ("float64", "float32"), ("int16", "float32"),
        ...     ("int64", "float64"), ("bool", "uint8"), ("int64", "int32")]]
        [True, False, True, False, True, False]
    """
    if not np.can_cast(stored, declared, casting="safe"):
        return False
    if stored.kind in "iu" and declared.kind == "f":
        return stored.itemsize * 8 - (stored.kind == "i") <= np.finfo(declared).nmant + 1
    return True


def _column_array(table: Any, name: str, ft: Mapping[str, Any], where: str) -> np.ndarray:
    """A numeric feature's column as ``(T, *shape)`` (``(T,)`` for shape ``(1,)``)."""
    import pyarrow as pa

    if name not in table.column_names:
        raise CorruptEpisodeError(f"{where}: no column {name!r}, which meta/info.json lists "
                                  "as a feature; re-create the data file with LeRobot")
    shape = tuple(ft["shape"])
    values, per_row = _flat_values(table[name], f"{where} column {name!r}")
    if per_row != int(np.prod(shape)):
        raise CorruptEpisodeError(
            f"{where} column {name!r}: rows hold {per_row} values, meta/info.json declares "
            f"shape {list(shape)}; fix the feature's shape"
        )
    dtype = np.dtype(ft["dtype"])
    stored = _stored_dtype(values.type)
    if stored is None or not _exact_cast(stored, dtype):
        shown = values.type if stored is None else stored
        raise CorruptEpisodeError(
            f"{where} column {name!r}: stored as {shown}, meta/info.json declares {dtype}; "
            f"reading it as {dtype} would change values, so it is refused: declare the "
            f"column's dtype as {shown} in meta/info.json (or re-create the data file)"
        )
    try:
        data = values.cast(pa.from_numpy_dtype(dtype)).to_numpy(zero_copy_only=False)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
        raise CorruptEpisodeError(f"{where} column {name!r}: cannot read it as {dtype} "
                                  f"({exc}); fix the feature's dtype") from None
    rows = len(table)
    return data.reshape((rows,) if shape == (1,) else (rows, *shape))


def _camera_shape(ft: Mapping[str, Any]) -> tuple[int, int, int]:
    shape = list(ft["shape"])
    channels_first = list(ft.get("names") or [])[:1] == ["channels"]
    if channels_first or (shape[0] == 3 and shape[2] != 3):
        shape = [shape[1], shape[2], shape[0]]
    return int(shape[0]), int(shape[1]), 3


def _read_rows(job: _ImportJob) -> Any:
    import pyarrow.parquet as pq

    row = job.row
    episode = row["episode_index"]
    where = f"{job.data_file!r} episode {episode}"
    try:
        table = pq.read_table(job.data_file, filters=[("episode_index", "=", episode)])
    except FileNotFoundError:
        raise EpisodeNotFoundError(f"{where}: the data file does not exist; meta/episodes "
                                   "points at it (data/chunk_index, data/file_index)") from None
    except Exception as exc:  # ArrowInvalid, OSError, ...
        raise CorruptEpisodeError(f"{where}: cannot read the data file ({exc})") from None
    if len(table) != row["length"]:
        raise CorruptEpisodeError(
            f"{where}: {len(table)} frames in the data file, meta/episodes says length "
            f"{row['length']}; the files do not belong together"
        )
    if "index" in table.column_names:
        index = np.asarray(table["index"].to_numpy(zero_copy_only=False))
        start = row["dataset_from_index"]
        if not np.array_equal(index, np.arange(start, start + len(table))):
            raise CorruptEpisodeError(
                f"{where}: column 'index' is not {start}..{start + len(table) - 1} in order "
                "(dataset_from_index..dataset_to_index - 1), which LeRobot's loader relies on"
            )
    return table


def _episode_tasks(job: _ImportJob, table: Any, where: str) -> tuple[list[str], np.ndarray]:
    """The episode's task strings in order of appearance, and each frame's position in it."""
    if "task_index" not in table.column_names:
        raise CorruptEpisodeError(f"{where}: no 'task_index' column; LeRobot writes one")
    indices = np.asarray(table["task_index"].to_numpy(zero_copy_only=False), dtype=np.int64)
    unknown = sorted(set(indices.tolist()) - set(job.tasks))
    if unknown:
        raise CorruptEpisodeError(
            f"{where}: task_index {unknown[:5]} not in meta/tasks.parquet (indices "
            f"{sorted(job.tasks)[:10]}); the files do not belong together"
        )
    order, positions = np.unique(indices, return_index=True)
    first = order[np.argsort(positions)]
    position = {int(t): k for k, t in enumerate(first)}
    return [job.tasks[int(t)] for t in first], np.array([position[int(t)] for t in indices])


#: How far (relative) the median timestamp step may lie from ``1 / fps``: float32
#: timestamps jitter by far less, a wrong fps (10 vs 15, 30 vs 25) by far more.
FPS_TOLERANCE = 0.01


def _check_fps(stamps: np.ndarray, fps: float, info: Path, where: str) -> None:
    """Refuse an episode whose timestamps advance at another rate than info.json's fps."""
    if len(stamps) < 2:
        return
    step = float(np.median(np.diff(np.asarray(stamps, dtype=np.float64))))
    if abs(step * fps - 1.0) > FPS_TOLERANCE:
        rate = f"{1.0 / step:.6g} fps" if step > 0 else "no frame rate"
        raise CorruptEpisodeError(
            f"{str(info)!r}: fps is {fps:g} (a step of {1.0 / fps:.6f} s), but {where} "
            f"column 'timestamp' advances by a median {step:.6f} s per frame ({rate}); "
            "fix fps in meta/info.json (or the timestamp column)"
        )


def _images(cells: Sequence[Any], shape: tuple[int, int, int], where: str) -> np.ndarray:
    """The frames of an ``image`` column, each checked against the declared shape.

    Raises:
        CorruptEpisodeError: a frame of another size than meta/info.json declares.
    """
    out = np.empty((len(cells), *shape), dtype=np.uint8)
    for k, cell in enumerate(cells):
        image = video.decode_image((cell or {}).get("bytes") or b"", where=f"{where} frame {k}")
        if image.shape != shape:
            raise CorruptEpisodeError(
                f"{where} frame {k}: the image is {image.shape[0]}x{image.shape[1]}, the "
                f"dataset's info.json declares shape {list(shape)}; fix the feature's shape "
                "in meta/info.json or re-create the images")
        out[k] = image
    return out


def _read_episode(job: _ImportJob) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    table = _read_rows(job)
    episode = job.row["episode_index"]
    where = f"{job.data_file!r} episode {episode}"
    arrays: dict[str, np.ndarray] = {}
    strings: dict[str, Any] = {}
    stamps = _column_array(table, "timestamp", job.features.get(
        "timestamp", {"dtype": "float32", "shape": [1]}), where)
    if job.metadata.get("fps"):
        _check_fps(stamps, float(job.metadata["fps"]), Path(job.root) / meta.INFO, where)
    for name, ft in job.features.items():
        if ft["dtype"] in ("string", "image") and name not in table.column_names:
            raise CorruptEpisodeError(
                f"{where}: no column {name!r}, which meta/info.json lists as a "
                f"{ft['dtype']} feature; re-create the data file with LeRobot")
        if ft["dtype"] == "string":
            values = table[name].to_pylist()
            strings[name] = values[0] if len(set(values)) == 1 else values
        elif ft["dtype"] == "video":
            start = float(job.row[f"videos/{name}/from_timestamp"])
            times = [start + float(t) for t in stamps]
            arrays[job.keys[name]] = video.decode_frames(
                job.videos[name], times, shape=_camera_shape(ft),
                tolerance_s=job.tolerance_s, key=name)
        elif ft["dtype"] == "image":
            arrays[job.keys[name]] = _images(table[name].to_pylist(), _camera_shape(ft),
                                             f"{where} column {name!r}")
        elif name in job.keys:
            arrays[job.keys[name]] = _column_array(table, name, ft, where)
    tasks, positions = _episode_tasks(job, table, where)
    if job.task_key:
        arrays["task_index"] = positions
    elif len(tasks) > 1:  # only when appending to a dataset imported without the key
        raise SchemaMismatchError(
            f"{where}: the episode switches task mid-episode ({tasks}), but the destination "
            "was imported when every episode had one task, so it stores no per-step "
            "task_index key; import into a new directory"
        )
    first_task = int(np.asarray(table["task_index"].to_numpy(zero_copy_only=False))[0])
    metadata = {
        **job.metadata, "task": tasks[0], "language_instruction": tasks[0], "tasks": tasks,
        "task_id": first_task, "episode_index": episode, "demo_id": episode,
    }
    if strings:
        metadata["lerobot_strings"] = strings
    return arrays, metadata


def _import_job(job: _ImportJob) -> tuple[Any, float]:
    from knonik_torchrl.format import encode_episode

    t0 = time.perf_counter()
    arrays, metadata = _read_episode(job)
    return encode_episode(arrays, preset=job.preset, metadata=metadata), time.perf_counter() - t0


def _several_tasks(files: Sequence[Path]) -> bool:
    """Whether any episode of these data files has frames of more than one task."""
    import pyarrow.compute as pc

    for file in dict.fromkeys(files):
        table = meta.read_table(file, what="data", columns=["episode_index", "task_index"])
        for episode in pc.unique(table["episode_index"]).to_pylist():
            rows = table.filter(pc.equal(table["episode_index"], episode))
            if len(pc.unique(rows["task_index"])) > 1:
                return True
    return False


def _import_jobs(src: Path, info: dict[str, Any], *, preset: str, rename: Mapping[str, str] | None,
                 tolerance_s: float, task_key: bool | None = None) -> list[_ImportJob]:
    """The episodes' jobs; ``task_key``: store a per-step ``task_index`` (``None``: when
    some episode switches task; an existing destination's schema decides otherwise)."""
    features = info["features"]
    keys = meta.import_keys(features, rename, where=str(src / meta.INFO))
    tasks = meta.read_tasks(src)
    base = {"source_file": src.resolve().name, "fps": info["fps"]}
    rows = meta.read_episodes(src, info)
    data_files = [
        meta.resolve(src, info["data_path"], where=f"{str(src)!r} episode {row['episode_index']}",
                     chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        for row in rows
    ]
    if task_key is None:
        task_key = _several_tasks(data_files)
    jobs = []
    for row, data in zip(rows, data_files, strict=True):
        where = f"{str(src)!r} episode {row['episode_index']}"
        videos = {
            name: str(meta.resolve(src, info["video_path"], where=where, video_key=name,
                                   chunk_index=row[f"videos/{name}/chunk_index"],
                                   file_index=row[f"videos/{name}/file_index"]))
            for name, ft in features.items() if ft["dtype"] == "video"
        }
        extra = {**base, FINGERPRINT: _fingerprint(row, data, videos)}
        if row["episode_index"] == 0:  # once, so the manifest stays small
            extra.update(lerobot_info=info, lerobot_keys=keys)
            if sorted(tasks) == list(range(len(tasks))):  # its task_index numbering, kept
                extra["lerobot_tasks"] = [tasks[i] for i in range(len(tasks))]
        jobs.append(_ImportJob(str(src), row, str(data), videos, features, keys, tasks, preset,
                               tolerance_s, task_key, extra))
    return jobs


def _fingerprint(row: Mapping[str, Any], data: Path, videos: Mapping[str, str]) -> str:
    """What a resumed import compares, with the directory name and episode index: the
    episode's row in ``meta/episodes`` and the sizes of its data and video files (another
    dataset of the same directory name differs there)."""
    import hashlib
    import json

    sizes = {"data": data.stat().st_size,
             **{k: os.stat(v).st_size for k, v in sorted(videos.items())}}  # fmt: skip
    text = json.dumps({"row": dict(row), "sizes": sizes}, sort_keys=True, default=str)
    return "lerobot1:" + hashlib.sha256(text.encode()).hexdigest()[:32]


def _done(dst: Path | str, preset: str, options: Mapping[str, Any] | None
          ) -> tuple[ResumeIndex, bool | None]:  # fmt: skip
    """The source episodes the destination holds (:class:`ResumeIndex`: by directory
    name, episode index and fingerprint, or length for imports before fingerprints), and
    whether its schema has a ``task_index`` key (``None``: no episode yet).

    Raises:
        SchemaMismatchError: the destination was written with another preset.
    """
    from knonik_torchrl.format import Dataset, is_dataset

    if not is_dataset(dst, storage_options=options):
        return ResumeIndex(), None
    existing = Dataset(dst, storage_options=options)
    if existing.preset != preset:
        raise SchemaMismatchError(
            f"{str(dst)!r} holds a dataset written with preset {existing.preset!r}, not "
            f"{preset!r}; convert into a new directory or pass --preset {existing.preset}"
        )
    return ResumeIndex.of(existing), ("task_index" in existing.schema if len(existing) else None)


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def import_lerobot(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    preset: str = "lossless",
    workers: int = 1,
    progress: bool = True,
    rename: Mapping[str, str] | None = None,
    tolerance_s: float = 1e-4,
    engine: str = "local",
    ray_address: str | None = None,
    storage_options: Mapping[str, Any] | None = None,
) -> ConvertReport:
    """Convert a local LeRobot v3 dataset directory into a Knonik dataset (or resume one).

    Args:
        src: the LeRobot dataset's root (the directory holding ``meta/info.json``).
        dst: the Knonik dataset to create or resume: a local path or an fsspec URL
            (``s3://bucket/ds``, with ``storage_options``).

    Keyword Args:
        preset: Knonik preset; ``lossless`` keeps the decoded frames bit for bit.
        workers: encoding processes (``engine="ray"``: CPUs of a Ray instance started here).
        progress: show a tqdm bar.
        rename: LeRobot feature name -> Knonik key, for names whose ``.`` -> ``/``
            mapping collides or cannot be stored.
        tolerance_s: how far (seconds) a decoded frame may lie from the time LeRobot's
            metadata gives for it (LeRobot's loader uses 1e-4 s).
        engine: ``"local"`` or ``"ray"``, as for :func:`~knonik_torchrl.envs.convert.convert`
            (:mod:`~knonik_torchrl.envs.engines`); episodes are committed in order.
        ray_address: the Ray cluster to join (its nodes must read ``src`` at this path).

    Returns:
        A :class:`~knonik_torchrl.envs.convert.ConvertReport`.

    Raises:
        EpisodeNotFoundError: no ``meta/info.json``, or a file it points at is missing.
        UnsupportedFormatVersionError: not a v3 dataset.
        CorruptEpisodeError: malformed metadata, columns or videos (file, field, fix).
        InvalidEpisodeError: feature names that collide as keys (``rename`` fixes them).
        SchemaMismatchError: ``dst`` holds a dataset written with another preset.
        InvalidArgumentError: ``src`` and ``dst`` are one directory.
        DatasetExistsError: ``dst`` is a file or a non-empty directory that is no dataset.
        ValueError: a bad engine.
    """
    from tqdm import tqdm

    from knonik_torchrl.format import DatasetWriter, is_dataset
    from knonik_torchrl.format.io import is_url

    check_engine(engine, ray_address)  # before anything is read or written
    srcp = Path(src).absolute()
    dstp: Path | str = os.fspath(dst) if is_url(dst) else Path(dst)
    if isinstance(dstp, Path) and srcp.resolve() == dstp.resolve():
        raise InvalidArgumentError(
            f"source and destination are the same directory {str(srcp)!r}; convert into "
            "another directory")
    check_destination(dstp, storage_options)  # a file, or holding something else: refuse now
    info = meta.read_info(srcp)
    done, task_key = _done(dstp, preset, storage_options)  # appending: follow its schema
    jobs = _import_jobs(srcp, info, preset=preset, rename=rename, tolerance_s=tolerance_s,
                        task_key=task_key)
    todo = [j for j in jobs if done.decide(j.metadata["source_file"], j.row["episode_index"],
                                           j.metadata[FINGERPRINT], j.row["length"]) != "present"]
    report = ConvertReport(skipped=len(jobs) - len(todo), engine=engine, source_bytes=sum(
        _dir_bytes(srcp / d) for d in ("data", "videos", "meta", "images") if (srcp / d).is_dir()))
    bar = tqdm(total=len(todo), desc=f"import-lerobot ({preset}, {engine})", unit="ep",
               disable=not progress)
    results = cast(Generator[tuple[Any, float], None, None], run_in_order(
        _import_job, todo, engine=engine, workers=workers, ray_address=ray_address))
    writer = DatasetWriter(dstp, preset=preset, storage_options=storage_options,
                           append=is_dataset(dstp, storage_options=storage_options))
    return commit_in_order(results, writer, report, bar)
