"""The LeRobot v3 dataset layout: ``meta/info.json``, tasks, episodes, stats, key names.

A LeRobot v3 dataset (LeRobot 0.4.x, ``codebase_version`` ``"v3.0"``) is a directory::

    meta/info.json                 codebase_version, fps, features, data_path, video_path,
                                   chunks_size, total_episodes, total_frames, total_tasks, ...
    meta/stats.json                per feature: min, max, mean, std, count, q01...q99
    meta/tasks.parquet             task_index; the task string is the pandas index
    meta/episodes/chunk-000/file-000.parquet
                                   one row per episode: episode_index, tasks, length,
                                   data/chunk_index, data/file_index, dataset_from_index,
                                   dataset_to_index, videos/<key>/{chunk_index, file_index,
                                   from_timestamp, to_timestamp}, meta/episodes/..., stats/...
    data/chunk-000/file-000.parquet
                                   one row per frame: the non-video features, timestamp,
                                   frame_index, episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4
                                   several episodes back to back (see ``lerobot_video``)

Feature names and Knonik keys map one to one: ``.`` becomes ``/``
(``observation.images.front`` <-> ``observation/images/front``). This module reads and
checks those files (every path template and name from the dataset is checked to stay
inside it) and writes the tables an export needs.
"""

from __future__ import annotations

import json
import os
import string
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.errors import (
    CorruptEpisodeError,
    EpisodeNotFoundError,
    InvalidEpisodeError,
    UnsupportedFormatVersionError,
)

__all__ = [
    "BOOKKEEPING",
    "CODEBASE_VERSION",
    "DEFAULT_DATA_PATH",
    "DEFAULT_EPISODES_PATH",
    "DEFAULT_VIDEO_PATH",
    "INFO",
    "aggregate_stats",
    "episode_stats",
    "export_names",
    "import_keys",
    "is_lerobot_dataset",
    "read_episodes",
    "read_info",
    "read_table",
    "read_tasks",
    "resolve",
    "tasks_table",
]

CODEBASE_VERSION = "v3.0"
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DEFAULT_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CHUNKS_SIZE, DATA_FILES_MB, VIDEO_FILES_MB = 1000, 100, 200  # LeRobot's defaults

#: Columns LeRobot adds to every frame, in its order (``DEFAULT_FEATURES``).
BOOKKEEPING = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
NUMERIC = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
           "float16", "float32", "float64")
CAMERA = ("video", "image")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


def is_lerobot_dataset(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` is a directory with ``meta/info.json`` (what ``knonik convert`` probes).

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> is_lerobot_dataset(d)
        False
        >>> (d / "meta").mkdir(); _ = (d / INFO).write_text("{}")
        >>> is_lerobot_dataset(d)
        True
    """
    return (Path(path) / INFO).is_file()


# --- info.json -------------------------------------------------------------------------
def _bad(file: Path, key: str, expected: str, actual: Any, fix: str) -> CorruptEpisodeError:
    shown = json.dumps(actual) if not isinstance(actual, str) else repr(actual)
    return CorruptEpisodeError(
        f"{str(file)!r}: {key}: expected {expected}, got {shown[:200]}; {fix}"
    )


def _check_feature(file: Path, name: str, ft: Any) -> None:
    where = f"features[{name!r}]"
    if not isinstance(ft, dict):
        raise _bad(file, where, "an object with dtype and shape", ft, "fix the feature entry")
    dtype, shape = ft.get("dtype"), ft.get("shape")
    if dtype not in (*NUMERIC, *CAMERA, "string"):
        raise _bad(file, f"{where}.dtype", f"one of {[*NUMERIC, *CAMERA, 'string']}", dtype,
                   "fix the feature's dtype (other LeRobot dtypes are not supported)")
    if not (isinstance(shape, list | tuple) and all(
            isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape)):
        raise _bad(file, f"{where}.shape", "a list of positive integers", shape,
                   "fix the feature's shape")
    if dtype in CAMERA and (len(shape) != 3 or 3 not in (shape[0], shape[2])):
        raise _bad(file, f"{where}.shape", "[height, width, 3] (or [3, height, width])",
                   shape, "only RGB cameras are supported")


def read_info(root: str | os.PathLike[str]) -> dict[str, Any]:
    """``meta/info.json`` of a LeRobot v3 dataset, checked.

    Raises:
        EpisodeNotFoundError: no ``meta/info.json``.
        UnsupportedFormatVersionError: ``codebase_version`` is not ``v3.x``.
        CorruptEpisodeError: not JSON, or a field LeRobot needs is missing or malformed
            (the message names the file, the field, what was expected and found).
    """
    file = Path(root) / INFO
    try:
        info = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise EpisodeNotFoundError(
            f"{str(file)!r} does not exist; expected a LeRobot v3 dataset directory"
        ) from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise CorruptEpisodeError(f"{str(file)!r}: not valid JSON ({exc}); fix or re-download "
                                  "the dataset's metadata") from None
    if not isinstance(info, dict):
        raise _bad(file, "(top level)", "a JSON object", info, "fix the file")
    version = info.get("codebase_version")
    if not isinstance(version, str) or not version.startswith("v3."):
        raise UnsupportedFormatVersionError(
            f"{str(file)!r}: codebase_version is {version!r}; expected a LeRobot v3 dataset "
            "('v3.0'); convert older ones with LeRobot's convert_dataset_v21_to_v30 first"
        )
    fps = info.get("fps")
    if not isinstance(fps, int | float) or isinstance(fps, bool) or not fps > 0:
        raise _bad(file, "fps", "a positive number", fps, "set the dataset's frame rate")
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise _bad(file, "features", "a non-empty object", features, "fix the file")
    for name, ft in features.items():
        _check_feature(file, name, ft)
    for name in ("episode_index", "task_index"):
        if name not in features:
            raise _bad(file, f"features[{name!r}]", "a feature (LeRobot adds it to every frame)",
                       None, "the dataset was not written by LeRobot v3")
    if not isinstance(info.get("data_path"), str):
        raise _bad(file, "data_path", "a path template string", info.get("data_path"),
                   f"LeRobot's default is {DEFAULT_DATA_PATH!r}")
    has_video = any(ft["dtype"] == "video" for ft in features.values())
    if has_video and not isinstance(info.get("video_path"), str):
        raise _bad(file, "video_path", "a path template string (the dataset has videos)",
                   info.get("video_path"), f"LeRobot's default is {DEFAULT_VIDEO_PATH!r}")
    return info


_FIELDS = {"chunk_index", "file_index", "video_key"}


def resolve(root: Path, template: str, *, where: str, **fields: Any) -> Path:
    """``root / template.format(**fields)``, refused unless it stays inside ``root``.

    Only ``{chunk_index...}``, ``{file_index...}`` and ``{video_key}`` fields are allowed.

    Examples:
        >>> resolve(Path("/d"), DEFAULT_DATA_PATH, where="x", chunk_index=0, file_index=2)
        PosixPath('/d/data/chunk-000/file-002.parquet')
        >>> resolve(Path("/d"), DEFAULT_VIDEO_PATH, where="x", video_key="..", chunk_index=0,
        ...         file_index=0)
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.CorruptEpisodeError: x: path 'videos/../chunk-000/file-000.mp4' leaves the dataset directory '/d'; fix the path template or the feature name
    """  # noqa: E501
    try:
        names = {f for _, f, _, _ in string.Formatter().parse(template) if f is not None}
        if not names <= _FIELDS:
            raise ValueError(f"unknown fields {sorted(names - _FIELDS)}")
        rel = template.format(**fields)
    except (ValueError, KeyError, IndexError) as exc:
        raise CorruptEpisodeError(
            f"{where}: path template {template!r} cannot be filled ({exc}); expected fields "
            f"among {sorted(_FIELDS)}, e.g. {DEFAULT_DATA_PATH!r}"
        ) from None
    parts = Path(rel).parts
    if Path(rel).is_absolute() or ".." in parts or "\x00" in rel or not parts:
        raise CorruptEpisodeError(
            f"{where}: path {rel!r} leaves the dataset directory {str(root)!r}; fix the path "
            "template or the feature name"
        )
    path = root / rel
    real = os.path.realpath(path)
    if os.path.commonpath([real, os.path.realpath(root)]) != os.path.realpath(root):
        raise CorruptEpisodeError(
            f"{where}: {str(path)!r} resolves outside the dataset directory {str(root)!r} "
            f"(to {real!r}, through a symbolic link); copy the file into the dataset"
        )
    return path


# --- key names ---------------------------------------------------------------------------
def import_keys(
    features: Mapping[str, Mapping[str, Any]], rename: Mapping[str, str] | None, *, where: str
) -> dict[str, str]:
    """LeRobot feature name -> Knonik key for every stored feature (``.`` -> ``/``).

    ``index``, ``episode_index`` and ``task_index`` are bookkeeping (kept as metadata) and
    string features go to metadata, so neither gets a key. ``rename`` overrides names.

    Raises:
        InvalidEpisodeError: two features map to one key, or a key the storage cannot
            return unchanged (a prefix of another, reserved, too long); the message says
            which ``rename`` fixes it.

    Examples:
        >>> import_keys({"observation.images.front": {"dtype": "video"},
        ...              "action": {"dtype": "float32"}, "index": {"dtype": "int64"}}, None,
        ...             where="d")
        {'observation.images.front': 'observation/images/front', 'action': 'action'}
    """
    from knonik_torchrl.format.encode import key_layout_problems

    rename = dict(rename or {})
    unknown = sorted(set(rename) - set(features))
    if unknown:
        raise InvalidEpisodeError(
            f"{where}: rename names features {unknown} that the dataset does not have; "
            f"its features are {sorted(features)}"
        )
    keys: dict[str, str] = {}
    owner: dict[str, str] = {}
    for name, ft in features.items():
        if name in ("index", "episode_index", "task_index") or ft["dtype"] == "string":
            continue
        key = rename.get(name, name.replace(".", "/"))
        if key in owner:
            raise InvalidEpisodeError(
                f"{where}: features {owner[key]!r} and {name!r} both map to the Knonik key "
                f"{key!r} ('.' becomes '/'); rename one: import_lerobot(..., "
                f"rename={{{name!r}: {key + '_2'!r}}})"
            )
        owner[key] = name
        keys[name] = key
    problems = key_layout_problems(list(keys.values()))
    if problems:
        raise InvalidEpisodeError(
            f"{where}: {problems[0]} (feature names map '.' to '/'); choose the keys with "
            "import_lerobot(..., rename={feature: key})"
        )
    return keys


def export_names(
    keys: Iterable[str], known: Mapping[str, str], rename: Mapping[str, str] | None, *, where: str
) -> dict[str, str]:
    """Knonik key -> LeRobot feature name (``/`` -> ``.``, or the name it was imported from).

    Examples:
        >>> export_names(["obs/agentview_rgb", "actions"], {}, None, where="d")
        {'obs/agentview_rgb': 'obs.agentview_rgb', 'actions': 'actions'}
        >>> export_names(["a.b", "a/b"], {}, None, where="d")
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.InvalidEpisodeError: d: keys 'a.b' and 'a/b' both become the LeRobot feature 'a.b' ('/' becomes '.'); rename one, e.g. rename={'a/b': 'a.b_2'}
    """  # noqa: E501
    rename = dict(rename or {})
    names: dict[str, str] = {}
    owner: dict[str, str] = {}
    for key in keys:
        name = rename.get(key, known.get(key, key.replace("/", ".")))
        if "/" in name or not name:
            raise InvalidEpisodeError(
                f"{where}: key {key!r} would become the LeRobot feature {name!r}; LeRobot "
                "feature names are non-empty and have no '/': choose another with rename="
            )
        if name in ("index", "episode_index"):
            raise InvalidEpisodeError(
                f"{where}: key {key!r} would become LeRobot's bookkeeping column {name!r}, "
                f"which the export writes itself; rename it, e.g. rename={{{key!r}: "
                f"'data.{name}'}}"
            )
        if name in owner:
            raise InvalidEpisodeError(
                f"{where}: keys {owner[name]!r} and {key!r} both become the LeRobot feature "
                f"{name!r} ('/' becomes '.'); rename one, e.g. rename={{{key!r}: "
                f"{name + '_2'!r}}}"
            )
        owner[name] = key
        names[key] = name
    return names


# --- tasks and episodes -----------------------------------------------------------------
def read_table(path: Path, *, what: str, columns: Sequence[str] | None = None) -> Any:
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns)
    except FileNotFoundError:
        raise EpisodeNotFoundError(
            f"{str(path)!r} does not exist; a LeRobot v3 dataset keeps its {what} there"
        ) from None
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ...
        raise CorruptEpisodeError(
            f"{str(path)!r}: cannot read the {what} parquet file ({exc}); re-download it"
        ) from None


def read_tasks(root: Path) -> dict[int, str]:
    """``task_index -> task`` from ``meta/tasks.parquet``.

    LeRobot writes a pandas frame whose index holds the task strings; a plain ``task``
    column is read too.
    """
    path = root / TASKS
    table = read_table(path, what="tasks")
    column = None
    meta = (table.schema.metadata or {}).get(b"pandas")
    if meta:
        index = json.loads(meta).get("index_columns") or []
        if index and isinstance(index[0], str):
            column = index[0]
    if column is None and "task" in table.column_names:
        column = "task"
    if column is None or "task_index" not in table.column_names:
        raise CorruptEpisodeError(
            f"{str(path)!r}: expected a task_index column and the task strings (the pandas "
            f"index or a 'task' column), got columns {table.column_names}; rewrite it with "
            "LeRobot's write_tasks"
        )
    tasks: dict[int, str] = {}
    for index, text in zip(table["task_index"].to_pylist(), table[column].to_pylist(),
                           strict=True):
        if not isinstance(index, int) or not isinstance(text, str) or index in tasks:
            raise _bad(path, "task_index/task", "unique integer indices and strings",
                       [index, text], "rewrite it with LeRobot's write_tasks")
        tasks[index] = text
    return tasks


def _episode_fields(video_keys: Sequence[str]) -> dict[str, type | tuple[type, ...]]:
    fields: dict[str, type | tuple[type, ...]] = {
        "episode_index": int, "length": int, "data/chunk_index": int, "data/file_index": int,
        "dataset_from_index": int, "dataset_to_index": int, "tasks": list,
    }
    for key in video_keys:
        fields.update({f"videos/{key}/chunk_index": int, f"videos/{key}/file_index": int,
                       f"videos/{key}/from_timestamp": (int, float),
                       f"videos/{key}/to_timestamp": (int, float)})
    return fields


def read_episodes(root: Path, info: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The rows of ``meta/episodes/*/*.parquet`` (LeRobot's order), without ``stats/`` columns.

    Row ``i`` is episode ``i`` (LeRobot indexes its episodes table by position).

    Raises:
        CorruptEpisodeError: a missing or malformed column (named with its file and row).
    """
    files = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise EpisodeNotFoundError(
            f"{str(root / EPISODES_DIR)!r} holds no chunk-*/file-*.parquet; a LeRobot v3 "
            "dataset lists its episodes there"
        )
    video_keys = [k for k, ft in info["features"].items() if ft["dtype"] == "video"]
    fields = _episode_fields(video_keys)
    rows: list[dict[str, Any]] = []
    for file in files:
        table = read_table(file, what="episodes")
        missing = sorted(set(fields) - set(table.column_names))
        if missing:
            raise CorruptEpisodeError(
                f"{str(file)!r}: episodes table lacks columns {missing}; expected LeRobot v3's "
                "episode metadata (re-create it with LeRobot)"
            )
        cols = [c for c in table.column_names if not c.startswith("stats/")]
        for k, row in enumerate(table.select(cols).to_pylist()):
            for name, kind in fields.items():
                value = row[name]
                if not isinstance(value, kind) or isinstance(value, bool):
                    raise _bad(file, f"row {k} column {name!r}", f"a {kind}", value,
                               "re-create the episodes table with LeRobot")
            if row["length"] != row["dataset_to_index"] - row["dataset_from_index"] or (
                    row["length"] <= 0):
                raise _bad(file, f"row {k}", "length == dataset_to_index - dataset_from_index > 0",
                           [row["length"], row["dataset_from_index"], row["dataset_to_index"]],
                           "fix the episode's row")
            if row["episode_index"] != len(rows):
                raise _bad(file, f"row {k} column 'episode_index'", f"{len(rows)} (rows are "
                           "episodes 0, 1, ... in order)", row["episode_index"],
                           "re-create the episodes table with LeRobot")
            rows.append(row)
    return rows


def tasks_table(tasks: Sequence[str]) -> Any:
    """``meta/tasks.parquet`` as LeRobot's ``write_tasks`` writes it (pandas index = task)."""
    import pyarrow as pa

    meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(list(tasks), pa.string())})
    return table.replace_schema_metadata({"pandas": json.dumps(meta)})


# --- statistics ---------------------------------------------------------------------------
def _quantiles_from_counts(counts: np.ndarray, qs: Sequence[float]) -> np.ndarray:
    """``np.quantile`` (linear) of the values 0..255 occurring ``counts`` times each."""
    cum = np.cumsum(counts)
    n = int(cum[-1])
    out = []
    for q in qs:
        pos = q * (n - 1)
        lo, hi = int(np.floor(pos)), int(np.ceil(pos))
        vlo, vhi = np.searchsorted(cum, lo, side="right"), np.searchsorted(cum, hi, side="right")
        out.append(vlo + (vhi - vlo) * (pos - lo))
    return np.asarray(out, dtype=np.float64)


def _sample_indices(length: int) -> np.ndarray:
    """LeRobot's ``sample_indices``: up to ``max(100, min(len**0.75, 10000))`` frames."""
    count = min(length, max(100, min(int(length**0.75), 10_000)))
    return np.round(np.linspace(0, length - 1, count)).astype(int)


def episode_stats(array: np.ndarray, *, camera: bool) -> dict[str, np.ndarray]:
    """One episode's stats of a feature, as LeRobot's ``compute_episode_stats`` makes them.

    Cameras: per channel over LeRobot's sample of frames (``sample_indices``, frames of
    300 pixels or more subsampled to about 150), scaled to [0, 1], shaped ``(3, 1, 1)``;
    their quantiles are exact (from the 256-bin histogram).

    Examples:
        >>> s = episode_stats(np.array([[0.0, 1.0], [2.0, 3.0]]), camera=False)
        >>> s["mean"].tolist(), s["count"].tolist(), s["q50"].tolist()
        ([1.0, 2.0], [2], [1.0, 2.0])
    """
    keys = [f"q{int(q * 100):02d}" for q in QUANTILES]
    if camera:
        frames = array[_sample_indices(len(array))]
        height, width = frames.shape[1:3]
        if max(height, width) >= 300:  # LeRobot's auto_downsample_height_width
            step = int(width / 150) if width > height else int(height / 150)
            frames = frames[:, ::step, ::step]
        stats: dict[str, list[Any]] = {k: [] for k in ("min", "max", "mean", "std", *keys)}
        for c in range(3):
            counts = np.bincount(frames[..., c].ravel(), minlength=256).astype(np.float64)
            values = np.arange(256, dtype=np.float64)
            mean = float((counts * values).sum() / counts.sum())
            std = float(np.sqrt((counts * (values - mean) ** 2).sum() / counts.sum()))
            nonzero = np.flatnonzero(counts)
            row = [nonzero[0], nonzero[-1], mean, std, *_quantiles_from_counts(counts, QUANTILES)]
            for name, value in zip(stats, row, strict=True):
                stats[name].append(float(value) / 255.0)
        out = {k: np.asarray(v).reshape(3, 1, 1) for k, v in stats.items()}
        out["count"] = np.array([len(frames)])
        return out
    data = array.astype(np.float64).reshape(len(array), -1) if array.ndim > 1 else (
        array.astype(np.float64)[:, None])
    out = {"min": data.min(0), "max": data.max(0), "mean": data.mean(0), "std": data.std(0),
           "count": np.array([len(data)])}
    for key, q in zip(keys, np.quantile(data, QUANTILES, axis=0), strict=True):
        out[key] = q
    return out


def aggregate_stats(per_episode: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset stats from episode stats (LeRobot's ``aggregate_feature_stats``).

    Means weighted by count, the pooled variance, elementwise min/max, quantiles as
    count-weighted means.
    """
    counts = np.stack([s["count"] for s in per_episode]).astype(np.float64)
    total = counts.sum()
    shape = (-1,) + (1,) * (per_episode[0]["mean"].ndim)
    w = (counts / total).reshape(shape)
    means = np.stack([s["mean"] for s in per_episode])
    mean = (w * means).sum(0)
    var = (w * (np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {"min": np.min(np.stack([s["min"] for s in per_episode]), 0),
           "max": np.max(np.stack([s["max"] for s in per_episode]), 0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(total)])}
    for key in per_episode[0]:
        if key.startswith("q"):
            out[key] = (w * np.stack([s[key] for s in per_episode])).sum(0)
    return out
