"""loaders: the registry, make_loader, and every kind's common batch format and position."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from knonik_torchrl.format import DatasetWriter
from knonik_torchrl.loaders import (
    LOADER_KINDS,
    LOADERS,
    TRAINING_LOADER_KINDS,
    Loader,
    LoaderBase,
    make_loader,
    to_common,
)

HAS_ROBOMIMIC = importlib.util.find_spec("robomimic") is not None


@pytest.fixture(scope="module")
def sources(tmp_path_factory, episode_factory):
    h5py = pytest.importorskip("h5py")
    root = tmp_path_factory.mktemp("loaders")
    episodes = [episode_factory(9 + 4 * i, size=16, seed=i) for i in range(3)]
    with h5py.File(root / "task0.hdf5", "w") as f:  # LIBERO layout
        for i, arrays in enumerate(episodes):
            group = f.create_group(f"data/demo_{i}")
            group.attrs["num_samples"] = len(arrays["actions"])
            for key, value in arrays.items():
                group.create_dataset(key, data=value)
    with DatasetWriter(root / "knk") as w:
        for arrays in episodes:
            w.add_episode(arrays)
    return {"hdf5": str(root), "knonik": str(root / "knk"), "cache": str(root / "cache")}


def source_of(kind, sources):
    """The source loader ``kind`` reads (skips a missing robomimic)."""
    if kind == "robomimic-hdf5" and not HAS_ROBOMIMIC:
        pytest.skip("robomimic is not installed (pip install --no-deps robomimic==0.3.0 termcolor)")
    return sources["knonik"] if kind in ("knonik", "compressed") else sources["hdf5"]


@pytest.mark.parametrize("kind", LOADER_KINDS, ids=LOADER_KINDS)
def test_every_loader_yields_the_common_format(kind, sources):
    source = source_of(kind, sources)
    loader = make_loader(
        kind, source, batch_size=4, seq_len=5, num_workers=0, cache_dir=sources["cache"]
    )
    try:
        batch = next(iter(loader))
    finally:
        loader.close()
    assert batch.batch_size == torch.Size([4, 5])
    assert sorted(map(str, batch.keys(True, True))) == [
        "('obs', 'agentview_rgb')",
        "('obs', 'eye_in_hand_rgb')",
        "('obs', 'gripper_states')",
        "('obs', 'joint_states')",
        "actions",
        "mask",
    ]
    assert batch["obs", "agentview_rgb"].shape == (4, 5, 16, 16, 3)
    assert batch["obs", "agentview_rgb"].dtype == torch.uint8
    assert batch["obs", "joint_states"].dtype == torch.float32 and batch["actions"].shape == (
        4,
        5,
        7,
    )
    assert batch["mask"].dtype == torch.bool


def test_unknown_kind():
    with pytest.raises(ValueError, match=re.escape("make_loader: unknown kind 'lmdb'")):
        make_loader("lmdb", ".")


@pytest.mark.parametrize("kind", LOADER_KINDS, ids=LOADER_KINDS)
@pytest.mark.parametrize("option, value, unit", [
    ("batch_size", 0, "windows per batch"), ("batch_size", -3, "windows per batch"),
    ("batch_size", True, "windows per batch"), ("seq_len", 0, "steps per window"),
    ("seq_len", 2.0, "steps per window"),
], ids=["batch-0", "batch-neg", "batch-bool", "seq-0", "seq-float"])
def test_sizes_are_checked_before_anything_is_opened(kind, option, value, unit, tmp_path):
    message = f"make_loader: {option} must be an int >= 1 ({unit}), got {value!r}."
    with pytest.raises(ValueError, match=re.escape(message)):  # no source is read
        make_loader(kind, tmp_path / "absent", **{option: value})
    cls = LOADERS[kind]  # built directly, the loader checks them too
    with pytest.raises(ValueError, match=re.escape(f"{cls.__name__}: {option} must be an int")):
        cls(str(tmp_path / "absent"), **{option: value})


@pytest.mark.parametrize("kind", LOADER_KINDS, ids=LOADER_KINDS)
def test_loader_state_resumes_the_exact_sequence(kind, sources, tmp_path):
    source = source_of(kind, sources)

    def open_loader():
        return make_loader(
            kind, source, batch_size=4, seq_len=5, num_workers=0, seed=3,
            cache_dir=str(tmp_path / "cache"),
        )

    # 39 windows make 9 batches of 4 per robomimic pass: 17 batches cross a pass boundary.
    first = open_loader()
    try:
        it = iter(first)
        for _ in range(7):
            next(it)
        state = first.state_dict()
        expected = [next(it)["actions"].clone() for _ in range(10)]
    finally:
        first.close()
    resumed = open_loader()
    try:
        resumed.load_state_dict(state)
        it = iter(resumed)
        got = [next(it)["actions"] for _ in range(10)]
    finally:
        resumed.close()
    for a, b in zip(expected, got, strict=True):
        assert torch.equal(a, b)
    fresh = open_loader()
    try:
        assert not torch.equal(next(iter(fresh))["actions"], expected[0])  # the test can fail
        with pytest.raises(ValueError, match="saved by a 'other' loader"):
            fresh.load_state_dict({"kind": "other"})
    finally:
        fresh.close()


@pytest.mark.parametrize("kind", LOADER_KINDS, ids=LOADER_KINDS)
def test_make_loader_builds_the_registered_class(kind, sources):
    loader = make_loader(
        kind, source_of(kind, sources), batch_size=2, seq_len=3, num_workers=0,
        cache_dir=sources["cache"],
    )
    try:
        assert type(loader) is LOADERS[kind] and loader.kind == kind
        assert isinstance(loader, Loader) and isinstance(loader, LoaderBase)
        assert loader.state_dict()["kind"] == kind
    finally:
        loader.close()
        loader.close()  # a second close does nothing


def test_one_registry_for_benchmarks_and_training():
    from knonik_torchrl.trainers.data import LOADER_KINDS as TRAINER_KINDS

    assert LOADER_KINDS == ("knonik", "robomimic-hdf5", "memmap", "compressed")
    assert TRAINER_KINDS == TRAINING_LOADER_KINDS == ("knonik", "robomimic-hdf5", "memmap")
    assert [k for k in LOADER_KINDS if LOADERS[k].for_training] == list(TRAINER_KINDS)


def test_to_common_dispatches_to_the_kind(sources):
    raw = TensorDict(
        {"obs": {"joint_states": torch.zeros(6, 7)}, "actions": torch.ones(6, 7)}, [6]
    )
    out = to_common(raw, "memmap", batch_size=2, seq_len=3, obs_keys=["joint_states"])
    assert out.batch_size == torch.Size([2, 3]) and bool(out["mask"].all())
    with pytest.raises(ValueError, match=re.escape("to_common: unknown kind 'lmdb'; use one of")):
        to_common(raw, "lmdb", batch_size=2, seq_len=3)
    wrong = "a 'knonik' batch should be a TensorDict, got dict"
    with pytest.raises(TypeError, match=re.escape(wrong)):
        to_common({}, "knonik", batch_size=2, seq_len=3)


def test_knonik_loader_takes_one_path(sources):
    fix = "takes one Knonik dataset directory, got a list; pass a single path"
    with pytest.raises(TypeError, match=re.escape(fix)):
        make_loader("knonik", [sources["knonik"]])


def test_memmap_close_removes_its_scratch_files(sources):
    loader = make_loader("memmap", sources["hdf5"], batch_size=2, seq_len=3)
    scratch = loader.info["scratch_dir"]
    assert os.path.isdir(scratch) and os.listdir(scratch)
    loader.close()
    assert not os.path.exists(scratch)


def test_importing_the_registry_stays_cheap():
    """The CLI and the trainer import the registry: it must not pull torchrl or the layers below."""
    code = (
        "import sys, knonik_torchrl.loaders\n"
        "print(sorted(m for m in ('torchrl', 'knonik_torchrl.storages', 'knonik_torchrl.samplers')"
        " if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_knonik_to_common_keeps_the_batch_leaves_in_the_common_order():
    """One ``select`` gives what selecting the keys and setting the mask gave."""
    shape = [2, 3]
    raw = TensorDict({
        "obs": {"agentview_rgb": torch.zeros(*shape, 4, 4, 3, dtype=torch.uint8),
                "joint_states": torch.ones(*shape, 7), "ee_pos": torch.ones(*shape, 3)},
        "actions": torch.ones(*shape, 7), "episode": torch.zeros(*shape, dtype=torch.int64),
        "mask": torch.ones(*shape, dtype=torch.bool), "index": torch.zeros(*shape)}, shape)
    obs_keys = ["joint_states", "agentview_rgb"]
    out = to_common(raw, "knonik", batch_size=2, seq_len=3, obs_keys=obs_keys)
    want = raw.select(*[("obs", k) for k in obs_keys], "actions")
    want.set("mask", raw["mask"])
    assert list(out.keys(True, True)) == list(want.keys(True, True)) == [
        ("obs", "joint_states"), ("obs", "agentview_rgb"), "actions", "mask"]
    assert all(out[k] is raw[k] for k in out.keys(True, True))  # no copies
    assert out.batch_size == out["obs"].batch_size == torch.Size(shape)


@pytest.mark.parametrize("prefetch", [None, 1], ids=["deferred-copies", "prefetch"])
def test_knonik_loader_batches_are_the_replay_buffers(sources, tmp_path, prefetch):
    """The loader's own sampling (the buffer's work done before the storage's copies,
    which it then runs) hands out exactly the batches of the plain replay-buffer call."""
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.loaders import KnonikLoader
    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

    loader = make_loader("knonik", sources["knonik"], batch_size=4, seq_len=5, seed=2,
                         cache="ram", prefetch=prefetch)
    storage = KnonikStorage(sources["knonik"], cache="ram")
    rb = TensorDictReplayBuffer(storage=storage, sampler=KnonikWindowSampler(5, seed=2),
                                batch_size=4)
    try:
        it = iter(loader)
        for _ in range(12):
            got = next(it)
            want = KnonikLoader.to_common(rb.sample(), batch_size=4, seq_len=5,
                                          obs_keys=loader.obs_keys)
            assert list(got.keys(True, True)) == list(want.keys(True, True))
            for key in want.keys(True, True):
                assert got[key].dtype == want[key].dtype and torch.equal(got[key], want[key])
        assert storage.__dict__.get("_deferred_obj") is None  # the plain call copies in get
    finally:
        loader.close()
        storage.close()


def test_knonik_loader_without_replacement_draws_each_window_once_per_pass(sources):
    """``without_replacement=True``: robomimic's order (every window once per pass, seeded);
    the default draws uniformly with replacement, so some window repeats within a pass."""
    counts = {}
    for flag in (True, False):
        loader = make_loader("knonik", sources["knonik"], batch_size=4, seq_len=5, seed=3,
                             cache="ram", without_replacement=flag)
        try:
            n = loader.sampler.sampleable_count(loader.storage)
            ids = np.concatenate([loader.sampler.sample_windows(loader.storage, 3)
                                  for _ in range(n)])  # 3 passes
            counts[flag] = np.bincount(ids, minlength=n)
            batch = next(iter(loader))  # the loader itself samples in that order
            assert batch["actions"].shape[:2] == (4, 5)
            assert loader.epoch_batches == (n // 4 if flag else None)  # full batches only
        finally:
            loader.close()
    assert n == 9 + 13 + 17  # one window per step (padded at episode ends)
    big = make_loader("knonik", sources["knonik"], batch_size=64, seq_len=5, cache="ram",
                      without_replacement=True)
    try:  # fewer windows than a batch: one (short) batch an epoch, as make_dataloader's
        assert big.epoch_batches == 1
    finally:
        big.close()
    assert len(counts[True]) == n and set(counts[True].tolist()) == {3}
    assert counts[False].max() > 3


def test_robomimic_loader_finds_cameras_by_their_data_not_libero_names(tmp_path):
    """A camera not named like LIBERO's is robomimic's ``rgb`` modality and stays uint8."""
    if not HAS_ROBOMIMIC:
        pytest.skip("robomimic is not installed")
    import h5py

    from knonik_torchrl.loaders.robomimic import RobomimicLoader, camera_obs_keys

    rng = np.random.default_rng(0)
    with h5py.File(tmp_path / "task.hdf5", "w") as f:
        for i, t in enumerate((12, 9)):
            group = f.create_group(f"data/demo_{i}")
            group.attrs["num_samples"] = t
            group["obs/frontview_image"] = rng.integers(0, 256, (t, 16, 16, 3), dtype=np.uint8)
            group["obs/ee_pos"] = rng.normal(size=(t, 3))
            group["obs/gripper_raw"] = rng.integers(0, 2, (t, 2), dtype=np.uint8)
            group["actions"] = rng.normal(size=(t, 7))
        keys = ["frontview_image", "ee_pos", "gripper_raw"]
        assert camera_obs_keys(f["data"], keys) == {"frontview_image"}
    loader = RobomimicLoader(tmp_path, batch_size=3, seq_len=4, obs_keys=keys, num_workers=0)
    try:
        batch = next(iter(loader))
    finally:
        loader.close()
    frames = batch["obs", "frontview_image"]
    assert frames.dtype == torch.uint8 and tuple(frames.shape) == (3, 4, 16, 16, 3)
    assert batch["obs", "ee_pos"].dtype == torch.float32
    assert batch["obs", "gripper_raw"].dtype == torch.float32  # uint8 low-dim: proprio


@pytest.mark.parametrize("kind", ["memmap", "compressed"])
def test_slice_loaders_keep_dataset_ids_and_refuse_an_all_quarantined_dataset(
    kind, tmp_path, episode_factory
):
    from knonik_torchrl.errors import EpisodeNotFoundError
    from knonik_torchrl.format import Dataset

    path = tmp_path / "knk"
    with DatasetWriter(path) as w:
        for i in range(3):
            w.add_episode(episode_factory(8, size=16, seed=i))
    Dataset(path).set_quarantine([1])
    loader = make_loader(kind, path, batch_size=2, seq_len=4, num_workers=0)
    try:  # the episode ids are the dataset's (as KnonikStorage's), not 0..n-1
        stored = loader.storage
        assert sorted({int(stored[i]["episode"]) for i in range(len(stored))}) == [0, 2]
    finally:
        loader.close()
    Dataset(path).set_quarantine([0, 1, 2])
    with pytest.raises(EpisodeNotFoundError, match=re.escape(
            "holds no episode to load (every episode is quarantined, or the source is empty)")):
        make_loader(kind, path, batch_size=2, seq_len=4, num_workers=0)
