"""Decoded mmap cache under faults: tampered entries, colliding names, umask, full disks."""

from __future__ import annotations

import errno
import os
import re
import shutil
import struct
import sys
import threading

import numpy as np
import pytest
import torch
from fixtures_storage import LENGTHS, as_float32, dataset_path, decoded  # noqa: F401
from hypothesis import given, settings
from hypothesis import strategies as st
from torchrl.data import TensorDictReplayBuffer

from knonik_torchrl.format import Dataset
from knonik_torchrl.samplers import KnonikWindowSampler
from knonik_torchrl.storages import EpisodeCache, KnonikStorage
from knonik_torchrl.storages import entries as entries_module
from knonik_torchrl.storages.cache import CacheWarning, entry_file, entry_name

KEY, OTHER = "obs/agentview_rgb", "obs/eye_in_hand_rgb"
STARTS = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])


def open_storage(dataset_path, cache_dir):  # noqa: F811
    return KnonikStorage(dataset_path, cache="mmap", cache_dir=cache_dir, num_workers=1)


def entry(dataset_path, cache_dir, episode, key):  # noqa: F811
    token = Dataset(dataset_path).cache_token(episode)
    # the cameras are uint8: their entries carry no float_dtype suffix
    return os.path.join(cache_dir, entry_name(token), entry_file(key, ""))


def data_offset(path):
    """Where an entry's data starts: 14-byte preamble + JSON header, 64-byte aligned."""
    with open(path, "rb") as f:
        magic, version, length = struct.unpack("<8sHI", f.read(14))
    assert (magic, version) == (b"KNKCACHE", 1)
    return -(-(14 + length) // 64) * 64


def read_episode(storage, episode):
    start = int(STARTS[episode])
    return storage.get(range(start, start + LENGTHS[episode]))


def assert_episode_is(out, expected):
    for key, array in expected.items():
        got = out[tuple(key.split("/"))].numpy()
        assert got.dtype == as_float32(array).dtype and np.array_equal(got, as_float32(array)), key


# -------------------------------------------------------------- 10 tamperings
def flip_bytes(path, ctx):
    with open(path, "r+b") as f:
        for where in (data_offset(path) + 10, os.path.getsize(path) - 1):
            f.seek(where)
            byte = f.read(1)[0]
            f.seek(where)
            f.write(bytes([byte ^ 0xFF]))


def zero_range(path, ctx):
    start = data_offset(path) + 100
    with open(path, "r+b") as f:
        f.seek(start)
        assert any(f.read(512))  # the images are noisy: zeros change them
        f.seek(start)
        f.write(bytes(512))


def truncate(path, ctx):
    os.truncate(path, os.path.getsize(path) - 100)


def empty(path, ctx):
    os.truncate(path, 0)


def append_bytes(path, ctx):
    with open(path, "ab") as f:
        f.write(bytes(4096))


def other_dtype(path, ctx):  # a well-formed entry, CRC and all: only the schema knows
    entries_module.write_entry(
        path, token=ctx["token"], key=KEY, variant="",
        array=ctx["array"].astype(np.int16),
    )


def other_shape(path, ctx):  # the very same bytes, read as (T, 16, 48)
    array = ctx["array"]
    entries_module.write_entry(
        path, token=ctx["token"], key=KEY, variant="",
        array=array.reshape(array.shape[0], 16, 48),
    )


def swap_keys(path, ctx):
    other = path.replace(entry_file(KEY, ""), entry_file(OTHER, ""))
    os.replace(path, path + ".swap")
    os.replace(other, path)
    os.replace(path + ".swap", other)


def stale_header(path, ctx):  # the header of the old content over other bytes of its size
    offset = data_offset(path)
    other = path.replace(entry_file(KEY, ""), entry_file(OTHER, ""))
    with open(other, "rb") as f:
        f.seek(data_offset(other))
        data = f.read()
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(data)


def other_episode(path, ctx):
    shutil.copyfile(ctx["episode2"], path)


# what each tampering is caught by (a regular expression: sizes depend on the header)
CRC = r"its data's CRC-32 is [0-9a-f]{8}, the header records [0-9a-f]{8} \(changed bytes\)"
SIZE = r"the file is {} bytes long, expected (\d+) \(\d+ header bytes \+ 9216 data bytes\)"
TAMPERS = {
    "flip-bytes": (flip_bytes, CRC),
    "zero-range": (zero_range, CRC),
    "truncate": (truncate, SIZE.format(r"(\d+)")),
    "empty": (empty, re.escape("the file is empty (0 bytes)")),
    "append-bytes": (append_bytes, SIZE.format(r"(\d+)")),
    "other-dtype": (other_dtype, re.escape(
        "it holds dtype int16 shape (12, 16, 16, 3), expected dtype uint8 shape (12, 16, 16, 3)"
    )),
    "other-shape": (other_shape, re.escape(
        "it holds dtype uint8 shape (12, 16, 48), expected dtype uint8 shape (12, 16, 16, 3)"
    )),
    "swap-keys": (swap_keys, re.escape(
        "it holds key 'obs/eye_in_hand_rgb' of episode token '{token}' (variant ''), "
        "expected key 'obs/agentview_rgb' of token '{token}' (variant '')"
    )),
    "stale-header": (stale_header, CRC),
    "other-episode": (other_episode, re.escape(
        "it holds key 'obs/agentview_rgb' of episode token '{token2}' (variant ''), "
        "expected key 'obs/agentview_rgb' of token '{token}' (variant '')"
    )),
}


@pytest.mark.parametrize("tamper", list(TAMPERS), ids=list(TAMPERS))
def test_tampered_entries_are_dropped_and_decoded_again(
    tamper, dataset_path, decoded, tmp_path  # noqa: F811
):
    cache_dir = str(tmp_path / "cache")
    first = open_storage(dataset_path, cache_dir)
    read_episode(first, 0), read_episode(first, 2)
    first.close()
    path = entry(dataset_path, cache_dir, 0, KEY)
    ctx = {
        "token": Dataset(dataset_path).cache_token(0),
        "array": decoded[0][KEY],
        "episode2": entry(dataset_path, cache_dir, 2, KEY),
    }
    size = os.path.getsize(path)
    function, reason = TAMPERS[tamper]
    function(path, ctx)
    reason = reason.replace(re.escape("{token}"), re.escape(ctx["token"])).replace(
        re.escape("{token2}"), re.escape(Dataset(dataset_path).cache_token(2))
    )

    storage = open_storage(dataset_path, cache_dir)
    with pytest.warns(CacheWarning) as record:
        out = read_episode(storage, 0)
    expected = (
        re.escape(f"{path}: decoded-cache entry of key {KEY!r} (episode 0, token "
                  f"{ctx['token']!r}) failed verification: ")
        + reason + re.escape("; dropped it, decoding the episode again.")
    )
    messages = [str(w.message) for w in record]
    found = [m for m in messages if re.fullmatch(expected, m)]
    assert found, (expected, messages)
    if tamper in ("truncate", "append-bytes"):  # the message names the sizes found and due
        actual, due = map(int, re.fullmatch(expected, found[0]).groups())
        assert (actual, due) == (size - 100 if tamper == "truncate" else size + 4096, size)
    assert len(messages) == (2 if tamper == "swap-keys" else 1)  # the other key's file too
    assert_episode_is(out, decoded[0])  # served right, never the tampered bytes
    swapped = 2 if tamper == "swap-keys" else 1
    assert (storage.cache.rejected, storage.cache.decodes) == (swapped, 1)
    storage.close()

    again = open_storage(dataset_path, cache_dir)  # re-decoded entries are whole again:
    assert_episode_is(read_episode(again, 0), decoded[0])  # no warning (it would fail here)
    assert (again.cache.rejected, again.cache.decodes) == (0, 0)
    again.close()


def test_an_entry_is_verified_once_per_cache_then_trusted(
    dataset_path, tmp_path, monkeypatch  # noqa: F811
):
    storage = KnonikStorage(dataset_path, cache="mmap", cache_dir=tmp_path / "cache",
                            max_active_episodes=1, num_workers=1)
    hashed = []
    crc32 = entries_module.zlib.crc32

    def counting(data, *args):  # the cache's CRCs (the format checks its headers' too)
        if sys._getframe(1).f_globals["__name__"] == entries_module.__name__:
            hashed.append(len(data))
        return crc32(data, *args)

    monkeypatch.setattr(entries_module.zlib, "crc32", counting)
    for episode in (0, 1, 0, 1):  # a cap of one: each visit maps the files again
        read_episode(storage, episode)
    assert (storage.cache.decodes, storage.cache.loads) == (2, 4)
    # one CRC per entry as it is written, none when this cache maps its files again
    assert len(hashed) == 2 * len(storage.keys)
    storage.close()
    hashed.clear()
    other = KnonikStorage(dataset_path, cache="mmap", cache_dir=tmp_path / "cache", num_workers=1)
    read_episode(other, 0)  # another cache (a new process): every entry checked on first map
    assert other.cache.decodes == 0 and len(hashed) == len(other.keys)
    other.close()


# ------------------------------------------------------------- injective names
def test_keys_that_used_to_share_a_file_round_trip(tmp_path):
    values = {"obs/pos": 1.0, "obs_pos": 2.0, "obs%2Fpos": 3.0, "obs.pos": 4.0}
    lock, calls = threading.Lock(), []

    def decode(episode, keys):
        with lock:
            calls.append(tuple(keys))
        return {k: np.full((4, 3), values[k] + episode, dtype=np.float64) for k in keys}

    def make():
        return EpisodeCache(decode, lambda e: f"tok{e}", list(values), mode="mmap",
                            cache_dir=str(tmp_path))

    first = make()
    first.get(1)
    assert len(os.listdir(tmp_path / "tok1")) == len(values)  # one file per key
    second = make()
    got = second.get(1)
    assert second.decodes == 0 and len(calls) == 1  # mapped from disk, not decoded
    assert {k: float(a[0, 0]) for k, a in got.items()} == {k: v + 1 for k, v in values.items()}
    first.close(), second.close()


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=120), st.text(max_size=120))
def test_entry_names_are_injective_and_short(a, b):
    names = entry_name(a), entry_name(b)
    assert (names[0] == names[1]) == (a == b)
    assert all(len(n) <= 97 and "/" not in n and "." not in n for n in names)


def test_suffixes_must_keep_names_injective(tmp_path):
    with pytest.raises(ValueError, match=re.escape(
        "suffix='f/32' cannot name cache files: use '' or dot-led parts of letters, digits, "
        "'_' and '-' (e.g. '.float32')."
    )):
        EpisodeCache(lambda e, k: {}, str, ["a"], mode="mmap", cache_dir=str(tmp_path),
                     suffix="f/32")


# ----------------------------------------------------------------------- umask
@pytest.mark.parametrize("umask, files, dirs", [(0o022, 0o644, 0o755), (0o002, 0o664, 0o775)],
                         ids=["022", "002"])
def test_cache_files_honour_the_umask(umask, files, dirs, tmp_path, monkeypatch):
    monkeypatch.setattr(entries_module, "_UMASK", None)  # read once per process: read it again
    old = os.umask(umask)
    try:
        cache = EpisodeCache(lambda e, keys: {k: np.zeros((2, 2)) for k in keys},
                             lambda e: f"tok{e}", ["a", "obs/b"], mode="mmap",
                             cache_dir=str(tmp_path / "cache"))
        cache.get(0)
        cache.close()
    finally:
        os.umask(old)
    directory = tmp_path / "cache" / "tok0"
    assert oct(directory.stat().st_mode & 0o7777) == oct(dirs)
    modes = {p.name: oct(p.stat().st_mode & 0o7777) for p in directory.iterdir()}
    assert modes == {"a.knkc": oct(files), "obs%2Fb.knkc": oct(files)}


# ----------------------------------------------------------------- full disks
def fail_writes(monkeypatch, code):
    """Writes of cache entries fail with ``code`` once the header is in."""

    def full(f, chunks):
        f.write(next(iter(chunks)))
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(entries_module, "_write_chunks", full)


def dev_full(monkeypatch, code):
    """Temporary files are ``/dev/full``: the kernel's own ENOSPC on the first write."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full on this system")

    def mkstemp(suffix=None, prefix=None, dir=None):
        return os.open("/dev/full", os.O_WRONLY), os.path.join(dir, f"{prefix}full{suffix}")

    monkeypatch.setattr(entries_module.tempfile, "mkstemp", mkstemp)


FAULTS = {
    "ENOSPC": (fail_writes, errno.ENOSPC),
    "EDQUOT": (fail_writes, errno.EDQUOT),
    "EACCES": (fail_writes, errno.EACCES),
    "dev-full": (dev_full, errno.ENOSPC),
}


@pytest.mark.parametrize("fault", list(FAULTS), ids=list(FAULTS))
def test_a_full_cache_disk_serves_episodes_from_memory(
    fault, dataset_path, decoded, tmp_path, monkeypatch  # noqa: F811
):
    cache_dir = tmp_path / "cache"
    inject, code = FAULTS[fault]
    inject(monkeypatch, code)
    storage = open_storage(dataset_path, cache_dir)
    rb = TensorDictReplayBuffer(
        storage=storage, sampler=KnonikWindowSampler(4, seed=0, warmup=False), batch_size=16
    )
    fix = "free space under" if code != errno.EACCES else "make .* writable"
    with pytest.warns(CacheWarning, match=re.escape(f"{os.strerror(code)}, errno {code}); ")
                      + r"serving its \d+ decoded bytes from process memory this time, sampling "
                      r"goes on\. To cache it, " + fix):
        batches = [rb.sample() for _ in range(4)]
        storage.cache.wait()  # the prefetched episodes too
    for batch in batches:  # every sampled step is the right one
        episodes, steps, mask = batch["episode"], batch["step"], batch["mask"]
        for key in (KEY, "actions"):
            got = batch[tuple(key.split("/"))]
            for b, t in zip(*torch.nonzero(mask, as_tuple=True), strict=True):
                want = as_float32(decoded[int(episodes[b, t])][key][int(steps[b, t])])
                assert np.array_equal(got[b, t].numpy(), want)
    cache = storage.cache
    assert cache.fallbacks >= 1 and cache.fallbacks == cache.decodes
    files = [f for _, _, fs in os.walk(cache_dir) for f in fs]
    assert files == [".knonik-cache.lock"]  # the disk budget's lock file, no partial file
    storage.close()

    monkeypatch.undo()  # space again: entries are written as usual
    storage = open_storage(dataset_path, cache_dir)
    assert_episode_is(read_episode(storage, 1), decoded[1])
    assert os.path.exists(entry(dataset_path, str(cache_dir), 1, KEY))
    assert storage.cache.fallbacks == 0
    storage.close()
