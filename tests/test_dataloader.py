"""KnonikDataset and make_dataloader: windows, batches, resume, spawned workers."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from fixtures_storage import LENGTHS, as_float32, dataset_path, decoded  # noqa: F401

from knonik_torchrl.loaders import KnonikDataset, make_dataloader
from knonik_torchrl.loaders.base import stop_dataloader_workers
from knonik_torchrl.storages import KnonikStorage


def test_dataset_items_are_padded_windows(dataset_path, decoded):  # noqa: F811
    ds = KnonikDataset(dataset_path, seq_len=10, cache="ram")
    assert len(ds) == sum(LENGTHS)
    item = ds[LENGTHS[0] + 3]  # episode 1 (7 steps), anchor 3
    assert item.batch_size == torch.Size([10])
    assert item["mask"].tolist() == [True] * 4 + [False] * 6
    assert item["step"].tolist() == [3, 4, 5, 6] + [6] * 6
    assert np.array_equal(
        item["obs", "agentview_rgb"][5].numpy(), decoded[1]["obs/agentview_rgb"][6]
    )
    batch = ds.__getitems__([0, 5, LENGTHS[0] + 3])
    assert batch.batch_size == torch.Size([3, 10])
    assert torch.equal(batch[2]["actions"], item["actions"])
    with pytest.raises(IndexError, match=re.escape(f"window {len(ds)} is out of range")):
        ds[len(ds)]
    with pytest.raises(
        TypeError, match=re.escape("storage options ['cache'] apply only when a path is given")
    ):
        KnonikDataset(ds.storage, cache="ram")


@pytest.mark.parametrize("cap", [None, 2], ids=["uncapped", "cap2"])
def test_dataloader_batches_and_resume(dataset_path, tmp_path, cap):  # noqa: F811
    kw = dict(
        batch_size=4, seq_len=5, seed=0, cache="mmap", cache_dir=tmp_path, max_active_episodes=cap
    )
    loader = make_dataloader(dataset_path, **kw)
    assert len(loader) == sum(LENGTHS) // 4
    it = iter(loader)
    first = next(it)
    assert first.batch_size == torch.Size([4, 5]) and first["mask"].dtype == torch.bool
    state = loader.batch_sampler.state_dict()
    expected = [next(it)["step"] for _ in range(3)]
    again = make_dataloader(dataset_path, **dict(kw, seed=99))
    again.batch_sampler.load_state_dict(state)
    it2 = iter(again)
    assert all(torch.equal(next(it2)["step"], e) for e in expected)
    if cap is None:  # one shuffled epoch covers every window once
        full = make_dataloader(dataset_path, batch_size=1, seq_len=5, seed=1, cache="ram")
        starts = sorted((int(b["episode"][0, 0]), int(b["step"][0, 0])) for b in full)
        assert starts == [(e, s) for e, n in enumerate(LENGTHS) for s in range(n)]


def _windows(batch):
    """What identifies a batch: the (episode, step) of every step of every window."""
    return torch.stack([batch["episode"], batch["step"]])


def test_spawned_workers_load_batches_and_resume_exactly(dataset_path, tmp_path):  # noqa: F811
    storage = KnonikStorage(
        dataset_path, cache="mmap", cache_dir=tmp_path, keys=["obs/agentview_rgb", "actions"]
    )
    kw = dict(batch_size=4, seq_len=3, seed=0)
    inline = list(make_dataloader(storage, num_batches=24, **kw))
    reference = [_windows(b) for b in inline]
    loader = make_dataloader(storage, num_workers=2, multiprocessing_context="spawn",
                             num_batches=12, **kw)  # fmt: skip
    it = iter(loader)
    try:
        got = [next(it) for _ in range(3)]
        assert [b.batch_size for b in got] == [torch.Size([4, 3])] * 3
        for a, b in zip(got, inline, strict=False):
            assert torch.equal(a["obs", "agentview_rgb"], b["obs", "agentview_rgb"])
            assert torch.equal(a["actions"], b["actions"])
        state = loader.batch_sampler.state_dict()  # the workers made batches 3..6 already
        assert loader.state_dict() == state
        again = make_dataloader(storage, **dict(kw, seed=7))
        again.load_state_dict(state)
        assert torch.equal(_windows(next(iter(again))), reference[3])
        # a pass left early: the batches drawn for it but never received are skipped, and
        # the state follows what the caller receives next
        it = iter(loader)
        first = _windows(next(it))
        skipped = next(i for i, r in enumerate(reference) if torch.equal(r, first))
        assert skipped > 3
        resumed = make_dataloader(storage, **kw)
        resumed.batch_sampler.load_state_dict(loader.batch_sampler.state_dict())
        assert torch.equal(_windows(next(iter(resumed))), reference[skipped + 1])
        assert len(loader.batch_sampler._before) <= 2 * 2  # the batches in flight only
    finally:
        stop_dataloader_workers(it)  # receives the batches in flight, then stops them


@pytest.mark.parametrize("option, value, unit", [
    ("batch_size", 0, "windows per batch"), ("batch_size", -1, "windows per batch"),
    ("batch_size", True, "windows per batch"), ("seq_len", 0, "steps per window"),
    ("num_batches", -2, "batches per pass"), ("num_batches", 1.5, "batches per pass"),
], ids=["batch-0", "batch-neg", "batch-bool", "seq-0", "num-batches-neg", "num-batches-float"])
def test_sizes_are_checked(dataset_path, option, value, unit):  # noqa: F811
    kw = {"batch_size": 4, "seq_len": 3, "cache": "ram", option: value}
    message = f"make_dataloader: {option} must be an int >= 1 ({unit}), got {value!r}."
    with pytest.raises(ValueError, match=re.escape(message)):
        make_dataloader(dataset_path, **kw)
