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


@pytest.mark.parametrize("batch_size", [8, 200], ids=["remainder", "larger-than-epoch"])
def test_dataloader_passes_never_repeat_a_window(dataset_path, batch_size):  # noqa: F811
    """81 windows: batches of 8 give 10 full batches per pass (the last window of each
    epoch skipped), a batch larger than the epoch one short batch of every window."""
    loader = make_dataloader(dataset_path, batch_size=batch_size, seq_len=5, seed=2,
                             cache="ram", keys=["actions"])  # fmt: skip
    every = {(e, s) for e, n in enumerate(LENGTHS) for s in range(n)}
    for _ in range(3):
        batches = list(loader)
        starts = [(int(e), int(s)) for b in batches
                  for e, s in zip(b["episode"][:, 0], b["step"][:, 0], strict=True)]  # fmt: skip
        assert len(starts) == len(set(starts)) and set(starts) <= every
        if batch_size > len(every):
            assert len(batches) == 1 and set(starts) == every
        else:
            assert [b.shape[0] for b in batches] == [batch_size] * (len(every) // batch_size)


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
        workers = list(loader._iterator._workers)  # persistent: the one iterator's
        with loader:  # close(): receives the batches in flight, then stops the workers
            pass
        assert loader._iterator is None and not any(w.is_alive() for w in workers)
        assert torch.equal(_windows(next(iter(resumed))), reference[skipped + 2])  # still open
    finally:
        stop_dataloader_workers(it)  # (a no-op once stopped)
        storage.close()


def test_close_closes_the_storage_make_dataloader_opened(dataset_path):  # noqa: F811
    with make_dataloader(dataset_path, batch_size=4, seq_len=3, cache="ram") as loader:
        storage = loader.dataset.storage
        next(iter(loader))
    assert storage._cache_obj is None  # closed: decode threads stopped, episodes dropped
    loader.close()  # again: nothing more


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


# -- ranks of a job: the same number of batches everywhere (a DDP loop must not hang) -------
UNEVEN = {"review": [5, 30, 7, 12, 3, 9, 20], "one-long": [60, 4, 4, 5, 3],
          "fixture": list(LENGTHS), "ragged": [2, 40, 1, 33, 8, 8, 17, 3]}


@pytest.mark.parametrize("world_size", [2, 3])
@pytest.mark.parametrize("name", list(UNEVEN))
@pytest.mark.parametrize("without_replacement", [True, False], ids=["epochs", "uniform"])
def test_every_rank_gets_the_same_number_of_batches(name, world_size, without_replacement):
    from knonik_torchrl.loaders.dataloader import WindowBatchSampler
    from knonik_torchrl.samplers import KnonikWindowSampler

    lengths = np.array(UNEVEN[name])
    per_rank, shares, passes = [], [], []
    for rank in range(world_size):
        sampler = KnonikWindowSampler(4, seed=7, rank=rank, world_size=world_size,
                                      without_replacement=without_replacement)  # fmt: skip
        batches = WindowBatchSampler(sampler, lengths, batch_size=4)
        shares.append(sampler.sampleable_count(batches.view))
        per_rank.append(len(batches))
        passes.append([len(list(batches)) for _ in range(2)])
    assert len(set(shares)) > 1  # the split by episode is uneven ...
    assert len(set(per_rank)) == 1  # ... the batches per pass are not
    assert passes == [[per_rank[0]] * 2] * world_size
    assert per_rank[0] == max(1, min(shares) // 4)  # a pass stays within every rank's epoch


def test_dataloader_ranks_agree_and_too_many_ranks_fail_on_every_rank(dataset_path):  # noqa: F811
    storage = KnonikStorage(dataset_path, cache="ram", keys=["actions"])
    kw = dict(batch_size=4, seq_len=3, seed=0, warmup=False)
    lengths = [len(make_dataloader(storage, rank=r, world_size=3, **kw)) for r in range(3)]
    yielded = [sum(1 for _ in make_dataloader(storage, rank=r, world_size=3, **kw))
               for r in range(3)]  # fmt: skip
    assert lengths == yielded == [lengths[0]] * 3
    # 7 ranks for 6 episodes: every rank refuses (rank 6 for itself), none waits for it
    with pytest.raises(ValueError, match=re.escape(
            "make_dataloader: ranks [6] of world_size=7 get no window of seq_len=3 from the "
            "6 episode(s) (6 of them hold a window; the split is by episode), so the ranks "
            "could not run the same number of batches: use world_size <= 6 or add episodes")):
        make_dataloader(storage, rank=0, world_size=7, **kw)
    with pytest.raises(ValueError, match=re.escape("do not reach this rank")):
        make_dataloader(storage, rank=6, world_size=7, **kw)
    # without padding, short episodes hold no window: fewer ranks is not the fix
    with pytest.raises(ValueError, match=re.escape(
            "(3 of them hold a window; the split is by episode), so the ranks could not run "
            "the same number of batches: use world_size <= 3 or add episodes")):
        make_dataloader(storage, rank=0, world_size=4, pad=False, **dict(kw, seq_len=14))
    messages = []
    for rank in range(3):  # 3 ranks for 3 episodes with windows, one rank gets none
        with pytest.raises(ValueError) as got:
            make_dataloader(storage, rank=rank, world_size=3, pad=False, **dict(kw, seq_len=14))
        messages.append(str(got.value))
    assert any("use pad=True or a shorter seq_len, so that more episodes hold a window" in m
               for m in messages)


def test_the_trainers_loader_refuses_an_empty_rank_on_every_rank(dataset_path, monkeypatch):  # noqa: F811
    from knonik_torchrl.loaders import make_loader
    from knonik_torchrl.samplers import window_sampler

    monkeypatch.setattr(window_sampler, "distributed_rank", lambda rank, world: (0, 7))
    with pytest.raises(ValueError, match=re.escape(  # rank 0 holds windows; rank 6 none
            "make_loader('knonik'): ranks [6] of world_size=7 get no window")):
        make_loader("knonik", dataset_path, batch_size=4, seq_len=3, cache="ram")


def test_memory_urls_refuse_worker_processes(episode_factory):
    from knonik_torchrl.format import DatasetWriter

    url = "memory://knonik-tests/dataloader-workers"
    with DatasetWriter(url, preset="lossless") as w:
        w.add_episode(episode_factory(8, size=16, seed=0))
    with pytest.raises(ValueError, match=re.escape(
            f"make_dataloader: {url} is a memory:// dataset, which lives only in this "
            "process's memory, so num_workers=1 worker processes cannot open it; pass "
            "num_workers=0")):
        make_dataloader(url, batch_size=2, seq_len=3, num_workers=1, cache="ram")
    loader = make_dataloader(url, batch_size=2, seq_len=3, num_workers=0, cache="ram")
    assert next(iter(loader)).batch_size == torch.Size([2, 3])


def test_a_memory_storage_unpickled_where_its_dataset_is_not_says_so(episode_factory):
    import pickle

    import fsspec

    from knonik_torchrl.errors import StorageURLError
    from knonik_torchrl.format import DatasetWriter

    url = "memory://knonik-tests/pickled-storage"
    with DatasetWriter(url, preset="lossless") as w:
        w.add_episode(episode_factory(8, size=16, seed=0))
    blob = pickle.dumps(KnonikStorage(url, cache="ram"))
    assert len(pickle.loads(blob)) == 8  # this process sees the dataset
    fsspec.filesystem("memory").rm(url, recursive=True)  # as another process sees it
    with pytest.raises(StorageURLError, match=re.escape(
            f"{url}: a memory:// dataset lives only in the memory of the process that wrote "
            "it, so a KnonikStorage unpickled in another process")):
        pickle.loads(blob)


def test_a_stock_dataloader_batches_a_knonik_dataset_with_its_collate(dataset_path):  # noqa: F811
    """torch's default collate cannot stack TensorDicts: DataLoader(ds, batch_size=4)
    failed with a cryptic dispatch error; KnonikDataset.collate is the collate_fn."""
    from torch.utils.data import DataLoader, Subset

    from knonik_torchrl.samplers import KnonikWindowSampler

    ds = KnonikDataset(dataset_path, seq_len=3, cache="ram", keys=["actions"])
    try:
        for data in (ds, Subset(ds, list(range(0, len(ds), 2)))):
            batch = next(iter(DataLoader(data, batch_size=4, shuffle=True,
                                         collate_fn=KnonikDataset.collate)))  # fmt: skip
            assert tuple(batch.batch_size) == (4, 3) and batch["mask"].dtype == torch.bool
        single = KnonikDataset.collate([ds[0], ds[1]])  # a wrapper without __getitems__
        assert tuple(single.batch_size) == (2, 3)
        assert torch.equal(single["actions"][1], ds[1]["actions"])
    finally:
        ds.storage.close()
    with pytest.raises(ValueError, match=re.escape("seed must be an int >= 0 (or None")):
        KnonikWindowSampler(3, seed=-1)
