"""LeRobot v3 import/export (``envs/lerobot.py``) on tiny 32x32 datasets.

Two sources: a Knonik dataset exported by the project's own :func:`export_lerobot`
(round trip), and a LeRobot v3 directory written here from the layout LeRobot documents
(``LeRobotDataset``'s docstring and ``lerobot/datasets/utils.py``: ``meta/info.json``
keys, the ``data/`` and ``meta/episodes/`` parquet columns, ``meta/tasks.parquet`` with
the task strings as the pandas index, several episodes packed in one mp4), written with
pyarrow and PyAV directly so the importer is not only checked against our exporter.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from knonik_torchrl.cli import main
from knonik_torchrl.envs.lerobot import export_lerobot, import_lerobot, is_lerobot_dataset
from knonik_torchrl.envs.lerobot_meta import import_keys
from knonik_torchrl.errors import (
    CodecError,
    CorruptEpisodeError,
    DatasetExistsError,
    EpisodeNotFoundError,
    InvalidArgumentError,
    InvalidEpisodeError,
    SchemaMismatchError,
    UnsupportedFormatVersionError,
)
from knonik_torchrl.format import Dataset, DatasetWriter

FPS, SIZE = 10, 32
TASKS = ["pick the red cube", "place it in the bowl", "open the drawer"]
#: (length, task index of each frame): episode 1 switches task half way.
EPISODES = [(9, [0] * 9), (7, [1] * 4 + [0] * 3), (6, [2] * 6)]
#: PSNR (dB) of these smooth 32x32 frames after one LeRobot-style encode (4:2:0, crf 30,
#: g 2), measured 35.7-39.9 (SVT-AV1) and 31.6-33.9 (x264); the bounds leave ~2 dB.
MIN_PSNR = {"libsvtav1": 33.0, "h264": 29.0}


def smooth_frames(length: int, seed: int) -> np.ndarray:
    """Moving low-frequency colour patterns, (T, 32, 32, 3) uint8 (no noise)."""
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, 3)
    t = np.arange(length)[:, None, None]
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    chans = [128 + 80 * np.sin(2 * np.pi * (xx + 0.7 * t) / SIZE + p)
             * np.cos(2 * np.pi * (yy - 0.4 * t) / (2 * SIZE) + p) for p in phase]
    return np.clip(np.stack(chans, axis=-1), 0, 255).astype(np.uint8)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255**2 / mse))


def decode_all(path: Path) -> np.ndarray:
    """Every frame of an mp4, in order (the reference for the importer's seeks)."""
    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])])


# --- a LeRobot v3 dataset written from LeRobot's documented layout ----------------------
def _png(image: np.ndarray) -> bytes:
    cc = av.CodecContext.create("png", "w")
    cc.width, cc.height, cc.pix_fmt = image.shape[1], image.shape[0], "rgb24"
    frame = av.VideoFrame.from_ndarray(image, format="rgb24")
    return b"".join(bytes(p) for p in [*cc.encode(frame), *cc.encode(None)])


def _tasks_parquet(path: Path, layout: str) -> None:
    index = pa.array(range(len(TASKS)), pa.int64())
    if layout == "column":  # task_index | task, as in LeRobot's v2.1 -> v3.0 notes
        pq.write_table(pa.table({"task_index": index, "task": TASKS}), path)
        return
    # pd.DataFrame({"task_index": [...]}, index=tasks).to_parquet(path) with pandas 3
    pandas = {"index_columns": ["__index_level_0__"], "column_indexes": [
        {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "str",
         "metadata": {"encoding": "UTF-8"}}], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
         "numpy_type": "int64", "metadata": None},
        {"name": None, "field_name": "__index_level_0__", "pandas_type": "object",
         "numpy_type": "str", "metadata": None}], "attributes": {},
        "creator": {"library": "pyarrow", "version": "26.0.1"}, "pandas_version": "3.1.2"}
    table = pa.table({"task_index": index,
                      "__index_level_0__": pa.array(TASKS, pa.large_string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas)}), path)


def _encode_stream(path: Path, frames: list[np.ndarray]) -> None:
    """One continuous SVT-AV1 stream (LeRobot's settings) holding several episodes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libsvtav1", FPS, options={"g": "2", "crf": "30", "preset": "12"})
        stream.pix_fmt, stream.width, stream.height = "yuv420p", SIZE, SIZE
        for episode in frames:
            for image in episode:
                out.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        out.mux(stream.encode(None))


def _features(extra: bool) -> dict:
    video_info = {"video.height": SIZE, "video.width": SIZE, "video.codec": "av1",
                  "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": FPS,
                  "video.channels": 3, "has_audio": False}
    features = {
        "observation.images.front": {"dtype": "video", "shape": [SIZE, SIZE, 3],
                                     "names": ["height", "width", "channels"],
                                     "info": video_info},
        "observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "g"]},
        "action": {"dtype": "float32", "shape": [3], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
    }
    if extra:
        features.update({
            "observation.images.wrist": {"dtype": "image", "shape": [SIZE, SIZE, 3],
                                         "names": ["height", "width", "channels"]},
            "observation.state.velocity": {"dtype": "float32", "shape": [2], "names": None},
            "language": {"dtype": "string", "shape": [1], "names": None},
        })
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        features[name] = {"dtype": "float32" if name == "timestamp" else "int64",
                          "shape": [1], "names": None}
    return features


def _columns(e: int, start: int, extra: bool, rng: np.random.Generator) -> dict:
    length, tasks = EPISODES[e]
    cols = {
        "observation.state": rng.normal(size=(length, 4)).astype(np.float32),
        "action": rng.normal(size=(length, 3)).astype(np.float32),
        "next.done": np.arange(length) == length - 1,
        "timestamp": (np.arange(length) / FPS).astype(np.float32),
        "frame_index": np.arange(length, dtype=np.int64),
        "episode_index": np.full(length, e, dtype=np.int64),
        "index": np.arange(start, start + length, dtype=np.int64),
        "task_index": np.array(tasks, dtype=np.int64),
    }
    if extra:
        cols["observation.images.wrist"] = smooth_frames(length, seed=50 + e)
        cols["observation.state.velocity"] = rng.normal(size=(length, 2)).astype(np.float32)
        cols["language"] = [f"say {e}"] * length
    return cols


def _arrow(name: str, values) -> pa.Array:
    if name == "observation.state":  # fixed-size list, as datasets writes List(length=4)
        return pa.FixedSizeListArray.from_arrays(pa.array(values.ravel()), 4)
    if name in ("action", "observation.state.velocity"):  # a plain list column is read too
        return pa.array(list(values), pa.list_(pa.float32()))
    if name == "observation.images.wrist":
        return pa.array([{"bytes": _png(im), "path": f"frame-{k:06d}.png"}
                         for k, im in enumerate(values)])
    return pa.array(values)


def write_documented_dataset(root: Path, *, tasks_layout: str = "pandas", extra: bool = False
                             ) -> dict:
    """Episodes 0 and 1 share data file-000 and video file-000; episode 2 is in file-001."""
    rng = np.random.default_rng(3)
    frames = [smooth_frames(n, seed=10 + e) for e, (n, _) in enumerate(EPISODES)]
    files = {0: [0, 1], 1: [2]}
    columns, rows, start = [], [], 0
    for file_index, members in files.items():
        video = f"videos/observation.images.front/chunk-000/file-{file_index:03d}.mp4"
        _encode_stream(root / video, [frames[e] for e in members])
        table, offset = [], 0.0
        for e in members:
            length, tasks = EPISODES[e]
            cols = _columns(e, start, extra, rng)
            columns.append(cols)
            table.append(pa.table({n: _arrow(n, v) for n, v in cols.items()}))
            rows.append({
                "episode_index": e, "tasks": sorted({TASKS[t] for t in tasks}), "length": length,
                "data/chunk_index": 0, "data/file_index": file_index,
                "dataset_from_index": start, "dataset_to_index": start + length,
                "videos/observation.images.front/chunk_index": 0,
                "videos/observation.images.front/file_index": file_index,
                "videos/observation.images.front/from_timestamp": offset,
                "videos/observation.images.front/to_timestamp": offset + length / FPS,
                "stats/action/mean": cols["action"].mean(0).astype(np.float64).tolist(),
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            })
            start += length
            offset += length / FPS
        path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(table), path)
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    _tasks_parquet(root / "meta/tasks.parquet", tasks_layout)
    info = {
        "codebase_version": "v3.0", "robot_type": "koch", "total_episodes": len(EPISODES),
        "total_frames": start, "total_tasks": len(TASKS), "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": FPS,
        "splits": {"train": f"0:{len(EPISODES)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": _features(extra),
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/stats.json").write_text(json.dumps({"action": {"mean": [0.0, 0.0, 0.0]}}))
    return {"info": info, "columns": columns, "frames": frames, "rows": rows}


@pytest.fixture(scope="module")
def documented(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot") / "koch_demo"
    return root, write_documented_dataset(root)


@pytest.fixture(scope="module")
def knonik_source(tmp_path_factory):
    """A Knonik dataset of 3 episodes: two cameras, float64/float32/uint8/bool arrays."""
    root = tmp_path_factory.mktemp("knonik") / "ds"
    rng = np.random.default_rng(0)
    with DatasetWriter(root) as w:
        for i, n in enumerate((12, 9, 15)):
            w.add_episode({
                "obs/agentview_rgb": smooth_frames(n, seed=i),
                "obs/eye_in_hand_rgb": smooth_frames(n, seed=100 + i),
                "obs/joint_states": rng.normal(size=(n, 7)),
                "obs/gripper_states": rng.normal(size=(n, 2)).astype(np.float32),
                "actions": rng.normal(size=(n, 7)),
                "rewards": (np.arange(n) == n - 1).astype(np.uint8),
                "dones": np.arange(n) == n - 1,
            }, metadata={"task": f"task_{i % 2}", "language_instruction": f"do thing {i % 2}",
                         "fps": FPS})
    return root


# --- (a) round trip through our exporter and importer --------------------------------------
@pytest.mark.parametrize("vcodec", ["libsvtav1", "h264"])
def test_export_then_import_keeps_low_dim_bit_exact_and_frames_close(knonik_source, tmp_path,
                                                                     vcodec):
    dst = export_lerobot(knonik_source, tmp_path / "le", vcodec=vcodec, progress=False)
    assert is_lerobot_dataset(dst)
    info = json.loads((dst / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 36, 2)
    cam = info["features"]["obs.agentview_rgb"]
    assert cam["dtype"] == "video" and cam["shape"] == [SIZE, SIZE, 3]
    assert cam["info"]["video.codec"] == {"libsvtav1": "av1", "h264": "h264"}[vcodec]
    assert cam["info"]["video.pix_fmt"] == "yuv420p"
    assert list(info["features"])[-5:] == ["timestamp", "frame_index", "episode_index",
                                           "index", "task_index"]
    # all episodes of a camera packed back to back in one file
    episodes = pq.read_table(dst / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    key = "videos/obs.agentview_rgb"
    assert [e[f"{key}/file_index"] for e in episodes] == [0, 0, 0]
    assert [e[f"{key}/from_timestamp"] for e in episodes] == pytest.approx([0, 1.2, 2.1])
    assert [e["tasks"] for e in episodes] == [["do thing 0"], ["do thing 1"], ["do thing 0"]]
    assert len(decode_all(dst / "videos/obs.agentview_rgb/chunk-000/file-000.mp4")) == 36

    report = import_lerobot(dst, tmp_path / "back", progress=False)
    assert report.episodes == 3
    src, back = Dataset(knonik_source), Dataset(tmp_path / "back")
    assert set(back.schema) == set(src.schema) | {"timestamp", "frame_index"}
    for i in range(3):
        a, b = src.read_episode(i), back.read_episode(i)
        for k, v in a.items():
            if k.endswith("_rgb"):
                assert psnr(v, b[k]) >= MIN_PSNR[vcodec], (i, k)
            else:
                assert b[k].dtype == v.dtype and np.array_equal(b[k], v), (i, k)
        assert np.array_equal(b["timestamp"], (np.arange(len(a["actions"])) / FPS)
                              .astype(np.float32))
        m = back.episode(i).metadata
        assert (m["task"], m["episode_index"], m["fps"]) == (f"do thing {i % 2}", i, FPS)


def test_export_writes_lerobots_tables(knonik_source, tmp_path):
    dst = export_lerobot(knonik_source, tmp_path / "le", progress=False)
    data = pq.read_table(dst / "data/chunk-000/file-000.parquet")
    assert data.column_names == ["obs.joint_states", "obs.gripper_states", "actions", "rewards",
                                 "dones", "timestamp", "frame_index", "episode_index", "index",
                                 "task_index"]
    assert data.schema.field("actions").type == pa.list_(pa.float64(), 7)
    assert data.schema.field("rewards").type == pa.uint8()
    assert data["index"].to_pylist() == list(range(36))
    assert data["task_index"].to_pylist()[:13] == [0] * 12 + [1]
    hf = json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["actions"] == {"feature": {"dtype": "float64", "_type": "Value"}, "length": 7,
                             "_type": "List"}
    tasks = pq.read_table(dst / "meta/tasks.parquet")
    index = json.loads(tasks.schema.metadata[b"pandas"])["index_columns"]
    assert index == ["__index_level_0__"]
    assert tasks["__index_level_0__"].to_pylist() == ["do thing 0", "do thing 1"]
    episodes = pq.read_table(dst / "meta/episodes/chunk-000/file-000.parquet")
    for column in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                   "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
                   "meta/episodes/file_index", "videos/obs.eye_in_hand_rgb/to_timestamp",
                   "stats/actions/mean", "stats/obs.agentview_rgb/q99"):
        assert column in episodes.column_names, column
    stats = json.loads((dst / "meta/stats.json").read_text())
    assert stats["index"]["max"] == [35] and stats["index"]["count"] == [36]
    assert np.asarray(stats["obs.agentview_rgb"]["mean"]).shape == (3, 1, 1)
    actions = np.concatenate([Dataset(knonik_source).read_episode(i)["actions"]
                              for i in range(3)])
    assert stats["actions"]["mean"] == pytest.approx(actions.mean(0).tolist())
    assert stats["actions"]["std"] == pytest.approx(actions.std(0).tolist())


# --- (b) a dataset written from LeRobot's documented layout ----------------------------------
@pytest.mark.parametrize("tasks_layout", ["pandas", "column"])
def test_documented_layout_imports_every_feature(tmp_path, tasks_layout):
    root = tmp_path / "koch_demo"
    made = write_documented_dataset(root, tasks_layout=tasks_layout)
    report = import_lerobot(root, tmp_path / "k", progress=False)
    assert (report.episodes, report.skipped) == (3, 0)
    ds = Dataset(tmp_path / "k")
    assert set(ds.schema) == {"observation/images/front", "observation/state", "action",
                              "next/done", "timestamp", "frame_index", "task_index"}
    assert ds.episode_lengths.tolist() == [9, 7, 6]
    packed = decode_all(root / "videos/observation.images.front/chunk-000/file-000.mp4")
    alone = decode_all(root / "videos/observation.images.front/chunk-000/file-001.mp4")
    expected_frames = [packed[:9], packed[9:16], alone]
    for e in range(3):
        got, cols = ds.read_episode(e), made["columns"][e]
        assert np.array_equal(got["observation/images/front"], expected_frames[e])
        assert psnr(got["observation/images/front"], made["frames"][e]) >= MIN_PSNR["libsvtav1"]
        for name, key in (("observation.state", "observation/state"), ("action", "action"),
                          ("next.done", "next/done"), ("timestamp", "timestamp"),
                          ("frame_index", "frame_index")):
            assert got[key].dtype == cols[name].dtype and np.array_equal(got[key], cols[name])
    m1 = ds.episode(1).metadata
    assert m1["tasks"] == [TASKS[1], TASKS[0]] and m1["task"] == TASKS[1]
    assert (m1["task_id"], m1["episode_index"], m1["demo_id"], m1["fps"]) == (1, 1, 1, FPS)
    assert m1["source_file"] == "koch_demo" and "lerobot_info" not in m1
    assert ds.read_episode(1)["task_index"].tolist() == [0, 0, 0, 0, 1, 1, 1]
    m0 = ds.episode(0).metadata
    assert m0["lerobot_info"] == made["info"] and m0["tasks"] == [TASKS[0]]
    assert m0["lerobot_keys"]["observation.images.front"] == "observation/images/front"


def test_images_strings_and_renames(tmp_path):
    root = tmp_path / "extra"
    made = write_documented_dataset(root, extra=True)
    with pytest.raises(InvalidEpisodeError, match=re.escape(
            "keys 'observation/state' and 'observation/state/velocity': 'observation/state' is "
            "an array and also a prefix of 'observation/state/velocity'")):
        import_lerobot(root, tmp_path / "k", progress=False)
    assert not (tmp_path / "k").exists()
    import_lerobot(root, tmp_path / "k", progress=False,
                   rename={"observation.state.velocity": "observation/velocity"})
    ds = Dataset(tmp_path / "k")
    got = ds.read_episode(2)
    assert np.array_equal(got["observation/images/wrist"], made["columns"][2][
        "observation.images.wrist"])  # PNG is lossless
    assert np.array_equal(got["observation/velocity"],
                          made["columns"][2]["observation.state.velocity"])
    assert ds.episode(2).metadata["lerobot_strings"] == {"language": "say 2"}


def test_lerobot_to_knonik_to_lerobot(documented, tmp_path):
    root, made = documented
    import_lerobot(root, tmp_path / "k", progress=False)
    out = export_lerobot(tmp_path / "k", tmp_path / "again", progress=False)
    info = json.loads((out / "meta/info.json").read_text())
    assert info["robot_type"] == "koch"
    assert info["features"]["observation.state"]["names"] == ["x", "y", "z", "g"]
    assert set(info["features"]) == set(made["info"]["features"])
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    for name in ("observation.state", "action", "next.done", "timestamp", "frame_index",
                 "episode_index", "index", "task_index"):
        expected = np.concatenate([c[name] for c in made["columns"]])
        column = data[name].combine_chunks()
        values = column.flatten() if pa.types.is_fixed_size_list(column.type) else column
        got = values.to_numpy(zero_copy_only=False).reshape(expected.shape)
        assert got.dtype == expected.dtype and np.array_equal(got, expected), name
    source = np.concatenate([decode_all(p) for p in sorted(
        (root / "videos/observation.images.front/chunk-000").glob("*.mp4"))])
    again = decode_all(out / "videos/observation.images.front/chunk-000/file-000.mp4")
    assert psnr(again, source) >= 36.0  # second generation vs the frames LeRobot would load
    tasks = pq.read_table(out / "meta/tasks.parquet")["__index_level_0__"].to_pylist()
    assert tasks == [TASKS[0], TASKS[1], TASKS[2]]


def test_the_round_trip_keeps_lerobots_task_numbering(tmp_path, monkeypatch):
    monkeypatch.setitem(globals(), "EPISODES", [(9, [2] * 9), (7, [2] * 4 + [0] * 3), (6, [2] * 6)])
    made = write_documented_dataset(tmp_path / "src")  # task 2 first, task 1 unused
    import_lerobot(tmp_path / "src", tmp_path / "k", progress=False)
    out = export_lerobot(tmp_path / "k", tmp_path / "again", progress=False)
    got = np.concatenate([pq.read_table(f)["task_index"].to_numpy()
                          for f in sorted((out / "data").rglob("*.parquet"))])  # fmt: skip
    assert got.tolist() == np.concatenate([c["task_index"] for c in made["columns"]]).tolist()
    tasks = pq.read_table(out / "meta/tasks.parquet")["__index_level_0__"].to_pylist()
    assert tasks == TASKS  # every task, at its own index
    assert json.loads((out / "meta/info.json").read_text())["total_tasks"] == 3


def test_import_resumes_and_workers_give_the_same_episodes(documented, tmp_path):
    root, _ = documented
    one = tmp_path / "one"
    import_lerobot(root, one, progress=False)
    again = import_lerobot(root, one, progress=False)
    assert (again.episodes, again.skipped) == (0, 3)
    import_lerobot(root, tmp_path / "two", workers=2, progress=False)
    a, b = Dataset(one), Dataset(tmp_path / "two")
    for i in range(3):
        x, y = a.read_episode(i), b.read_episode(i)
        assert all(np.array_equal(x[k], y[k]) for k in x)


def test_appending_follows_the_destinations_task_index_key(documented, tmp_path, monkeypatch):
    root, _ = documented  # episode 1 switches task: its import stores a task_index key
    single = tmp_path / "single" / "one_task_each"
    monkeypatch.setitem(globals(), "EPISODES", [(9, [0] * 9), (7, [1] * 7), (6, [2] * 6)])
    write_documented_dataset(single)
    import_lerobot(root, tmp_path / "k", progress=False)
    import_lerobot(single, tmp_path / "k", progress=False)  # one task each: the key anyway
    ds = Dataset(tmp_path / "k")
    assert len(ds) == 6 and ds.read_episode(4)["task_index"].tolist() == [0] * 7
    import_lerobot(single, tmp_path / "plain", progress=False)
    assert "task_index" not in Dataset(tmp_path / "plain").schema
    with pytest.raises(SchemaMismatchError, match=re.escape(
            "episode 1: the episode switches task mid-episode (['place it in the bowl', "
            "'pick the red cube']), but the destination was imported when every episode had "
            "one task")):
        import_lerobot(root, tmp_path / "plain", progress=False)


def test_a_frame_off_its_timestamp_is_refused_unless_tolerated(documented, tmp_path):
    root = tmp_path / "shifted"
    shutil.copytree(documented[0], root)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(path).to_pylist()
    rows[1]["videos/observation.images.front/from_timestamp"] += 0.03
    pq.write_table(pa.Table.from_pylist(rows), path)
    video = root / "videos/observation.images.front/chunk-000/file-000.mp4"
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            f"{str(video)!r} (observation.images.front): no frame within 0.0001 s of "
            "timestamp 0.930000 s (the nearest decoded frame is at 0.900000 s)")):
        import_lerobot(root, tmp_path / "k", progress=False)
    import_lerobot(root, tmp_path / "k2", progress=False, tolerance_s=0.04)
    assert Dataset(tmp_path / "k2").episode_lengths.tolist() == [9, 7, 6]


# --- bad input ----------------------------------------------------------------------------
def _broken(documented, tmp_path, change) -> Path:
    root = tmp_path / "bad"
    shutil.copytree(documented[0], root)
    info = json.loads((root / "meta/info.json").read_text())
    change(info)
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


BAD_INFO = {
    "version": (lambda i: i.update(codebase_version="v2.1"), UnsupportedFormatVersionError,
                "codebase_version is 'v2.1'; expected a LeRobot v3 dataset ('v3.0'); convert "
                "older ones with LeRobot's convert_dataset_v21_to_v30 first"),
    "fps": (lambda i: i.pop("fps"), CorruptEpisodeError,
            "fps: expected a positive number, got null; set the dataset's frame rate"),
    "dtype": (lambda i: i["features"]["action"].update(dtype="audio"), CorruptEpisodeError,
              "features['action'].dtype: expected one of"),
    "shape": (lambda i: i["features"]["action"].update(shape=[0]), CorruptEpisodeError,
              "features['action'].shape: expected a list of positive integers, got [0]"),
    "escape": (lambda i: i.update(video_path="../{video_key}.mp4"), CorruptEpisodeError,
               "path '../observation.images.front.mp4' leaves the dataset directory"),
    "template": (lambda i: i.update(data_path="data/{episode_index}.parquet"),
                 CorruptEpisodeError, "path template 'data/{episode_index}.parquet' cannot be "
                 "filled (unknown fields ['episode_index'])"),
}


def _set_dtype(name: str, dtype: str):
    return lambda info: info["features"][name].update(dtype=dtype)


def test_import_refuses_a_dtype_that_would_change_values(documented, tmp_path):
    data = documented[0] / "data/chunk-000/file-000.parquet"
    cases = [("observation.state", "float16", "float32"), ("action", "int32", "float32"),
             ("frame_index", "float64", "int64")]  # int64 -> float64 rounds above 2**53
    for name, declared, stored in cases:
        root = _broken(documented, tmp_path, _set_dtype(name, declared))
        with pytest.raises(CorruptEpisodeError, match=re.escape(
                f"{str(root / data.relative_to(documented[0]))!r} episode 0 column {name!r}: "
                f"stored as {stored}, meta/info.json declares {declared}; reading it as "
                f"{declared} would change values, so it is refused: declare the column's "
                f"dtype as {stored} in meta/info.json")):
            import_lerobot(root, tmp_path / "k", progress=False)
        shutil.rmtree(root)
    # an exact widening is read as declared, every value unchanged
    root = _broken(documented, tmp_path, _set_dtype("action", "float64"))
    import_lerobot(root, tmp_path / "wide", progress=False)
    got = Dataset(tmp_path / "wide").read_episode(1)["action"]
    assert got.dtype == np.float64
    assert np.array_equal(got, documented[1]["columns"][1]["action"].astype(np.float64))


@pytest.mark.parametrize("fps, step", [(5, 0.1), (20, 0.1)])
def test_import_refuses_an_fps_the_timestamps_contradict(documented, tmp_path, fps, step):
    root = _broken(documented, tmp_path, lambda info: info.update(fps=fps))
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            f"{str(root / 'meta/info.json')!r}: fps is {fps} (a step of {1 / fps:.6f} s), but "
            f"{str(root / 'data/chunk-000/file-000.parquet')!r} episode 0 column 'timestamp' "
            f"advances by a median {step:.6f} s per frame ({1 / step:g} fps); fix fps in "
            "meta/info.json")):
        import_lerobot(root, tmp_path / "k", progress=False)


def test_import_tolerates_timestamp_jitter(documented, tmp_path):
    root = tmp_path / "jitter"
    shutil.copytree(documented[0], root)
    path = root / "data/chunk-000/file-001.parquet"  # episode 2 alone
    table = pq.read_table(path)
    stamps = table["timestamp"].to_numpy().astype(np.float64)
    stamps[1:] += np.random.default_rng(0).uniform(-2e-5, 2e-5, len(stamps) - 1)
    column = table.schema.get_field_index("timestamp")
    pq.write_table(table.set_column(column, "timestamp", pa.array(stamps.astype(np.float32))),
                   path)
    import_lerobot(root, tmp_path / "k", progress=False, tolerance_s=1e-4)
    assert Dataset(tmp_path / "k").episode_lengths.tolist() == [9, 7, 6]


@pytest.mark.parametrize("case", list(BAD_INFO))
def test_bad_info_json_is_refused_naming_the_field(documented, tmp_path, case):
    change, error, message = BAD_INFO[case]
    root = _broken(documented, tmp_path, change)
    with pytest.raises(error, match=re.escape(message)):
        import_lerobot(root, tmp_path / "k", progress=False)
    assert not (tmp_path / "k").exists()


def test_unreadable_info_and_missing_tables(documented, tmp_path):
    root = tmp_path / "bad"
    shutil.copytree(documented[0], root)
    (root / "meta/info.json").write_text("{not json")
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            f"{str(root / 'meta/info.json')!r}: not valid JSON")):
        import_lerobot(root, tmp_path / "k", progress=False)
    shutil.copy(documented[0] / "meta/info.json", root / "meta/info.json")
    shutil.rmtree(root / "meta/episodes")
    with pytest.raises(EpisodeNotFoundError, match=re.escape(
            f"{str(root / 'meta/episodes')!r} holds no chunk-*/file-*.parquet")):
        import_lerobot(root, tmp_path / "k", progress=False)


def test_feature_names_that_collide_as_keys():
    features = {"a.b": {"dtype": "float32"}, "a/b": {"dtype": "float32"}}
    with pytest.raises(InvalidEpisodeError, match=re.escape(
            "d: features 'a.b' and 'a/b' both map to the Knonik key 'a/b' ('.' becomes '/'); "
            "rename one: import_lerobot(..., rename={'a/b': 'a/b_2'})")):
        import_keys(features, None, where="d")
    assert import_keys(features, {"a/b": "a_b"}, where="d") == {"a.b": "a/b", "a/b": "a_b"}


def test_export_refusals(knonik_source, tmp_path):
    with DatasetWriter(tmp_path / "nofps") as w:
        w.add_episode({"x": np.zeros((3, 2))})
    with pytest.raises(InvalidEpisodeError, match=re.escape(
            "the episodes' metadata give no single frame rate (fps []); pass fps= "
            "(knonik export-lerobot --fps F)")):
        export_lerobot(tmp_path / "nofps", tmp_path / "o1", progress=False)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetExistsError, match=re.escape(
            f"{str(tmp_path / 'busy')!r} already exists and holds files that are not a "
            "LeRobot dataset's (['notes.txt']), so it is never replaced")):
        export_lerobot(knonik_source, tmp_path / "busy", overwrite=True, progress=False)
    with DatasetWriter(tmp_path / "odd") as w:
        w.add_episode({"cam": np.zeros((2, 31, 32, 3), np.uint8)})
    for vcodec in ("libsvtav1", "h264"):  # refused from the schema, before any write
        with pytest.raises(CodecError, match=re.escape(
                f"{str(tmp_path / 'odd')} key 'cam': {vcodec} yuv420p needs even frame "
                "sizes, got 31x32; crop or pad the camera to an even size first")):
            export_lerobot(tmp_path / "odd", tmp_path / "o2", fps=10, vcodec=vcodec,
                           progress=False)
        assert not (tmp_path / "o2").exists()  # so a rerun needs no overwrite=True
    with DatasetWriter(tmp_path / "mat") as w:
        w.add_episode({"m": np.zeros((2, 3, 4))})
    with pytest.raises(InvalidEpisodeError, match=re.escape(
            "key 'm' has per-step shape [3, 4]; LeRobot columns are scalars or vectors")):
        export_lerobot(tmp_path / "mat", tmp_path / "o3", fps=10, progress=False)


def test_export_overwrites_only_a_lerobot_dataset(knonik_source, tmp_path):
    dst = export_lerobot(knonik_source, tmp_path / "le", progress=False, keys=["actions"])
    with pytest.raises(DatasetExistsError, match="pass --overwrite"):
        export_lerobot(knonik_source, dst, progress=False)
    export_lerobot(knonik_source, dst, overwrite=True, progress=False,
                   keys=["actions", "obs/agentview_rgb"])
    info = json.loads((dst / "meta/info.json").read_text())
    assert set(info["features"]) == {"actions", "obs.agentview_rgb", "timestamp", "frame_index",
                                     "episode_index", "index", "task_index"}


def test_export_writes_nan_values_and_a_failed_overwrite_keeps_the_old_export(
    knonik_source, tmp_path, monkeypatch
):
    from knonik_torchrl.envs import lerobot_export

    with DatasetWriter(tmp_path / "nan") as w:
        state = np.arange(10.0).reshape(5, 2)
        state[2, 1] = np.nan
        w.add_episode({"state": state})
    dst = export_lerobot(tmp_path / "nan", tmp_path / "le", fps=10, progress=False)
    umask = os.umask(0)
    os.umask(umask)
    assert dst.stat().st_mode & 0o777 == 0o777 & ~umask  # as mkdir makes it (built aside)
    stats = json.loads((dst / "meta/stats.json").read_text())  # NaN tokens, as LeRobot's
    assert stats["state"]["min"][0] == 0.0 and np.isnan(stats["state"]["min"][1])
    table = pq.read_table(next((dst / "data").rglob("*.parquet")))
    got = np.stack(table.column("state").to_pylist())
    assert got.tobytes() == state.tobytes()  # the values themselves, NaN included
    before = (dst / "meta/info.json").read_bytes()

    def failing(*args, **kwargs):
        raise OSError("disk trouble (simulated)")

    monkeypatch.setattr(lerobot_export._Exporter, "finish", failing)
    with pytest.raises(OSError, match="disk trouble"):
        export_lerobot(knonik_source, dst, overwrite=True, progress=False)
    assert (dst / "meta/info.json").read_bytes() == before  # the old export is still whole
    assert [p.name for p in tmp_path.iterdir() if "knonik-export" in p.name] == []


# --- command line ---------------------------------------------------------------------------
def test_cli_convert_detects_lerobot_and_export_lerobot(documented, tmp_path, capsys):
    root, _ = documented
    assert main(["convert", str(root), str(tmp_path / "k")]) == 0
    assert "converted 3 episodes" in capsys.readouterr().out
    assert Dataset(tmp_path / "k").episode(0).metadata["source_file"] == "koch_demo"
    out = tmp_path / "le"
    assert main(["export-lerobot", str(tmp_path / "k"), str(out), "--vcodec", "h264",
                 "--fps", "10"]) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["observation.images.front"]["info"]["video.codec"] == "h264"
    assert info["fps"] == 10


def test_cli_import_writes_to_a_url_and_refuses_options_it_would_ignore(documented, tmp_path,
                                                                        capsys):
    root, _ = documented
    url = f"memory://knonik-lerobot-{tmp_path.name}/ds"
    assert main(["convert", str(root), url, "--storage-options", "{}"]) == 0
    assert "converted 3 episodes" in capsys.readouterr().out
    assert len(Dataset(url)) == 3 and not any(tmp_path.iterdir())  # nothing written locally
    assert main(["convert", str(root), url]) == 0  # resumes from the URL
    assert "converted 0 episodes (3 already present)" in capsys.readouterr().out
    for given in (["--codec-plan", "search"], ["--codec-plan", "auto"],
                  ["--plan-episodes", "3"]):  # the defaults, given, are refused too
        assert main(["convert", str(root), str(tmp_path / "k"), *given]) == 2
        assert "--codec-plan and --plan-episodes apply to HDF5 and Knonik sources only" in (
            capsys.readouterr().err)


def test_cli_rename_imports_lerobot_keys_where_the_trainer_reads_them(documented, tmp_path,
                                                                      capsys):
    from knonik_torchrl.policies import PolicyConfig
    from knonik_torchrl.trainers.schema import fit_policy_config, source_schema

    root, _ = documented
    config = PolicyConfig(image_keys=("obs/front",), proprio_keys=("state",))
    assert main(["convert", str(root), str(tmp_path / "plain")]) == 0
    with pytest.raises(SchemaMismatchError, match=re.escape(
            "its observation keys are [] (it holds ['action', ")) as got:
        fit_policy_config(config, source_schema("knonik", tmp_path / "plain", task=None))
    assert "knonik convert --rename 'action=actions," in str(got.value)
    assert main(["convert", str(root), str(tmp_path / "k"), "--rename",
                 "action=actions,observation.images.front=obs/front,"
                 "observation.state=obs/state"]) == 0
    fitted = fit_policy_config(config, source_schema("knonik", tmp_path / "k", task=None))
    assert (fitted.image_keys, fitted.proprio_keys, fitted.action_dim) == (
        ("front",), (("state", 4),), 3)
    capsys.readouterr()
    with pytest.raises(SystemExit):  # a usage error
        main(["convert", str(root), str(tmp_path / "x"), "--rename", "action"])
    assert "expected comma-separated NAME=KEY pairs" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "k"), str(tmp_path / "y"), "--rename", "a=b"]) == 2
    assert "--rename applies to LeRobot sources" in capsys.readouterr().err  # keys kept


def test_cli_reports_a_bad_info_json(documented, tmp_path, capsys):
    root = _broken(documented, tmp_path, lambda i: i.update(codebase_version="v2.1"))
    assert main(["convert", str(root), str(tmp_path / "k")]) == 2
    assert "knonik convert: error: " in capsys.readouterr().err


def test_default_export_crf_is_lerobots_unless_the_frames_came_from_lerobot(
    knonik_source, tmp_path, monkeypatch
):
    from knonik_torchrl.envs import lerobot_export

    seen = []
    real = lerobot_export._Exporter

    def spy(dst, columns, rate, encoder, **kw):
        seen.append(encoder["crf"])
        return real(dst, columns, rate, encoder, **kw)

    monkeypatch.setattr(lerobot_export, "_Exporter", spy)
    first = export_lerobot(knonik_source, tmp_path / "le", progress=False)
    import_lerobot(first, tmp_path / "back", preset="lossless", progress=False)
    export_lerobot(tmp_path / "back", tmp_path / "again", progress=False)
    export_lerobot(knonik_source, tmp_path / "fixed", crf=25, progress=False)
    assert seen == [30, lerobot_export.REENCODE_CRF, 25]


def test_export_of_a_url_names_the_url_as_given(tmp_path, capsys):
    """Path() turned s3://bucket/ds into s3:/bucket/ds, and the error said that path was
    no Knonik dataset."""
    with pytest.raises(InvalidArgumentError, match=re.escape(
            "'s3://bucket/ds': export-lerobot reads a dataset from a local path")):
        export_lerobot("s3://bucket/ds", tmp_path / "out")
    assert main(["export-lerobot", "s3://bucket/ds", str(tmp_path / "out")]) == 2
    assert "'s3://bucket/ds': export-lerobot reads" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_second_dataset_of_the_same_directory_name_is_not_skipped(documented, tmp_path):
    """Resume matched episodes by directory name and index only: appending b/koch_demo
    after a/koch_demo skipped b's episodes 0-2 (lost, the result a mix of both)."""
    root, _ = documented
    other = tmp_path / "b" / root.name
    write_documented_dataset(other, extra=True)  # other data, the same directory name
    rename = {"observation.state.velocity": "observation/velocity"}
    dst = tmp_path / "k"
    first = tmp_path / "a" / root.name
    write_documented_dataset(first, extra=True)
    (first / "meta/stats.json").write_text("{}")
    import_lerobot(first, dst, progress=False, rename=rename)
    # the same directory name with other rows (lengths, timestamps): new episodes
    rows = pq.read_table(other / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    rows[0]["stats/action/mean"] = [9.0, 9.0, 9.0]
    pq.write_table(pa.Table.from_pylist(rows), other / "meta/episodes/chunk-000/file-000.parquet")
    report = import_lerobot(other, dst, progress=False, rename=rename)
    assert (report.episodes, report.skipped) == (0, 3)  # same rows and file sizes: present
    # now really other content in b's data file (one more column makes it larger)
    data = other / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    pq.write_table(table.append_column("extra", pa.array([0] * len(table))), data)
    report = import_lerobot(other, dst, progress=False, rename=rename)
    assert (report.episodes, report.skipped) == (2, 1) and len(Dataset(dst)) == 5


def test_import_checks_the_destination_and_names_bad_image_columns(documented, tmp_path,
                                                                   capsys):
    root, _ = documented
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(DatasetExistsError, match=re.escape("and is not empty: it holds")):
        import_lerobot(root, busy, progress=False)
    assert sorted(os.listdir(busy)) == ["notes.txt"]
    import_lerobot(root, tmp_path / "k", progress=False)
    assert main(["convert", str(root), str(tmp_path / "k"), "--preset", "lossy"]) == 2
    assert "holds a dataset written with preset 'lossless', not 'lossy'" in (
        capsys.readouterr().err)
    assert main(["convert", str(root), str(root)]) == 2
    assert "source and destination are the same directory" in capsys.readouterr().err
    extra = tmp_path / "extra"
    write_documented_dataset(extra, extra=True)
    rename = {"observation.state.velocity": "observation/velocity"}
    info = json.loads((extra / "meta/info.json").read_text())
    info["features"]["observation.images.wrist"]["shape"] = [8, 8, 3]  # frames are SIZE x SIZE
    (extra / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            f"column 'observation.images.wrist' frame 0: the image is {SIZE}x{SIZE}, the "
            "dataset's info.json declares shape [8, 8, 3]")):
        import_lerobot(extra, tmp_path / "k2", progress=False, rename=rename)
    info["features"]["observation.images.wrist"]["shape"] = [SIZE, SIZE, 3]
    info["features"]["ghost"] = {"dtype": "string", "shape": [1], "names": None}
    (extra / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(CorruptEpisodeError, match=re.escape(
            "no column 'ghost', which meta/info.json lists as a string feature")):
        import_lerobot(extra, tmp_path / "k3", progress=False, rename=rename)
