"""LeRobot v3 out: :func:`export_lerobot` (``knonik export-lerobot DS DST``).

Writes a LeRobot v3 dataset that ``LeRobotDataset(repo_id, root=DST)`` opens:
``data/chunk-XXX/file-XXX.parquet`` (snappy, one row group per episode, LeRobot's
column types), ``videos/<key>/chunk-XXX/file-XXX.mp4`` (episodes encoded one by one
with LeRobot's settings and appended by stream copy, see
:mod:`~knonik_torchrl.envs.lerobot_video`), ``meta/info.json``, ``meta/stats.json``,
``meta/tasks.parquet`` and ``meta/episodes/chunk-000/file-000.parquet`` with LeRobot's
columns (per-episode ``stats/...`` included), rolling files at LeRobot's 100 MB (data)
and 200 MB (video) limits. ``(T, H, W, 3)`` uint8 keys become ``video`` features,
every other key a column (bit-exact: same dtype, same values); keys map back with
``/`` -> ``.`` unless the dataset was imported from LeRobot, whose names are restored
(``rename={key: name}`` overrides). A per-step shape ``()`` or ``(1,)`` becomes
LeRobot's scalar shape ``(1,)`` (read back as ``(T,)``). Tasks come from the episode
metadata ``tasks``, else ``language_instruction``, else ``task``. Every file is written
through :func:`~knonik_torchrl.format.io.open_atomic`, ``meta/info.json`` last, so a
directory without it is an unfinished export.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.envs import lerobot_meta as meta
from knonik_torchrl.envs import lerobot_video as video
from knonik_torchrl.errors import DatasetExistsError, EpisodeNotFoundError, InvalidEpisodeError

__all__ = ["export_lerobot"]

_MB = 1024**2


@dataclass(frozen=True)
class _Column:
    """One LeRobot feature an export writes: where it comes from and how it is stored."""

    name: str  # LeRobot feature name
    key: str | None  # Knonik key (None: the export makes the column, e.g. 'index')
    dtype: str  # numpy dtype, or "video"
    shape: tuple[int, ...]  # LeRobot shape: (1,) scalar, (n,) vector, (H, W, 3) video
    names: Any = None

    def feature(self) -> dict[str, Any]:
        if self.dtype == "video":
            return {"dtype": "video", "shape": list(self.shape),
                    "names": ["height", "width", "channels"]}
        return {"dtype": self.dtype, "shape": list(self.shape), "names": self.names}

    def arrow_type(self) -> Any:
        import pyarrow as pa

        scalar = pa.from_numpy_dtype(np.dtype(self.dtype))
        return scalar if self.shape == (1,) else pa.list_(scalar, self.shape[0])

    def hf_feature(self) -> dict[str, Any]:
        value = {"dtype": self.dtype, "_type": "Value"}
        return value if self.shape == (1,) else {"feature": value, "length": self.shape[0],
                                                 "_type": "List"}


#: crf of an export whose frames came from LeRobot's (lossy) videos: the round trip keeps
#: >= 40 dB against the source's frames (measured 40.9 dB on LIBERO-Object, 38.6 at 30).
REENCODE_CRF = 20


def _source_info(ds: Any) -> tuple[dict[str, Any], dict[str, str]]:
    """The ``lerobot_info`` and key -> name map an imported dataset carries, if any."""
    for i in range(len(ds)):
        m = ds.episode(i).metadata
        if isinstance(m.get("lerobot_info"), dict):
            keys = m.get("lerobot_keys") or {}
            return m["lerobot_info"], {str(k): str(n) for n, k in keys.items()}
    return {}, {}


def _source_tasks(ds: Any) -> list[str]:
    """The task strings, by task_index, of the LeRobot dataset ``ds`` was imported from
    (``lerobot_tasks``, on its first episode); ``[]`` otherwise."""
    for i in range(len(ds)):
        tasks = ds.episode(i).metadata.get("lerobot_tasks")
        if isinstance(tasks, list) and all(isinstance(t, str) for t in tasks):
            return list(tasks)
    return []


def _plan_columns(ds: Any, keys: Sequence[str], rename: Mapping[str, str] | None,
                  where: str) -> list[_Column]:
    info, known = _source_info(ds)
    names = meta.export_names([k for k in keys if k != "task_index"], known, rename, where=where)
    source = info.get("features") or {}
    columns = []
    for key, name in names.items():
        spec = ds.schema[key]
        shape = tuple(int(n) for n in spec.shape)
        if spec.dtype == "uint8" and len(shape) == 3 and shape[2] == 3:
            columns.append(_Column(name, key, "video", shape))
            continue
        if len(shape) > 1:
            raise InvalidEpisodeError(
                f"{where}: key {key!r} has per-step shape {list(shape)}; LeRobot columns "
                "are scalars or vectors (and cameras (H, W, 3) uint8): leave it out with "
                "keys=[...] (knonik export-lerobot --keys)"
            )
        lshape = (1,) if shape in ((), (1,)) else shape
        want = meta.BOOKKEEPING.get(name)
        if want is not None and (spec.dtype != want or lshape != (1,)):
            raise InvalidEpisodeError(
                f"{where}: key {key!r} becomes LeRobot's {name!r} column, which must be "
                f"{want} per step, got {spec.dtype} {list(shape)}; rename it with rename="
            )
        old = source.get(name) or {}
        same = old.get("dtype") == spec.dtype and tuple(old.get("shape") or ()) == lshape
        columns.append(_Column(name, key, spec.dtype, lshape, old.get("names") if same else None))
    have = {c.name for c in columns}
    columns += [_Column(n, None, d, (1,)) for n, d in meta.BOOKKEEPING.items() if n not in have]
    order = list(meta.BOOKKEEPING)
    return sorted(columns, key=lambda c: order.index(c.name) + 1 if c.name in order else 0)


def _tasks_of(metadata: Mapping[str, Any]) -> list[str]:
    tasks = metadata.get("tasks")
    if isinstance(tasks, list) and tasks and all(isinstance(t, str) for t in tasks):
        return list(tasks)
    for name in ("language_instruction", "task"):
        if isinstance(metadata.get(name), str):
            return [metadata[name]]
    return [""]


class _VideoFile:
    """The mp4 file a camera's episodes are appended to until it reaches LeRobot's size cap."""

    def __init__(self, root: Path, name: str, scratch: Path) -> None:
        self.root, self.name, self.scratch = root, name, scratch
        self.chunk = self.file = 0
        self.parts: list[Path] = []
        self.bytes, self.duration = 0, 0.0
        self.first: Path | None = None  # the first published file (info.json reads it)

    def add(self, part: Path, duration: float) -> tuple[int, int, float, float]:
        size = part.stat().st_size
        if self.parts and (self.bytes + size) / _MB >= meta.VIDEO_FILES_MB:
            self.flush()
            self.chunk, self.file = _next_file(self.chunk, self.file)
        start = self.duration
        self.parts.append(part)
        self.bytes += size
        self.duration += duration
        return self.chunk, self.file, start, start + duration

    def flush(self) -> None:
        from knonik_torchrl.format.io import open_atomic

        if not self.parts:
            return
        path = meta.resolve(self.root, meta.DEFAULT_VIDEO_PATH, where=str(self.root),
                            video_key=self.name, chunk_index=self.chunk, file_index=self.file)
        joined = self.scratch / f"joined-{os.getpid()}.mp4"
        video.concat_videos(self.parts, joined)
        with open(joined, "rb") as src, open_atomic(path, size_hint=joined.stat().st_size) as f:
            shutil.copyfileobj(src, f, 1 << 20)
        for part in [*self.parts, joined]:
            part.unlink()
        self.first = self.first or path
        self.parts, self.bytes, self.duration = [], 0, 0.0


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    """LeRobot's ``update_chunk_file_indices``."""
    return (chunk + 1, 0) if file == meta.CHUNKS_SIZE - 1 else (chunk, file + 1)


class _Exporter:
    """Writes one LeRobot v3 dataset episode by episode; :meth:`finish` writes ``meta/``."""

    def __init__(self, root: Path, columns: list[_Column], fps: int,
                 encoder: dict[str, Any], tasks: Sequence[str] = ()) -> None:
        self.root, self.columns, self.fps, self.encoder = root, columns, fps, encoder
        self.scratch = Path(tempfile.mkdtemp(prefix=".knonik-export-", dir=root))
        self.videos = {c.name: _VideoFile(root, c.name, self.scratch)
                       for c in columns if c.dtype == "video"}
        self.data_columns = [c for c in columns if c.dtype != "video"]
        self.keys = {c.name: c.key for c in columns}
        # task -> task_index: an imported dataset's own numbering (and all its tasks) first
        self.tasks: dict[str, int] = {t: i for i, t in enumerate(dict.fromkeys(tasks))}
        self.rows: list[dict[str, Any]] = []
        self.stats: list[dict[str, dict[str, np.ndarray]]] = []
        self.frames = 0
        self.data_chunk = self.data_file = 0
        self.data_bytes = 0
        self.writer: Any = None
        self.data_stack: contextlib.ExitStack | None = None

    def _schema(self) -> Any:
        import pyarrow as pa

        hf = {"info": {"features": {c.name: c.hf_feature() for c in self.data_columns}}}
        return pa.schema([(c.name, c.arrow_type()) for c in self.data_columns],
                         metadata={"huggingface": json.dumps(hf)})

    def _write_data(self, table: Any) -> tuple[int, int]:
        import pyarrow.parquet as pq

        from knonik_torchrl.format.io import open_atomic

        if self.writer is not None and (
                self.data_bytes + table.nbytes) / _MB >= meta.DATA_FILES_MB:
            self._close_data()
            self.data_chunk, self.data_file = _next_file(self.data_chunk, self.data_file)
        if self.writer is None:
            path = meta.resolve(self.root, meta.DEFAULT_DATA_PATH, where=str(self.root),
                                chunk_index=self.data_chunk, file_index=self.data_file)
            self.data_stack = contextlib.ExitStack()
            f = self.data_stack.enter_context(open_atomic(path))
            self.writer = pq.ParquetWriter(f, table.schema, compression="snappy",
                                           use_dictionary=True)
            self.data_bytes = 0
        self.writer.write_table(table)
        self.data_bytes += table.nbytes
        return self.data_chunk, self.data_file

    def _close_data(self) -> None:
        if self.writer is not None and self.data_stack is not None:
            self.writer.close()
            self.data_stack.close()
        self.writer, self.data_stack = None, None

    def abort(self, exc: BaseException) -> None:
        """Drop the data file being written (its temporary file) and the scratch files."""
        if self.data_stack is not None:
            with contextlib.suppress(Exception):  # its footer goes to the dropped temp file
                self.writer.close()
            self.data_stack.__exit__(type(exc), exc, exc.__traceback__)
        self.writer, self.data_stack = None, None
        shutil.rmtree(self.scratch, ignore_errors=True)

    def _arrays(self, arrays: Mapping[str, np.ndarray], length: int, task_index: np.ndarray,
                where: str) -> dict[str, np.ndarray]:
        episode = len(self.rows)
        made: dict[str, np.ndarray] = {
            "timestamp": (np.arange(length) / self.fps).astype(np.float32),
            "frame_index": np.arange(length, dtype=np.int64),
            "episode_index": np.full(length, episode, dtype=np.int64),
            "index": np.arange(self.frames, self.frames + length, dtype=np.int64),
            "task_index": task_index,
        }
        out: dict[str, np.ndarray] = {
            c.name: made[c.name] if c.key is None else arrays[c.key] for c in self.columns}
        if self.videos:
            drift = np.abs(out["timestamp"].astype(np.float64) - np.arange(length) / self.fps)
            if drift.max(initial=0.0) > 1e-4:
                k = int(drift.argmax())
                raise InvalidEpisodeError(
                    f"{where}: timestamp[{k}] is {float(out['timestamp'][k]):.6f} s, not "
                    f"{k}/{self.fps} s: videos are written at a constant {self.fps} fps, so "
                    "LeRobot could not find that frame; pass the dataset's real fps"
                )
        return out

    def add(self, arrays: Mapping[str, np.ndarray], tasks: list[str], where: str) -> None:
        import pyarrow as pa

        length = len(next(iter(arrays.values())))
        for task in tasks:
            self.tasks.setdefault(task, len(self.tasks))
        positions = arrays.get("task_index", np.zeros(length, dtype=np.int64))
        if positions.min() < 0 or positions.max() >= len(tasks):
            raise InvalidEpisodeError(f"{where}: key 'task_index' holds positions outside "
                                      f"the episode's {len(tasks)} tasks (metadata 'tasks')")
        task_index = np.array([self.tasks[t] for t in tasks], dtype=np.int64)[positions]
        values = self._arrays(arrays, length, task_index, where)
        episode = len(self.rows)
        row: dict[str, Any] = {"episode_index": episode,
                               "tasks": [tasks[p] for p in dict.fromkeys(positions.tolist())],
                               "length": length}
        cols = []
        for c in self.data_columns:
            flat = pa.array(np.ascontiguousarray(values[c.name]).reshape(-1))
            cols.append(flat if c.shape == (1,) else pa.FixedSizeListArray.from_arrays(
                flat, c.shape[0]))
        chunk, file = self._write_data(pa.Table.from_arrays(cols, schema=self._schema()))
        row.update({"data/chunk_index": chunk, "data/file_index": file,
                    "dataset_from_index": self.frames, "dataset_to_index": self.frames + length})
        for v, (name, out) in enumerate(self.videos.items()):
            part = self.scratch / f"episode{episode:06d}-camera{v}.mp4"
            duration = video.encode_episode_video(values[name], part, self.fps, **self.encoder,
                                                  where=f"{where} key {self.keys[name]!r}")
            vchunk, vfile, start, end = out.add(part, duration)
            row.update({f"videos/{name}/chunk_index": vchunk, f"videos/{name}/file_index": vfile,
                        f"videos/{name}/from_timestamp": start, f"videos/{name}/to_timestamp": end})
        stats = {c.name: meta.episode_stats(values[c.name], camera=c.dtype == "video")
                 for c in self.columns}
        for name, s in stats.items():
            row.update({f"stats/{name}/{k}": v.tolist() for k, v in s.items()})
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        self.rows.append(row)
        self.stats.append(stats)
        self.frames += length

    def finish(self, robot_type: Any) -> dict[str, Any]:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from knonik_torchrl.format.io import open_atomic, write_atomic

        self._close_data()
        for out in self.videos.values():
            out.flush()
        shutil.rmtree(self.scratch, ignore_errors=True)
        with open_atomic(self.root / meta.DEFAULT_EPISODES_PATH.format(
                chunk_index=0, file_index=0)) as f:
            pq.write_table(pa.Table.from_pylist(self.rows), f, compression="snappy")
        with open_atomic(self.root / meta.TASKS) as f:
            pq.write_table(meta.tasks_table(list(self.tasks)), f)
        stats = {c.name: meta.aggregate_stats([s[c.name] for s in self.stats])
                 for c in self.columns}
        # NaN/inf in a key's values: written as LeRobot's own write_stats does (NaN tokens)
        write_atomic(self.root / meta.STATS, _json({n: {k: v.tolist() for k, v in s.items()}
                                                   for n, s in stats.items()}, allow_nan=True))
        features = {c.name: c.feature() for c in self.columns}
        for name, out in self.videos.items():
            if out.first is not None:
                features[name]["info"] = video.video_info(out.first)
        info = {
            "codebase_version": meta.CODEBASE_VERSION, "robot_type": robot_type,
            "total_episodes": len(self.rows), "total_frames": self.frames,
            "total_tasks": len(self.tasks), "chunks_size": meta.CHUNKS_SIZE,
            "data_files_size_in_mb": meta.DATA_FILES_MB,
            "video_files_size_in_mb": meta.VIDEO_FILES_MB, "fps": self.fps,
            "splits": {"train": f"0:{len(self.rows)}"}, "data_path": meta.DEFAULT_DATA_PATH,
            "video_path": meta.DEFAULT_VIDEO_PATH if self.videos else None,
            "features": features,
        }
        write_atomic(self.root / meta.INFO, _json(info))  # last: the dataset is complete
        return info


def _json(obj: Any, *, allow_nan: bool = False) -> bytes:
    return (json.dumps(obj, indent=4, ensure_ascii=False, allow_nan=allow_nan) + "\n").encode()


_LAYOUT = {"meta", "data", "videos", "images"}


def _prepare_dst(dst: Path, overwrite: bool, *, clear: bool = True) -> None:
    """Refuse (or, with ``overwrite`` and ``clear``, clear) an existing non-empty ``dst``."""
    if not dst.exists():
        return
    entries = {p.name for p in dst.iterdir()}
    if not entries:
        return
    looks = entries <= _LAYOUT | {e for e in entries if e.startswith(".knonik-export-")}
    if not overwrite or not looks:
        why = ("" if looks else " and holds files that are not a LeRobot dataset's "
               f"({sorted(entries - _LAYOUT)[:5]}), so it is never replaced")
        raise DatasetExistsError(
            f"{str(dst)!r} already exists{why}; export into a new directory"
            + (", or pass --overwrite (overwrite=True) to replace it" if looks else "")
        )
    if not clear:
        return
    for entry in dst.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def _export_fps(ds: Any, fps: float | None, where: str) -> int:
    if fps is None:
        found = {ds.episode(i).metadata.get("fps") for i in range(len(ds))} - {None}
        if len(found) != 1:
            raise InvalidEpisodeError(
                f"{where}: the episodes' metadata give no single frame rate (fps "
                f"{sorted(map(str, found))}); pass fps= (knonik export-lerobot --fps F), "
                "e.g. 20 for LIBERO"
            )
        fps = found.pop()
    if not isinstance(fps, int | float) or isinstance(fps, bool) or fps <= 0 or fps != int(fps):
        raise InvalidEpisodeError(f"{where}: fps must be a positive integer (LeRobot stores "
                                  f"an int), got {fps!r}")
    return int(fps)


def export_lerobot(
    dataset: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    fps: float | None = None,
    vcodec: str = "libsvtav1",
    crf: int | str | None = "auto",
    g: int | None = video.LEROBOT_GOP,
    svtav1_preset: int | None = None,
    keys: Sequence[str] | None = None,
    rename: Mapping[str, str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Write a Knonik dataset as a LeRobot v3 dataset that ``LeRobotDataset`` reads.

    Args:
        dataset: a Knonik dataset directory.
        dst: the LeRobot dataset root to create (``LeRobotDataset(repo_id, root=dst)``).

    Keyword Args:
        fps: frame rate; default the episodes' ``fps`` metadata (set on import).
        vcodec: ``"libsvtav1"`` (LeRobot's default) or ``"h264"``.
        crf: constant rate factor; ``"auto"`` (default): LeRobot's 30 for frames that
            were never lossy-coded, :data:`REENCODE_CRF` (20) for a dataset imported from
            LeRobot, whose frames are already AV1-decoded: a second encode at 30 brings
            them to ~38.6 dB against the source's frames, at 20 to ~41 dB (1.33x larger).
        g: GOP size, frames between key frames (LeRobot's default 2).
        svtav1_preset: SVT-AV1 speed preset (LeRobot's default 12).
        keys: the keys to export (default all; ``task_index`` is always used if present).
        rename: Knonik key -> LeRobot feature name.
        overwrite: replace ``dst`` if it holds a LeRobot dataset.
        progress: show a tqdm bar.

    Returns:
        ``dst``.

    Raises:
        EpisodeNotFoundError: ``dataset`` is not a Knonik dataset.
        DatasetExistsError: ``dst`` exists and is not empty (and ``overwrite`` is off or
            it holds other files).
        InvalidEpisodeError: no frame rate, keys LeRobot cannot store, names that collide.
        CodecError: a camera of odd height or width (checked before anything is written).
    """
    from tqdm import tqdm

    from knonik_torchrl.errors import InvalidArgumentError
    from knonik_torchrl.format import MANIFEST, Dataset, is_dataset
    from knonik_torchrl.format.io import is_url

    if is_url(dataset):  # Path() would turn s3://b/ds into s3:/b/ds
        raise InvalidArgumentError(
            f"{os.fspath(dataset)!r}: export-lerobot reads a dataset from a local path; "
            "copy the dataset to local disk first (or convert it there with knonik convert)"
        )
    srcp, dstp = Path(dataset), Path(dst)
    if not is_dataset(srcp):
        raise EpisodeNotFoundError(f"{str(srcp)!r} is not a Knonik dataset (no {MANIFEST}); "
                                   "expected the output of `knonik convert`")
    ds = Dataset(srcp)
    where = str(srcp)
    chosen = list(ds.schema) if keys is None else list(keys)
    missing = sorted(set(chosen) - set(ds.schema))
    if missing:
        raise InvalidEpisodeError(f"{where}: keys {missing} are not in the dataset (keys "
                                  f"{sorted(ds.schema)})")
    if "task_index" in ds.schema and "task_index" not in chosen:
        chosen.append("task_index")
    rate = _export_fps(ds, fps, where)
    columns = _plan_columns(ds, chosen, rename, where)
    if crf == "auto":
        crf = REENCODE_CRF if _source_info(ds)[0] else video.LEROBOT_CRF
    elif crf is not None and not isinstance(crf, int):
        raise InvalidEpisodeError(f"crf={crf!r}: expected an integer, None or 'auto'")
    encoder = {"vcodec": vcodec, "crf": crf, "g": g, "preset": svtav1_preset}
    video.codec_options(vcodec)  # an unknown codec fails before anything is written
    for c in columns:  # and so does a frame size it cannot take (the schema's shape)
        if c.dtype == "video":
            video.check_frame_size(vcodec, c.shape[0], c.shape[1], where=f"{where} key {c.key!r}")
    _prepare_dst(dstp, overwrite, clear=False)  # replaced only once the new one is whole
    dstp.parent.mkdir(parents=True, exist_ok=True)
    build = Path(tempfile.mkdtemp(prefix=f".{dstp.name}.knonik-export-", dir=dstp.parent))
    info, _ = _source_info(ds)
    exporter = _Exporter(build, columns, rate, encoder, tasks=_source_tasks(ds))
    bar = tqdm(total=len(ds), desc="export-lerobot", unit="ep", disable=not progress)
    try:
        for i in range(len(ds)):
            arrays = ds.read_episode(i, keys=chosen)
            exporter.add(arrays, _tasks_of(ds.episode(i).metadata), f"{where} episode {i}")
            bar.update(1)
        exporter.finish(info.get("robot_type"))
        _prepare_dst(dstp, overwrite)  # a dataset being replaced goes only now
        if dstp.exists():
            dstp.rmdir()  # empty
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(build, 0o777 & ~umask)  # mkdtemp's 0700 -> what mkdir would have made
        os.replace(build, dstp)
    except BaseException as exc:
        exporter.abort(exc)
        raise
    finally:
        bar.close()
        shutil.rmtree(build, ignore_errors=True)
    return dstp
