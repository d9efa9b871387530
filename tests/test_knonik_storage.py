"""KnonikStorage: the TorchRL Storage contract, views, writes, persistence, pickling."""

from __future__ import annotations

import pickle
import re

import numpy as np
import pytest
import torch
from fixtures_storage import LENGTHS, as_float32, dataset_path, decoded  # noqa: F401
from tensordict import TensorDict
from torchrl.data import ReplayBuffer, TensorDictReplayBuffer

from knonik_torchrl.errors import ReadOnlyDatasetError, SchemaMismatchError
from knonik_torchrl.format import Dataset, DatasetWriter
from knonik_torchrl.samplers import KnonikWindowSampler
from knonik_torchrl.storages import KnonikStorage, episodes_where

CACHES = ["ram", "mmap"]
STARTS = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])


@pytest.fixture(params=CACHES, ids=CACHES)
def storage(request, dataset_path, tmp_path):  # noqa: F811
    s = KnonikStorage(dataset_path, cache=request.param, cache_dir=tmp_path / "cache")
    yield s
    s.close()


def expected_step(decoded, step, key):  # noqa: F811
    ep = int(np.searchsorted(STARTS, step, side="right") - 1)
    return as_float32(decoded[ep][key][step - STARTS[ep]])


def test_len_lengths_and_single_step(storage, decoded):  # noqa: F811
    assert len(storage) == sum(LENGTHS)
    assert storage.episode_lengths.tolist() == list(LENGTHS)
    step = storage[13]
    assert step.batch_size == torch.Size([])
    assert step["episode"].item() == 1 and step["step"].item() == 1
    assert np.array_equal(step["obs", "agentview_rgb"].numpy(), decoded[1]["obs/agentview_rgb"][1])
    assert step["actions"].dtype == torch.float32
    assert np.array_equal(
        storage[-1]["actions"].numpy(), expected_step(decoded, len(storage) - 1, "actions")
    )


@pytest.mark.parametrize(
    "index",
    [
        slice(3, 30, 4),
        [0, 11, 12, 40],
        np.array([[5, 6, 7], [30, 30, 31]]),
        torch.tensor([[70, 71], [1, 0]]),
        range(10, 14),
    ],
    ids=["slice", "list", "ndarray-2d", "tensor-2d", "range"],
)
def test_get_any_index_matches_the_format_layer(storage, decoded, index):  # noqa: F811
    out = storage.get(index)
    flat = np.asarray(
        range(len(storage))[index] if isinstance(index, slice) else np.asarray(index)
    ).reshape(-1)
    assert out.batch_size == torch.Size(
        np.asarray(flat if isinstance(index, (slice, range, list)) else index).shape
    )
    images = out["obs", "eye_in_hand_rgb"].reshape(-1, 16, 16, 3).numpy()
    actions = out["actions"].reshape(-1, 7).numpy()
    for i, step in enumerate(flat):
        assert np.array_equal(images[i], expected_step(decoded, int(step), "obs/eye_in_hand_rgb"))
        assert np.array_equal(actions[i], expected_step(decoded, int(step), "actions"))


def test_index_errors_are_explicit(storage):
    n = len(storage)
    with pytest.raises(
        IndexError,
        match=re.escape(f"step index {n} is out of range for a KnonikStorage of {n} steps."),
    ):
        storage[n]
    with pytest.raises(TypeError, match=re.escape("KnonikStorage cannot be indexed with float")):
        storage[1.5]
    with pytest.raises(TypeError, match=re.escape(
            "KnonikStorage indices must be integers (or a bool mask), got dtype torch.float32.")):
        storage.get(torch.tensor([1.7]))  # not step 1
    with pytest.raises(IndexError, match=re.escape(
            f"a bool mask of shape [3] does not match the KnonikStorage's shape [{n}]")):
        storage.get(torch.tensor([True, False, True]))
    mask = torch.zeros(n, dtype=torch.bool)
    mask[[2, 40]] = True
    assert storage.get(mask)["step"].tolist() == storage.get([2, 40])["step"].tolist()
    assert storage.contains(3) and not storage.contains(n)
    assert storage.contains(torch.tensor([0, n])).tolist() == [True, False]
    for huge in (2**64 - 1, 2**64 - n):  # would wrap to -1 (the last step) as int64
        with pytest.raises(IndexError, match=re.escape(f"step index {huge} is out of range")):
            storage.get(np.array([huge], dtype=np.uint64))


def test_constructor_refuses_masks_and_floats_where_ints_are_meant(dataset_path):  # noqa: F811
    from knonik_torchrl.errors import InvalidArgumentError

    mask = np.array([False, False, True, True, False, False])
    for given in (mask, torch.from_numpy(mask), mask.tolist(), [1.0, 2]):
        with pytest.raises(TypeError, match=re.escape(
                "KnonikStorage: episodes= takes integer episode ids, got ")):
            KnonikStorage(dataset_path, episodes=given)
    assert KnonikStorage(dataset_path, episodes=np.flatnonzero(mask)).episode_ids.tolist() == [2, 3]
    for bad in (2.5, True, "2"):
        with pytest.raises(InvalidArgumentError, match=re.escape(
                f"max_active_episodes must be an int >= 1 or None, got {bad!r}.")):
            KnonikStorage(dataset_path, max_active_episodes=bad)
    assert KnonikStorage(dataset_path, max_active_episodes=np.int64(2)).budget.capacity == 2


def test_plain_replay_buffer_call_samples_windows(storage, decoded):  # noqa: F811
    rb = TensorDictReplayBuffer(
        storage=storage, sampler=KnonikWindowSampler(10, seed=0), batch_size=32
    )
    batch = rb.sample()
    assert batch.batch_size == torch.Size([32, 10])
    assert batch["obs", "agentview_rgb"].dtype == torch.uint8
    assert batch["obs", "agentview_rgb"].shape == (32, 10, 16, 16, 3)
    assert batch["mask"].dtype == torch.bool
    for b in range(32):
        ep = int(batch["episode"][b, 0])
        assert (batch["episode"][b] == ep).all()
        steps = batch["step"][b].numpy()
        assert np.array_equal(
            batch["actions"][b].numpy(), as_float32(decoded[ep]["actions"][steps])
        )
        assert batch["mask"][b].tolist() == [
            s < LENGTHS[ep] for s in range(steps[0], steps[0] + 10)
        ]
    plain = ReplayBuffer(storage=storage, sampler=KnonikWindowSampler(10, seed=0), batch_size=4)
    assert plain.sample().batch_size == torch.Size([4, 10])
    assert len(rb) == len(storage)


@pytest.mark.parametrize("cap", [None, 3], ids=["uncapped", "cap3"])
@pytest.mark.parametrize("cache", CACHES, ids=CACHES)
def test_first_batch_decodes_only_what_it_needs(dataset_path, tmp_path, cache, cap):  # noqa: F811
    storage = KnonikStorage(dataset_path, cache=cache, cache_dir=tmp_path, max_active_episodes=cap)
    rb = TensorDictReplayBuffer(
        storage=storage, sampler=KnonikWindowSampler(4, seed=0), batch_size=8
    )
    batch = rb.sample()
    touched = set(batch["episode"].flatten().tolist())
    storage.cache.wait()
    # the warm-up prefix (one episode, two when the first is shorter than a batch)
    assert len(touched) <= storage.cache.decodes <= 2
    assert touched <= set(storage.cache.resident())
    for _ in range(6):
        rb.sample()
    storage.cache.wait()
    assert storage.cache.decodes > len(touched)  # later batches decode ahead in the background
    storage.close()


@pytest.mark.parametrize("cache", CACHES, ids=CACHES)
def test_max_active_episodes_caps_the_cache(dataset_path, tmp_path, cache):  # noqa: F811
    storage = KnonikStorage(dataset_path, cache=cache, cache_dir=tmp_path, max_active_episodes=2)
    rb = TensorDictReplayBuffer(
        storage=storage, sampler=KnonikWindowSampler(10, seed=1), batch_size=8
    )
    seen = set()
    for _ in range(30):
        batch = rb.sample()
        seen |= set(batch["episode"][:, 0].tolist())
        assert len(storage.cache.resident()) <= 2
        assert len(set(batch["episode"][:, 0].tolist())) <= 2  # pool of 1 (+ its successor)
    storage.cache.wait()
    assert len(seen) == len(LENGTHS)  # the pool moved through every episode
    storage.close()


@pytest.mark.parametrize("cache", CACHES, ids=CACHES)
def test_cap_bounds_decoded_bytes_whatever_the_episode_lengths(dataset_path, tmp_path, cache):  # noqa: F811
    # LENGTHS run from 7 to 20 steps: a count cap alone would let the long ones pile up.
    storage = KnonikStorage(dataset_path, cache=cache, cache_dir=tmp_path, max_active_episodes=3)
    budget = storage.max_active_bytes
    per_step = storage.step_bytes
    assert budget == int(np.ceil(3 * np.mean(LENGTHS) * per_step))
    arrays = storage.cache.get(2)
    assert sum(a.nbytes for a in arrays.values()) == storage.episode_nbytes(2) == 20 * per_step
    sampler = KnonikWindowSampler(4, seed=2)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=8)
    for _ in range(60):
        rb.sample()
        # one snapshot: background decodes start and finish meanwhile
        snap = storage.cache.snapshot()
        resident = snap.resident_nbytes
        assert resident == sum(storage.episode_nbytes(e) for e in snap.resident)
        assert resident <= budget, sorted(snap.resident)  # a count cap alone let 3 x 20 in
        # in flight: the background decodes (one may exceed the budget by its workspace),
        # or a decode the batch itself needed
        in_flight = sum(
            storage.episode_nbytes(e) for e in set(snap.in_flight) - set(snap.resident)
        )
        assert resident + in_flight <= budget + max(LENGTHS) * per_step
    assert KnonikStorage(dataset_path, cache=cache).max_active_bytes is None
    storage.close()


@pytest.mark.parametrize("cap", [None, 1, 3], ids=["uncapped", "cap1", "cap3"])
def test_the_storage_owns_the_budget_and_sets_malloc_when_capped(
    dataset_path, tmp_path, monkeypatch, cap  # noqa: F811
):
    from knonik_torchrl.storages import ResidencyBudget, memory

    calls = []

    class Libc:  # glibc's two entry points, recorded
        def mallopt(self, param, value):
            calls.append((param, value))
            return 1

        def malloc_trim(self, pad):
            return 0

    monkeypatch.setattr(memory, "_LIBC", Libc())
    monkeypatch.setattr(memory, "_APPLIED", False)
    storage = KnonikStorage(dataset_path, cache="ram", max_active_episodes=cap,
                            episodes=[0, 2, 3])
    budget = storage.budget
    lengths = [LENGTHS[0], LENGTHS[2], LENGTHS[3]]
    assert budget == ResidencyBudget.mean_sized(cap, lengths, storage.step_bytes, nbytes=len)
    assert (storage.max_active_episodes, storage.max_active_bytes) == (
        budget.capacity, budget.capacity_bytes)
    assert budget.size(2) == storage.episode_nbytes(2) == LENGTHS[2] * storage.step_bytes
    assert budget.work(2) == storage.decode_workspace(2) > 0
    assert calls == []  # nothing process-wide before the cache is built
    storage[0:3]
    assert storage.cache.budget is budget
    assert calls == ([] if cap is None else [(-3, memory.MMAP_THRESHOLD)])
    storage.close()


def test_episode_subset_quarantine_and_selection(tmp_path, episode_factory):
    path = tmp_path / "q"
    with DatasetWriter(path) as w:
        for i in range(4):
            w.add_episode(episode_factory(5 + i, size=8, seed=i), metadata={"task_id": i % 2})
    Dataset(path).set_quarantine([2])
    assert episodes_where(Dataset(path), task_id=0) == [0, 2]
    assert episodes_where(str(path), task_id=[0, 1], predicate=lambda m: m["task_id"] == 1) == [
        1,
        3,
    ]
    s = KnonikStorage(path, cache="ram", episodes=episodes_where(path, task_id=0))
    assert s.episode_ids.tolist() == [0] and len(s) == 5  # episode 2 is quarantined
    s = KnonikStorage(path, cache="ram", episodes=[3, 2, 1], exclude_quarantined=False)
    assert s.episode_ids.tolist() == [3, 2, 1] and s[0]["episode"].item() == 3
    assert KnonikStorage(path, cache="ram", keys=["obs/ee_pos", "actions"]).keys == [
        "obs/ee_pos",
        "actions",
    ]
    with pytest.raises(KeyError, match=re.escape("key 'obs/depth' is not in the dataset")):
        KnonikStorage(path, keys=[("obs", "depth")])
    with pytest.raises(IndexError, match=re.escape("episodes=[9] are not in the dataset")):
        KnonikStorage(path, episodes=[9])


def test_a_pickled_copy_keeps_the_view_when_the_quarantine_changes(tmp_path, episode_factory):
    """A DataLoader worker unpickles the storage later: it must show the parent's
    episodes, not the quarantine list of that moment (the sampler's step indices would
    then name other episodes, or none)."""
    path = tmp_path / "q"
    with DatasetWriter(path) as w:
        for i in range(3):
            w.add_episode(episode_factory(10 + 5 * i, size=8, seed=i))
    storage = KnonikStorage(path, cache="ram")
    payload = pickle.dumps(storage)
    Dataset(path).set_quarantine([0])  # e.g. `knonik score --write` meanwhile
    clone = pickle.loads(payload)
    assert clone.episode_ids.tolist() == [0, 1, 2] and len(clone) == len(storage) == 45
    assert clone[[0, 12, 44]]["episode"].tolist() == [0, 1, 2]
    assert KnonikStorage(path, cache="ram").episode_ids.tolist() == [1, 2]  # a new one hides 0
    with DatasetWriter(path, append=True) as w:  # appended later: not in the copy's view
        w.add_episode(episode_factory(7, size=8, seed=9))
    assert len(pickle.loads(payload)) == 45

def test_read_only_storage_refuses_writes(storage):
    rb = TensorDictReplayBuffer(storage=storage, batch_size=2)
    data = TensorDict({"actions": torch.zeros(3, 7)}, [3])
    message = (
        f"KnonikStorage({storage.path!r}) is read-only: it cannot store 3 new step(s). Open it "
        "with KnonikStorage(path, writable=True) to append episodes."
    )
    with pytest.raises(ReadOnlyDatasetError, match=re.escape(message)):
        rb.extend(data)
    with pytest.raises(PermissionError, match=re.escape("cannot be emptied")):
        storage._empty()


def episode_td(episode_factory, length, seed, *, done_key=("next", "done")):
    arrays = episode_factory(length, size=8, seed=seed)
    td = TensorDict({}, [length])
    for key, value in arrays.items():
        td.set(tuple(key.split("/")), torch.as_tensor(value))
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    if done_key is not None:
        td.set(done_key, done)
    return td


def test_a_writable_storage_appends_in_the_dataset_s_own_preset(tmp_path, episode_factory):
    path = tmp_path / "lossy"
    first = KnonikStorage(path, writable=True, cache="ram", preset="lossy", encode_workers=0)
    TensorDictReplayBuffer(storage=first).extend(episode_td(episode_factory, 6, 0))
    first.close()
    with pytest.raises(SchemaMismatchError, match=re.escape(
            f"KnonikStorage({str(path)!r}): preset='lossless', but the dataset was written "
            "with preset 'lossy'; appending would mix presets")):
        KnonikStorage(path, writable=True, cache="ram", preset="lossless")
    storage = KnonikStorage(path, writable=True, cache="ram", encode_workers=0)
    assert storage.preset == "lossy"
    rb = TensorDictReplayBuffer(storage=storage, sampler=KnonikWindowSampler(4, seed=0))
    rb.extend(episode_td(episode_factory, 5, 1))
    storage.close()
    ds = Dataset(path)
    assert len(ds) == 2 and ds.preset == "lossy"
    chains = {str(ds.episode(i).codecs["obs/agentview_rgb"]) for i in range(2)}
    assert len(chains) == 1, chains  # the appended episode is coded like the first
    assert KnonikStorage(path, preset="ultra").preset == "lossy"  # read-only: ignored
    assert KnonikStorage(tmp_path / "new", writable=True).preset == "lossless"


def test_writable_storage_appends_whole_episodes(tmp_path, episode_factory):
    path = tmp_path / "w"
    storage = KnonikStorage(path, writable=True, cache="ram", preset="lossless")
    assert len(storage) == 0
    rb = TensorDictReplayBuffer(
        storage=storage, sampler=KnonikWindowSampler(4, seed=0), batch_size=2
    )
    two = torch.cat([episode_td(episode_factory, 6, 0), episode_td(episode_factory, 5, 1)])
    rb.extend(two)
    storage.flush()  # episodes are encoded and committed in the background
    assert storage.episode_lengths.tolist() == [6, 5] and len(rb) == 11
    assert rb.sample().batch_size == torch.Size([2, 4])
    with_ids = episode_td(episode_factory, 4, 2, done_key=None)
    with_ids.set("episode", torch.full((4,), 9))
    with_ids.set(("next", "done"), torch.zeros(4, 1, dtype=torch.bool))
    rb.extend(with_ids)  # 'episode' ids give whole episodes, whatever the done flags say
    storage.flush()
    assert storage.episode_lengths.tolist() == [6, 5, 4] and storage.staged_steps == 0
    ds = Dataset(path)
    original = episode_factory(5, size=8, seed=1)
    assert np.array_equal(ds.read_episode(1)["obs/agentview_rgb"], original["obs/agentview_rgb"])
    assert np.array_equal(
        storage[6:11]["obs", "agentview_rgb"].numpy(), original["obs/agentview_rgb"]
    )
    partial = episode_td(episode_factory, 5, 3)
    partial[("next", "done")][-1] = False
    rb.extend(partial)  # an unfinished trajectory is staged, never sampled
    storage.flush()
    assert storage.episode_lengths.tolist() == [6, 5, 4] and storage.staged_steps == 5
    with pytest.raises(
        ReadOnlyDatasetError, match=re.escape("is append-only: stored steps cannot be overwritten")
    ):
        storage[0] = episode_td(episode_factory, 1, 0)


def test_add_of_single_steps_commits_the_episode_one_extend_would(tmp_path, episode_factory):
    episode = episode_td(episode_factory, 5, 0)
    one = KnonikStorage(tmp_path / "extend", writable=True, cache="ram", encode_workers=0)
    TensorDictReplayBuffer(storage=one, batch_size=2).extend(episode)
    steps = KnonikStorage(tmp_path / "add", writable=True, cache="ram", encode_workers=0)
    rb = TensorDictReplayBuffer(storage=steps, batch_size=2)
    for t in range(5):
        rb.add(episode[t])  # batch_size []: one step each, as TorchRL's storages take them
        assert steps.episode_lengths.tolist() == ([5] if t == 4 else [])
        assert steps.staged_steps == (0 if t == 4 else t + 1)
    one.close()
    steps.close()
    want, got = Dataset(tmp_path / "extend"), Dataset(tmp_path / "add")
    assert got.episode_lengths.tolist() == [5] and got.schema == want.schema
    a, b = want.read_episode(0), got.read_episode(0)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_state_dict_and_checkpoint_round_trip(dataset_path, tmp_path):  # noqa: F811
    storage = KnonikStorage(dataset_path, cache="ram", episodes=[4, 1, 2])
    state = storage.state_dict()
    other = KnonikStorage(dataset_path, cache="ram")
    other.load_state_dict(state)
    assert other.episode_ids.tolist() == [4, 1, 2]
    assert torch.equal(other[:]["actions"], storage[:]["actions"])
    sampler = KnonikWindowSampler(5, seed=3)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=4)
    rb.sample()
    rb.dumps(tmp_path / "ckpt")
    expected = rb.sample()
    rb2 = TensorDictReplayBuffer(
        storage=KnonikStorage(dataset_path, cache="ram"),
        sampler=KnonikWindowSampler(5),
        batch_size=4,
    )
    rb2.loads(tmp_path / "ckpt")
    assert rb2.storage.episode_ids.tolist() == [4, 1, 2]
    got = rb2.sample()
    assert torch.equal(got["index"], expected["index"]) and torch.equal(
        got["actions"], expected["actions"]
    )
    bad = dict(state, checksums=["0" * 8] * 3)
    with pytest.raises(ValueError, match=re.escape("whose content changed since it was saved")):
        other.load_state_dict(bad)


def test_load_state_dict_restores_the_saved_keys_and_checks_the_steps(tmp_path,
                                                                    episode_factory):
    path = tmp_path / "grow"
    with DatasetWriter(path) as w:
        for i in range(3):
            w.add_episode(episode_factory(5 + i, size=8, seed=i))
    saved = KnonikStorage(path, cache="ram", keys=["actions", "obs/ee_pos"])
    state = saved.state_dict()
    other = KnonikStorage(path, cache="ram", keys=["obs/agentview_rgb"], episodes=[1])
    other.load_state_dict(state)  # the saved view, keys included (the ReplayBuffer.loads view)
    assert other.keys == ["actions", "obs/ee_pos"] and other.episode_ids.tolist() == [0, 1, 2]
    assert sorted(other[0:2].keys()) == ["actions", "episode", "obs", "step"]
    with DatasetWriter(path, append=True) as w:  # the dataset grows: the saved view is kept
        w.add_episode(episode_factory(4, size=8, seed=9))
    grown = KnonikStorage(path, cache="ram")
    assert len(grown) == 22
    grown.load_state_dict(state)
    assert grown.episode_ids.tolist() == [0, 1, 2] and len(grown) == 18
    assert torch.equal(grown[:]["actions"], saved[:]["actions"])
    before = (other.keys, other.episode_ids.tolist())
    with pytest.raises(ValueError, match=re.escape(
            f"{state['path']}: the saved KnonikStorage state describes a view of 19 steps over "
            "3 episode(s), but those episodes hold 18 steps here now")):
        other.load_state_dict(dict(state, num_steps=19))
    with pytest.raises(KeyError, match=re.escape("key 'obs/depth' is not in the dataset")):
        other.load_state_dict(dict(state, keys=["obs/depth"]))
    with pytest.raises(ValueError, match=re.escape("the state lacks ['keys', 'num_steps']")):
        other.load_state_dict({k: state[k] for k in ("path", "episodes", "checksums")})
    assert (other.keys, other.episode_ids.tolist()) == before  # a refused state changes nothing
    assert torch.equal(other[:]["actions"], saved[:]["actions"])


def test_float_dtype_must_be_a_floating_dtype(dataset_path):  # noqa: F811
    for bad in (torch.int32, torch.bool, torch.bfloat16, "float32", np.float32):
        with pytest.raises(ValueError, match=re.escape(
                f"KnonikStorage: float_dtype={bad!r} is not a floating dtype the storage can "
                "cast to; pass one of torch.float16, torch.float32, torch.float64, or None")):
            KnonikStorage(dataset_path, cache="ram", float_dtype=bad)
    half = KnonikStorage(dataset_path, cache="ram", float_dtype=torch.float16, keys=["actions"])
    assert half[0:2]["actions"].dtype == torch.float16
    assert KnonikStorage(dataset_path, cache="ram", float_dtype=None).float_dtype is None


def test_pickling_reopens_files(storage):
    storage[0:3]  # warm the cache: it must not travel
    clone = pickle.loads(pickle.dumps(storage))
    assert clone.cache.resident() == [] and len(clone) == len(storage)
    assert torch.equal(
        clone[[5, 40]]["obs", "agentview_rgb"], storage[[5, 40]]["obs", "agentview_rgb"]
    )
    rb = TensorDictReplayBuffer(
        storage=clone, sampler=KnonikWindowSampler(10, seed=0), batch_size=2
    )
    assert pickle.loads(pickle.dumps(rb)).sample().batch_size == torch.Size([2, 10])


@pytest.mark.parametrize("cap", [2, 3, 4], ids=["cap2", "cap3", "cap4"])
@pytest.mark.parametrize("cache", CACHES, ids=CACHES)
def test_capped_cache_loads_each_episode_once_per_visit(dataset_path, tmp_path, cache, cap):  # noqa: F811
    # An episode retiring mid-batch is still read by that batch: evicting it for the next
    # decode re-decoded it synchronously in get() (~3 decodes per visit on LIBERO).
    storage = KnonikStorage(dataset_path, cache=cache, cache_dir=tmp_path, max_active_episodes=cap)
    depth = 1  # the default prefetch depth for caps 2 to 4, given to be read here
    sampler = KnonikWindowSampler(4, seed=0, prefetch_depth=depth)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=8)
    for _ in range(40):  # about four passes through the episodes
        rb.sample()
        storage.cache.wait()
        assert len(storage.cache.resident()) <= cap
    queue = sampler.state_dict()["pool"]
    entered = queue["queue_epoch"] * len(LENGTHS) + queue["queue_pos"]  # pool visits so far
    assert entered >= 3 * len(LENGTHS)
    assert storage.cache.loads <= entered + depth  # one load per visit (+ those decoded ahead)
    storage.close()


def test_batches_reuse_buffers_only_once_released(storage, decoded):  # noqa: F811
    index = np.array([[5, 6, 7], [30, 31, 32]])
    first = storage.get(index)
    kept = first["obs", "agentview_rgb"][1]  # a view keeps the first batch's buffer alive
    snapshot = kept.clone()
    second = storage.get(np.array([[40, 41, 42], [0, 1, 2]]))
    assert not np.shares_memory(second["obs", "agentview_rgb"].numpy(), kept.numpy())
    released = second["obs", "agentview_rgb"].data_ptr()
    del first, second
    third = storage.get(np.array([[60, 61, 62], [10, 11, 12]]))  # reuses the second's
    assert torch.equal(kept, snapshot)  # the batch still held was never overwritten
    for row, steps in enumerate([[60, 61, 62], [10, 11, 12]]):
        for t, step in enumerate(steps):
            assert np.array_equal(
                third["obs", "agentview_rgb"][row, t].numpy(),
                expected_step(decoded, step, "obs/agentview_rgb"),
            )
    assert third["obs", "agentview_rgb"].data_ptr() == released


def test_batch_buffers_pool_is_bounded():
    from knonik_torchrl.storages.gather import BatchBuffers

    pool = BatchBuffers(per_shape=2, max_shapes=2)
    held = [pool.take("a", (4, 3), np.dtype("uint8")) for _ in range(3)]  # all in use
    assert len({id(a) for a in held}) == 3
    assert pool.nbytes() == 2 * 12  # the third was not pooled
    first = id(held[0])
    again = pool.take("a", (4, 3), np.dtype("uint8"))
    assert pool.nbytes() == 2 * 12 and id(again) not in {id(a) for a in held[:2]}
    del held, again
    assert id(pool.take("a", (4, 3), np.dtype("uint8"))) == first  # free once unreferenced
    pool.take("b", (2,), np.dtype("float32"))
    pool.take("c", (2,), np.dtype("float32"))  # drops the least recently used shape ("a")
    assert pool.nbytes() == 2 * 8
    with pytest.raises(ValueError, match="per_shape"):
        BatchBuffers(per_shape=-1)


@pytest.mark.parametrize(("keys", "message"), [
    (("step",), "key 'step': 'step' is a name the storage adds"),
    (("mask",), "key 'mask': 'mask' is a name the storage adds"),
    (("obs",), "keys 'obs' and 'obs/agentview_rgb': 'obs' is an array and also a prefix"),
], ids=["step", "mask", "prefix"])
def test_a_dataset_with_keys_the_storage_would_lose_is_refused(tmp_path, monkeypatch,
                                                              episode_factory, keys, message):
    """Datasets written before key layouts were checked: refused on open, never overwritten."""
    import knonik_torchrl.format.dataset as dataset_module
    import knonik_torchrl.format.encode as encode_module
    from knonik_torchrl.errors import SchemaMismatchError

    episode = episode_factory(8, size=8, seed=0)
    for key in keys:
        episode[key] = np.arange(8, dtype=np.int64)  # "obs" is also a prefix of obs/...
    path = tmp_path / "old"
    with monkeypatch.context() as m:  # the writer of an older version did not check
        m.setattr(encode_module, "check_key_layout", lambda *a, **k: None)
        m.setattr(dataset_module, "check_key_layout", lambda *a, **k: None)
        with DatasetWriter(path, preset="lossless") as w:
            w.add_episode(episode)
    with pytest.raises(SchemaMismatchError, match=re.escape(f"{path}: {message}")):
        KnonikStorage(str(path), cache="ram")


def test_decoded_data_is_never_cast_to_another_kind(dataset_path, tmp_path,  # noqa: F811
                                                    monkeypatch):
    from knonik_torchrl.errors import SchemaMismatchError

    real = Dataset.read_episode

    def ints(self, i, keys=None):
        arrays = real(self, i, keys)
        return {k: (v.astype(np.int64) if k == "actions" else v) for k, v in arrays.items()}

    monkeypatch.setattr(Dataset, "read_episode", ints)
    storage = KnonikStorage(dataset_path, cache="ram", cache_dir=str(tmp_path))
    try:
        with pytest.raises(SchemaMismatchError, match=re.escape(
                "key 'actions': decoded dtype int64 differs from the dataset schema's float32; "
                "refusing to cast it")):
            storage.get(0)
    finally:
        storage.close()


@pytest.mark.parametrize("episodes", [None, [4, 1, 2]], ids=["all", "subset"])
def test_get_is_the_validated_tensordict_of_the_steps(dataset_path, decoded, episodes):  # noqa: F811
    """The warm path (unvalidated TensorDict, copies after it) hands out exactly what
    ``TensorDict(...)`` of the decoded steps is: keys, nesting, dtypes, values, ids."""
    s = KnonikStorage(dataset_path, cache="ram", episodes=episodes)
    try:
        ids = s.episode_ids.tolist()
        starts = np.concatenate([[0], np.cumsum(s.episode_lengths)[:-1]])
        sampler = KnonikWindowSampler(10, seed=3)
        index = [sampler.sample(s, 6)[0] for _ in range(3)][-1]  # padded windows included
        for idx in (index, torch.tensor([len(s) - 1, 0, 5]), 7):
            out = s.get(idx)
            flat = np.asarray(idx).reshape(-1)
            pos = np.searchsorted(starts, flat, side="right") - 1
            rows = [(ids[p], int(g - starts[p])) for p, g in zip(pos, flat, strict=True)]
            shape = tuple(np.asarray(idx).shape)
            tree = {"obs": {}, "episode": torch.tensor([e for e, _ in rows]).reshape(shape),
                    "step": torch.tensor([t for _, t in rows]).reshape(shape)}
            for key in s.keys:
                leaf = np.stack([as_float32(decoded[e][key][t]) for e, t in rows])
                leaf = torch.from_numpy(leaf.reshape(shape + decoded[0][key].shape[1:]))
                node = tree["obs"] if key.startswith("obs/") else tree
                node[key.removeprefix("obs/")] = leaf
            want = TensorDict(tree, batch_size=shape)
            assert sorted(out.keys(True, True), key=str) == sorted(want.keys(True, True), key=str)
            assert out.batch_size == want.batch_size and out["obs"].batch_size == shape
            assert (out.device, out.names, out.is_locked) == (None, want.names, False)
            for key in want.keys(True, True):
                assert out[key].dtype == want[key].dtype, key
                assert torch.equal(out[key], want[key]), key
    finally:
        s.close()


def test_deferred_copies_fill_the_batches_when_run_and_only_in_that_thread(storage, decoded):  # noqa: F811
    import threading

    index = np.array([[5, 6, 7], [30, 31, 32]])
    want = storage.get(index)["obs", "agentview_rgb"].clone()
    copies = storage.defer_copies()
    try:
        batch = storage.get(index)
        other = {}
        thread = threading.Thread(target=lambda: other.update(out=storage.get(index)))
        thread.start()
        thread.join()
    finally:
        storage.end_deferred_copies()
    assert len(copies) == 1  # the other thread copied inside its own get()
    assert torch.equal(other["out"]["obs", "agentview_rgb"], want)
    copies[0]()
    assert torch.equal(batch["obs", "agentview_rgb"], want)
    assert np.array_equal(batch["actions"][1].numpy(), as_float32(decoded[2]["actions"][11:14]))
    after = storage.get(index)  # copies inside get() again
    assert len(copies) == 1 and torch.equal(after["obs", "agentview_rgb"], want)
    pickle.loads(pickle.dumps(storage)).close()  # the per-thread state is not pickled


@pytest.mark.parametrize("cache", ["ram", "mmap"])
def test_every_format_dtype_comes_back_as_its_torch_dtype(tmp_path, cache):
    """uint64 (a timestamp in ns, say) is a format dtype and a torch one: the storage
    refused it at the first sample() ("cannot hold arrays of dtype uint64")."""
    ts = np.arange(12, dtype=np.uint64) + np.uint64(2**63 + 5)
    arrays = {
        "u64": ts, "u32": ts.astype(np.uint32), "u16": ts.astype(np.uint16),
        "i8": np.arange(12, dtype=np.int8), "b": np.arange(12) % 2 == 0,
        "f16": np.linspace(0, 1, 12, dtype=np.float16),
    }
    with DatasetWriter(tmp_path / "ds") as w:
        for part in (slice(0, 6), slice(6, 12)):
            w.add_episode({k: v[part] for k, v in arrays.items()})
    storage = KnonikStorage(tmp_path / "ds", cache=cache, cache_dir=tmp_path / "cache",
                            float_dtype=None)
    try:
        got = storage[torch.tensor([0, 7, 11])]
        for key, value in arrays.items():
            assert got[key].numpy().tolist() == value[[0, 7, 11]].tolist(), key
        batch = TensorDictReplayBuffer(storage=storage, batch_size=4,
                                       sampler=KnonikWindowSampler(3, seed=0)).sample()
        assert batch["u64"].dtype == torch.uint64 and batch["u64"].shape == (4, 3)
        assert set(batch["u64"].numpy().ravel().tolist()) <= set(ts.tolist())
    finally:
        storage.close()


def test_storages_of_other_float_dtypes_share_the_camera_entries(tmp_path):
    """Every key's mmap entry was named after float_dtype, so a float16 and a float32
    storage on one cache_dir each cached the (uint8) cameras: twice the disk."""
    rng = np.random.default_rng(0)
    with DatasetWriter(tmp_path / "ds") as w:
        w.add_episode({"obs/cam": rng.integers(0, 256, (6, 8, 8, 3), dtype=np.uint8),
                       "actions": rng.normal(size=(6, 2))})
    cache = tmp_path / "cache"
    seen = {}
    for dtype in (torch.float32, torch.float16, None):
        storage = KnonikStorage(tmp_path / "ds", cache="mmap", cache_dir=cache, float_dtype=dtype)
        try:
            got = storage[torch.arange(6)]
            assert got["actions"].dtype == (dtype or torch.float64)
            seen[dtype] = got["obs", "cam"].clone()
        finally:
            storage.close()
    names = sorted(p.name for p in cache.rglob("*.knkc"))
    assert sum("cam" in n for n in names) == 1, names  # one camera entry for all three
    assert sum("actions" in n for n in names) == 3, names  # one per float dtype
    assert all(torch.equal(seen[torch.float32], v) for v in seen.values())
