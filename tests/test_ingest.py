"""TorchRL collectors writing into KnonikStorage: staging, background commits, restarts."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from knonik_torchrl.errors import CorruptEpisodeError, ReadOnlyDatasetError, SchemaMismatchError
from knonik_torchrl.format import Dataset
from knonik_torchrl.format.staging import STAGING_DIR, StagingArea, read_records
from knonik_torchrl.samplers import KnonikWindowSampler
from knonik_torchrl.storages import KnonikStorage

pytest.importorskip("gymnasium")


def _collector(frames: int, *, envs: int = 1, per_batch: int = 64, seed: int = 0):
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv, SerialEnv

    if envs == 1:
        env = GymEnv("Pendulum-v1")
    else:
        env = SerialEnv(envs, lambda: GymEnv("Pendulum-v1"))
    env.set_seed(seed)
    return Collector(env, None, frames_per_batch=per_batch, total_frames=frames)


def _stream(n: int, *, start: int = 0, ends: tuple[int, ...] = (), pixels: bool = False):
    """``n`` steps of a synthetic stream (values encode the global step index)."""
    t = torch.arange(start, start + n)
    done = torch.zeros(n, 1, dtype=torch.bool)
    for e in ends:
        done[e - start] = True
    td = TensorDict(
        {
            "observation": torch.stack([t.float(), -t.float()], -1),
            "action": (t % 7).float()[:, None],
            "next": {"done": done, "reward": t.double()[:, None]},
        },
        [n],
    )
    if pixels:
        g = torch.Generator().manual_seed(start)
        td["pixels"] = torch.randint(0, 256, (n, 24, 24, 3), dtype=torch.uint8, generator=g)
    return td


def test_pendulum_collector_streams_episodes(tmp_path):
    """The issue's bar: 64-frame batches, 200-step Pendulum episodes."""
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    rb = TensorDictReplayBuffer(
        storage=storage, sampler=KnonikWindowSampler(8, seed=0), batch_size=4
    )
    collector = _collector(704)
    observations = []
    try:
        for i, batch in enumerate(collector):
            observations.append(batch["observation"].clone())
            rb.extend(batch)
            if (i + 1) * 64 == 512:
                storage.flush()
                assert storage.episode_lengths.tolist() == [200, 200]
                assert storage.staged_steps == 112 and len(rb) == 400
    finally:
        collector.shutdown()
    storage.flush()
    assert storage.episode_lengths.tolist() == [200, 200, 200]
    assert storage.staged_steps == 104 and len(rb) == 600
    stored = storage[torch.arange(600)]
    assert torch.equal(stored["observation"], torch.cat(observations)[:600])
    assert stored["next", "done"].dtype == torch.bool
    assert stored["next", "truncated"][[199, 399, 599]].all()
    assert "collector" not in stored.keys()
    sample = rb.sample()
    assert sample.batch_size == torch.Size([4, 8]) and sample["observation"].shape == (4, 8, 3)
    storage.close()
    meta = Dataset(tmp_path / "ds").episode(0).metadata
    assert meta["trajectory"] == ["traj", 0] and "staging_id" in meta


def test_synchronous_mode_commits_before_extend_returns(tmp_path):
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram", encode_workers=0)
    storage.set(None, _stream(10, ends=(3, 8)))
    assert storage.episode_lengths.tolist() == [4, 5] and storage.staged_steps == 1


def test_batched_env_rows_are_separate_trajectories(tmp_path):
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    rb = TensorDictReplayBuffer(storage=storage, sampler=KnonikWindowSampler(5), batch_size=2)
    collector = _collector(448, envs=2, per_batch=64)
    rows = []
    try:
        for batch in collector:
            assert batch.batch_size == torch.Size([2, 32])
            rows.append(batch["observation"].clone())
            rb.extend(batch)
    finally:
        collector.shutdown()
    storage.flush()
    assert storage.episode_lengths.tolist() == [200, 200] and storage.staged_steps == 48
    per_env = torch.cat(rows, dim=1)  # [2, 224, 3]
    got = {int(storage[s]["episode"]): storage[torch.arange(s, s + 200)] for s in (0, 200)}
    firsts = sorted(got.values(), key=lambda td: td["observation"][0, 0].item())
    wanted = sorted(per_env[:, :200], key=lambda x: x[0, 0].item())
    for td, want in zip(firsts, wanted, strict=True):
        assert torch.equal(td["observation"], want)
    storage.close()


def test_flat_batches_without_ids_continue_one_stream(tmp_path):
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    storage.set(None, _stream(6, ends=(2,)))
    storage.set(None, _stream(6, start=6, ends=(9,)))
    storage.set(None, _stream(6, start=12))
    storage.flush()
    assert storage.episode_lengths.tolist() == [3, 7] and storage.staged_steps == 8
    obs = storage[torch.arange(10)]["observation"][:, 0]
    assert obs.tolist() == list(range(10))


def test_traj_ids_group_interleaved_rows(tmp_path):
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    a, b = _stream(4, ends=(3,)), _stream(4, start=100)
    batch = torch.stack([a, b])  # [2, 4]
    batch["collector", "traj_ids"] = torch.tensor([[5, 5, 5, 5], [6, 6, 6, 6]])
    storage.set(None, batch)
    tail = _stream(2, start=104, ends=(105,))
    tail["collector", "traj_ids"] = torch.tensor([6, 6])
    storage.set(None, tail)
    storage.flush()
    assert storage.episode_lengths.tolist() == [4, 6]
    assert storage[torch.arange(4, 10)]["observation"][:, 0].tolist() == list(range(100, 106))


def test_schema_mismatch_is_refused_and_nothing_is_staged(tmp_path):
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    storage.set(None, _stream(5, ends=(4,)))
    storage.set(None, _stream(3, start=5))
    bad = _stream(3, start=8)
    bad["observation"] = bad["observation"].double()
    message = "key 'observation': expected dtype float32 with step shape (2,), got dtype float64"
    with pytest.raises(SchemaMismatchError, match=re.escape(message)):
        storage.set(None, bad)
    extra = _stream(3, start=8)
    extra["other"] = torch.zeros(3)
    with pytest.raises(SchemaMismatchError, match=re.escape("unexpected ['other']")):
        storage.set(None, extra)
    assert storage.staged_steps == 3
    with pytest.raises(ValueError, match=re.escape("cannot tell where trajectories end")):
        storage.set(None, TensorDict({"observation": torch.zeros(3, 2)}, [3]))
    storage.close()


def test_pixels_come_back_bit_exact_with_their_names(tmp_path):
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    first, second = _stream(7, pixels=True), _stream(5, start=7, ends=(11,), pixels=True)
    storage.set(None, first)
    storage.set(None, second)
    storage.flush()
    got = storage[torch.arange(12)]
    assert got["pixels"].dtype == torch.uint8
    assert torch.equal(got["pixels"], torch.cat([first["pixels"], second["pixels"]]))
    assert got["next", "reward"].dtype == torch.float32  # float_dtype, as for every storage
    raw = KnonikStorage(tmp_path / "ds", cache="ram", float_dtype=None)
    assert raw[torch.arange(12)]["next", "reward"].dtype == torch.float64
    assert Dataset(tmp_path / "ds").episode(0).codecs["pixels"] != ["zstd"]  # video-coded


def test_staged_bytes_stay_bounded_in_ram(tmp_path):
    bound = 3000
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram", staging_bytes=bound)
    pieces = []
    for k in range(12):
        piece = _stream(10, start=10 * k, ends=(119,) if k == 11 else (), pixels=True)
        pieces.append(piece)
        storage.set(None, piece)
        assert storage.staged_nbytes <= bound
    storage.flush()
    assert storage.episode_lengths.tolist() == [120]
    assert torch.equal(storage[torch.arange(120)]["pixels"], torch.cat(pieces)["pixels"])
    staged = os.listdir(tmp_path / "ds" / STAGING_DIR)
    assert [n for n in staged if n.startswith("traj-")] == []  # committed: removed
    assert len(staged) == 1 and staged[0].startswith("writer-")  # the live writer's lock
    storage.close()
    assert os.listdir(tmp_path / "ds" / STAGING_DIR) == []  # released, nothing staged


def test_close_keeps_or_commits_open_trajectories(tmp_path):
    keep = KnonikStorage(tmp_path / "a", writable=True, cache="ram")
    keep.set(None, _stream(5, ends=(1,)))
    keep.close()
    assert Dataset(tmp_path / "a").episode_lengths.tolist() == [2]
    again = KnonikStorage(tmp_path / "a", writable=True, cache="ram", resume_staged="continue")
    assert again.staged_steps == 3
    again.set(None, _stream(2, start=5, ends=(6,)))
    again.flush()
    assert again.episode_lengths.tolist() == [2, 5]
    assert again[torch.arange(2, 7)]["observation"][:, 0].tolist() == [2, 3, 4, 5, 6]

    commit = KnonikStorage(tmp_path / "b", writable=True, cache="ram", on_close="commit")
    commit.set(None, _stream(5, ends=(1,)))
    commit.close()
    ds = Dataset(tmp_path / "b")
    assert ds.episode_lengths.tolist() == [2, 3]
    assert ds.episode(1).metadata["truncated_by_writer"] is True
    with pytest.raises(ValueError, match=re.escape("on_close='later'")):
        KnonikStorage(tmp_path / "c", writable=True, on_close="later")


_CRASH = textwrap.dedent(
    """
    import os, sys, time, torch
    sys.path.insert(0, {tests!r})
    from test_ingest import _stream
    from knonik_torchrl.format import staging
    from knonik_torchrl.storages import KnonikStorage, ingest
    mode = sys.argv[1]
    if mode == "before_commit":  # the encode of the ended trajectory never finishes
        ingest.EpisodeIngest._encode = lambda *a: time.sleep(60)
    if mode == "before_unlink":  # committed, but the staging file is left behind
        staging.StagingArea.discard = lambda self, traj: None
    storage = KnonikStorage({path!r}, writable=True, cache="ram")
    storage.set(None, _stream(6, ends=(3,)))
    storage.set(None, _stream(4, start=6))
    if mode == "before_unlink":
        storage.flush()
    os._exit(0)  # killed between two extend calls: no flush, no close
    """
)


@pytest.mark.parametrize("mode", ["before_commit", "before_unlink"])
def test_restart_after_kill_loses_and_duplicates_nothing(tmp_path, mode):
    path = str(tmp_path / "ds")
    script = _CRASH.format(tests=os.path.dirname(__file__), path=path)
    subprocess.run([sys.executable, "-c", script, mode], check=True, timeout=120)
    committed = Dataset(path).episode_lengths.tolist() if mode == "before_unlink" else None
    assert committed in (None, [4])
    storage = KnonikStorage(path, writable=True, cache="ram", resume_staged="continue")
    storage.flush()
    assert storage.episode_lengths.tolist() == [4] and storage.staged_steps == 6
    storage.set(None, _stream(2, start=10, ends=(11,)))
    storage.flush()
    assert storage.episode_lengths.tolist() == [4, 8]
    assert storage[torch.arange(12)]["observation"][:, 0].tolist() == list(range(12))
    storage.close()


def test_resume_staged_commit_and_drop(tmp_path):
    for policy, lengths in (("commit", [4, 2]), ("drop", [4])):
        path = tmp_path / policy
        first = KnonikStorage(path, writable=True, cache="ram")
        first.set(None, _stream(6, ends=(3,)))
        first.close()
        again = KnonikStorage(path, writable=True, cache="ram", resume_staged=policy)
        again.flush()
        assert again.episode_lengths.tolist() == lengths and again.staged_steps == 0
        again.close()


def test_torn_record_is_cut_and_damage_is_named(tmp_path):
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    storage.set(None, _stream(4))
    storage.close()
    (file,) = (tmp_path / "ds" / STAGING_DIR).glob("traj-*")
    whole = file.stat().st_size
    with open(file, "ab") as f:
        f.write(b"KNKS\x10\x00")  # a crash in the middle of the next record
    area = StagingArea(str(tmp_path / "ds"))
    (traj,) = [*area.recover(), *area.open.values()]
    assert traj.steps == 4 and file.stat().st_size == whole
    data = bytearray(file.read_bytes())
    data[-1] ^= 0xFF
    file.write_bytes(bytes(data))
    with pytest.raises(CorruptEpisodeError, match=re.escape(f"{file}: staging record 0")):
        list(read_records(str(file)))


def _staged_dataset(path):
    """A dataset of one episode plus one open trajectory of 3 staged steps: its file."""
    storage = KnonikStorage(path, writable=True, cache="ram")
    storage.set(None, _stream(5, ends=(1,)))
    storage.close()
    (file,) = (path / STAGING_DIR).glob("traj-*")
    return file


def _rewrite_header(file, edit=None, raw=None) -> None:
    """Re-seal ``file``'s one record with an edited header (valid CRC-32)."""
    import json
    import struct
    import zlib

    data = file.read_bytes()
    (hlen,) = struct.unpack_from("<I", data, 4)
    header = json.loads(data[12 : 12 + hlen])
    if edit is not None:
        edit(header)
    text = json.dumps(header).encode() if raw is None else raw(json.dumps(header).encode())
    file.write_bytes(struct.pack("<4sII", b"KNKS", len(text), zlib.crc32(text)) + text
                     + data[12 + hlen :])  # fmt: skip


def _reported_damaged(path, *parts: str) -> None:
    """`knonik info` reports the damaged staging file and goes on (it failed outright);
    `knonik verify` flags it (it said ok), exit 1, and the dataset's episodes still pass."""
    from knonik_torchrl.format.inspect import dataset_info, format_info, verify_path

    damaged = dataset_info(path)["staged"]["damaged"]
    assert len(damaged) == 1 and all(p in damaged[0] for p in parts), damaged
    assert "staged: DAMAGED " in format_info(dataset_info(path))
    report = verify_path(path)
    assert not report.ok and report.problems == [] and report.passed == report.checked
    assert len(report.staging) == 1 and all(p in report.staging[0] for p in parts)


HOSTILE_HEADERS = {
    "crc32 a string": (lambda h: h["arrays"][0].update(crc32="abc"), None, "crc32 'abc'"),
    "key a list": (lambda h: h["arrays"][0].update(key=["a"]), None, "key ['a']"),
    "no traj": (lambda h: h.pop("traj"), None, "KeyError: 'traj'"),
    "no uuid": (lambda h: h.pop("uuid"), None, "KeyError: 'uuid'"),
    "traj an object": (lambda h: h.update(traj={"a": 1}), None, "trajectory key {'a': 1}"),
    "shape of floats": (lambda h: h["arrays"][0].update(shape=[3, 2.5]), None, "shape entry 2.5"),
    "nested 100,000 deep": (None, lambda b: b[:-1] + b',"x":' + b"[" * 100_000 + b"]" * 100_000
                            + b"}", "bad header"),
}


@pytest.mark.parametrize("edit, raw, named", HOSTILE_HEADERS.values(), ids=HOSTILE_HEADERS)
def test_a_damaged_staging_header_is_named_by_every_reader(tmp_path, edit, raw, named):
    """Each field of a (re-sealed) header is checked: a writable storage, `knonik info`
    and read_records name the file and record instead of a raw KeyError/TypeError."""
    file = _staged_dataset(tmp_path / "ds")
    _rewrite_header(file, edit, raw)
    before = file.read_bytes()
    expected = f"{file}: staging record 0: bad header ("
    for read in (lambda: KnonikStorage(tmp_path / "ds", writable=True, cache="ram"),
                 lambda: list(read_records(str(file)))):
        with pytest.raises(CorruptEpisodeError, match=re.escape(expected)) as info:
            read()
        assert named in str(info.value)
    _reported_damaged(tmp_path / "ds", expected, named)  # info and verify go on
    assert file.read_bytes() == before and len(Dataset(tmp_path / "ds")) == 1


@pytest.mark.parametrize("kind", ["symlink", "dangling symlink", "directory", "fifo"])
def test_a_staging_entry_that_is_no_regular_file_is_refused_untouched(tmp_path, kind):
    """A link named like a staging file was truncated through (a file outside the
    dataset emptied); a FIFO hung the writer and `knonik info`."""
    _staged_dataset(tmp_path / "ds")
    victim = tmp_path / "outside.txt"
    victim.write_text("precious\n")
    entry = tmp_path / "ds" / STAGING_DIR / "traj-dead-beef.knks"
    if kind == "symlink":
        entry.symlink_to(victim)
    elif kind == "dangling symlink":
        entry.symlink_to(tmp_path / "missing")
    elif kind == "directory":
        entry.mkdir()
    else:
        os.mkfifo(entry)
    message = f"{entry}: the staging file is "
    with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
        KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    _reported_damaged(tmp_path / "ds", message)
    assert victim.read_text() == "precious\n" and os.path.lexists(entry)
    assert not (tmp_path / "missing").exists()


def test_a_staging_directory_that_is_a_symlink_is_refused(tmp_path):
    """Trajectory and lock files were written through it, outside the dataset."""
    path = tmp_path / "ds"
    _staged_dataset(path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    for name in os.listdir(path / STAGING_DIR):
        os.remove(path / STAGING_DIR / name)
    os.rmdir(path / STAGING_DIR)
    (path / STAGING_DIR).symlink_to(elsewhere)
    message = f"{path / STAGING_DIR}: the staging directory is a symbolic link"
    _reported_damaged(path, message)
    with pytest.raises(CorruptEpisodeError, match=re.escape(message)):
        KnonikStorage(path, writable=True, cache="ram")
    assert os.listdir(elsewhere) == []


@pytest.mark.parametrize("resume, lengths, truncated", [
    ("continue", [5, 5], [True, False]),  # the newest file's trajectory goes on
    ("commit", [5, 3, 2], [True, True, False]),
    ("drop", [2], [False]),
])
def test_gone_writers_sharing_an_open_trajectory_key_lose_nothing(tmp_path, resume, lengths,
                                                                  truncated):
    """Keys are unique per writer only: two writers side by side each left trajectory
    ('stream', 0) open. Recovery raised for ever; now the newest file continues and the
    older one is committed as truncated (all open ones with "commit", none with "drop")."""
    path = tmp_path / "ds"
    first = KnonikStorage(path, writable=True, cache="ram")
    first.set(None, _stream(5))
    second = KnonikStorage(path, writable=True, cache="ram")  # beside the first
    second.set(None, _stream(3, start=100))
    first.close()
    second.close()  # both keep their open trajectory staged (on_close="keep")
    third = KnonikStorage(path, writable=True, cache="ram", resume_staged=resume)
    third.set(None, _stream(2, start=103, ends=(104,)))
    third.flush()
    assert third.episode_lengths.tolist() == lengths and third.staged_steps == 0
    steps = third[torch.arange(sum(lengths))]["observation"][:, 0].tolist()
    assert steps == [*([] if resume == "drop" else range(5)),
                     *([] if resume == "drop" else range(100, 103)), 103, 104]
    ds = Dataset(path)
    assert [ds.episode(i).metadata.get("truncated_by_writer", False)
            for i in range(len(ds))] == truncated  # fmt: skip
    third.close()


def test_lock_files_of_gone_writers_are_removed_and_a_live_writers_kept(tmp_path):
    """A writer killed after its trajectories were committed left writer-<id>.lock for
    ever (one more per crash)."""
    path = tmp_path / "ds"
    child = textwrap.dedent(f"""
        import os, torch
        from tensordict import TensorDict
        from knonik_torchrl.storages import KnonikStorage
        s = KnonikStorage({str(path)!r}, writable=True, cache="ram")
        done = torch.tensor([[False], [True]])
        s.set(None, TensorDict({{"observation": torch.zeros(2, 2), "action": torch.zeros(2, 1),
                                "next": {{"done": done, "reward": torch.zeros(2, 1).double()}}}},
                               [2]))
        s.flush()
        os._exit(0)  # killed: nothing staged, its lock file left
    """)
    subprocess.run([sys.executable, "-c", child], check=True, timeout=120)
    (gone,) = os.listdir(path / STAGING_DIR)
    live = KnonikStorage(path, writable=True, cache="ram")
    live.set(None, _stream(2, ends=(1,)))
    live.flush()  # committed: it holds its lock with no staging file
    (held,) = set(os.listdir(path / STAGING_DIR)) - {gone}
    again = KnonikStorage(path, writable=True, cache="ram")
    assert os.listdir(path / STAGING_DIR) == [held]
    live.close()
    again.close()
    assert len(Dataset(path)) == 2


def test_staging_records_round_trip_dtypes(tmp_path):
    area = StagingArea(str(tmp_path))
    arrays = {
        "a": np.arange(6, dtype=np.int16).reshape(3, 2),
        "b": np.array([True, False, True]),
        "c": np.zeros((3, 4, 4, 3), np.uint8),
    }
    (ended,) = area.stage([(("stream", 0), arrays, True)])
    records = list(read_records(ended.file))
    assert len(records) == 1 and records[0][0]["end"] is True
    for key, value in arrays.items():
        assert records[0][1][key].dtype == value.dtype
        assert np.array_equal(records[0][1][key], value)


def test_info_reports_staged_steps(tmp_path):
    from knonik_torchrl.format.inspect import dataset_info, format_info

    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    storage.set(None, _stream(7, ends=(2,)))
    storage.close()
    info = dataset_info(tmp_path / "ds")
    assert info["episodes"] == 1 and info["staged"]["trajectories"] == 1
    assert info["staged"]["steps"] == 4
    assert "staged: 1 unfinished trajectory file(s), 4 step(s)" in format_info(info)


def test_padded_split_trajs_output_keeps_only_masked_steps(tmp_path):
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    a, b = _stream(4, ends=(3,)), _stream(4, start=100, ends=(101,))
    batch = torch.stack([a, b])  # [2 trajectories, 4 steps], the second padded after 2
    batch["collector", "traj_ids"] = torch.tensor([[3, 3, 3, 3], [4, 4, -1, -1]])
    batch["collector", "mask"] = torch.tensor([[True] * 4, [True, True, False, False]])
    storage.set(None, batch)
    storage.flush()
    assert storage.episode_lengths.tolist() == [2, 4]  # in the order they ended
    assert storage[torch.arange(2)]["observation"][:, 0].tolist() == [100, 101]


def test_a_batch_of_padding_only_stores_nothing(tmp_path):
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram", encode_workers=0)
    batch = _stream(3, ends=(2,))
    batch["collector", "mask"] = torch.zeros(3, dtype=torch.bool)
    storage.set(None, batch)
    assert len(storage) == 0 and storage.staged_steps == 0


# -- the caller's buffers, several writers, failed commits, copies in other processes ---
@pytest.mark.parametrize("workers", [0, 1], ids=["inline", "background"])
def test_staged_steps_do_not_share_the_callers_buffers(tmp_path, workers):
    """A collector with ``return_same_td=True`` refills one TensorDict in place."""
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram", encode_workers=workers)
    batch = _stream(5)
    storage.set(None, batch)
    batch.update(_stream(5, start=5, ends=(9,)), inplace=True)  # the same tensors, refilled
    storage.set(None, batch)
    storage.flush()
    got = storage[torch.arange(10)]["observation"][:, 0]
    assert got.tolist() == list(range(10))
    storage.close()


def test_by_default_a_restarted_writer_commits_what_was_left_open(tmp_path):
    """A restarted TorchRL collector numbers its trajectories from 0 again over fresh
    resets: continuing by default glued an old open trajectory onto a new one (a reset
    inside an episode). The default commits it as truncated; "continue" is opt-in."""
    path = tmp_path / "ds"
    first = KnonikStorage(path, writable=True, cache="ram")
    first.set(None, _stream(5, ends=(1,)))  # trajectory ('stream', 0): 3 steps left open
    first.close()
    again = KnonikStorage(path, writable=True, cache="ram")
    again.set(None, _stream(3, start=100, ends=(102,)))  # a new run's ('stream', 0)
    again.flush()
    assert again.episode_lengths.tolist() == [2, 3, 3] and again.staged_steps == 0
    ds = Dataset(path)
    assert ds.read_episode(1)["observation"][:, 0].tolist() == [2, 3, 4]
    assert ds.episode(1).metadata["truncated_by_writer"] is True
    assert ds.read_episode(2)["observation"][:, 0].tolist() == [100, 101, 102]
    again.close()


def test_a_second_writer_leaves_a_running_writers_staged_steps_alone(tmp_path):
    path = tmp_path / "ds"
    first = KnonikStorage(path, writable=True, cache="ram")
    first.set(None, _stream(4))  # an open trajectory, staged by a running writer
    second = KnonikStorage(path, writable=True, cache="ram")
    assert second.staged_steps == 0  # not adopted: its writer holds its lock
    second.set(None, _stream(3, start=100, ends=(102,)))
    second.flush()
    first.set(None, _stream(2, start=4, ends=(5,)))
    first.flush()
    episodes = sorted(Dataset(path).read_episode(i)["observation"][:, 0].tolist()
                      for i in range(2))  # fmt: skip
    assert episodes == [[0, 1, 2, 3, 4, 5], [100, 101, 102]]
    first.set(None, _stream(3, start=10))
    first.close()  # keeps its open trajectory staged, releases its lock
    third, fourth = (KnonikStorage(path, writable=True, cache="ram", resume_staged="continue")
                     for _ in range(2))
    assert (third.staged_steps, fourth.staged_steps) == (3, 0)  # adopted once, by the first
    third.set(None, _stream(1, start=13, ends=(13,)))
    third.flush()
    assert Dataset(path).read_episode(2)["observation"][:, 0].tolist() == [10, 11, 12, 13]
    for storage in (second, third, fourth):
        storage.close()
    assert os.listdir(path / STAGING_DIR) == []


def test_a_failed_commit_does_not_stop_the_ones_after_it(tmp_path, monkeypatch):
    from knonik_torchrl.storages import ingest

    real, calls = ingest.encode_episode, []

    def flaky(arrays, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("transient failure (simulated)")
        return real(arrays, **kw)

    monkeypatch.setattr(ingest, "encode_episode", flaky)
    path = tmp_path / "ds"
    storage = KnonikStorage(path, writable=True, cache="ram", encode_workers=0)
    raised = []
    for k in range(6):
        try:
            storage.set(None, _stream(3, start=10 * k, ends=(10 * k + 2,)))
        except OSError as exc:
            raised.append((k, exc))
    storage.flush()
    assert [k for k, _ in raised] == [1]  # raised once, by the call whose batch failed
    notes = "\n".join(raised[0][1].__notes__)
    assert "raised by the background encode or commit of trajectory" in notes
    assert "the steps of this extend() call are staged; do not extend them again" in notes
    assert len(storage.episode_lengths) == 5  # the ones after it were committed
    storage.close()
    monkeypatch.setattr(ingest, "encode_episode", real)
    again = KnonikStorage(path, writable=True, cache="ram")  # commits the one left staged
    again.flush()
    firsts = sorted(int(Dataset(path).read_episode(i)["observation"][0, 0]) for i in range(6))
    assert firsts == [0, 10, 20, 30, 40, 50]
    again.close()


def test_a_copy_of_a_writer_in_another_process_says_why_it_cannot_write(tmp_path):
    import pickle

    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    copy = pickle.loads(pickle.dumps(storage))  # before anything is committed: it opens
    assert len(copy) == 0
    with pytest.raises(ReadOnlyDatasetError, match=re.escape(
            "of a writable storage (pickled: a DataLoader or collector worker")):
        copy.set(None, _stream(2, ends=(1,)))
    storage.close()
    with pytest.raises(ReadOnlyDatasetError, match=re.escape("was closed, so it cannot store")):
        storage.set(None, _stream(2, ends=(1,)))


def test_an_empty_batch_stores_nothing(tmp_path):
    """A batch of size [0] or [2, 0] failed with a raw reshape error (TensorDict.numel()
    of batch size [0] is 1, so the guard never fired)."""
    storage = KnonikStorage(tmp_path / "ds", writable=True, cache="ram")
    storage.set(None, _stream(4, ends=(3,)))
    for shape in ([0], [2, 0]):
        empty = _stream(4)[:0] if shape == [0] else torch.stack([_stream(4)[:0]] * 2)
        assert list(empty.batch_size) == shape
        storage.set(None, empty)
    storage.flush()
    assert storage.episode_lengths.tolist() == [4] and storage.staged_steps == 0
    storage.close()
