"""make_loader: the knonik and baseline loaders yield the same batch format."""

from __future__ import annotations

import importlib.util
import re

import pytest
import torch

from knonik_torchrl.format import DatasetWriter
from knonik_torchrl.storages.baselines import LOADER_KINDS, make_loader

HAS_ROBOMIMIC = importlib.util.find_spec("robomimic") is not None


@pytest.fixture(scope="module")
def sources(tmp_path_factory, episode_factory):
    h5py = pytest.importorskip("h5py")
    root = tmp_path_factory.mktemp("baselines")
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
