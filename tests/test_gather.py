"""storages.gather: the batch path copies windows exactly as fancy indexing would."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from knonik_torchrl.storages.gather import (
    BatchBuffers,
    batch_tensordict,
    gather,
    normalize_index,
    plan_gather,
    runs,
)

SPECS = {"cam": ((4, 4, 3), np.dtype("uint8")), "act": ((7,), np.dtype("float32")),
         "flag": ((), np.dtype("bool"))}


def episodes_of(rng, lengths):
    return {e: {"cam": rng.integers(0, 256, (n, 4, 4, 3)).astype(np.uint8),
                "act": rng.standard_normal((n, 7)).astype(np.float32),
                "flag": rng.random(n) < 0.5} for e, n in enumerate(lengths)}


@pytest.mark.parametrize("frame_stack", [1, 3], ids=["fs1", "fs3"])
@pytest.mark.parametrize("pooled", [False, True], ids=["fresh", "pooled"])
def test_windows_and_other_rows_match_fancy_indexing(frame_stack, pooled):
    rng = np.random.default_rng(frame_stack)
    lengths = [5, 12, 1, 30]
    cache = episodes_of(rng, lengths)
    width, rows = frame_stack - 1 + 6, 24
    ep = rng.integers(0, len(lengths), rows)
    anchor = (rng.random(rows) * np.asarray(lengths)[ep]).astype(np.int64)
    local = np.clip(anchor[:, None] + np.arange(-(frame_stack - 1), 6),  # padded both ends
                    0, np.asarray(lengths)[ep][:, None] - 1)
    episodes = np.repeat(ep, width).reshape(rows, width)
    local[0] = local[0][::-1]  # a row that is no window (falls back to fancy indexing)
    episodes[1, -1] = (episodes[1, -1] + 1) % len(lengths)  # a row across two episodes
    local[1, -1] = 0
    buffers = BatchBuffers() if pooled else None
    for _ in range(2):  # the pooled path reuses its arrays the second time
        out = gather(local.ravel(), (rows, width), episodes.ravel(), local.ravel(),
                     cache.__getitem__, SPECS, buffers)
        for key in SPECS:
            want = np.stack([cache[e][key][s] for e, s in zip(episodes.ravel(), local.ravel(),
                                                              strict=True)])
            got = out[key].numpy()
            assert got.shape == (rows, width, *SPECS[key][0])
            np.testing.assert_array_equal(got.reshape(want.shape), want)
        del out


# ---------------------------------------------------------------- index and runs
LENGTH = 50


@pytest.mark.parametrize("index", [
    7, -1, -LENGTH, np.int32(3), slice(40, 3, -6), range(2, 9),
    [0, -2, 49], np.array([[3, 4], [-5, 0]], dtype=np.int32), np.array([1, 2], dtype=np.uint8),
    np.array([True] * 3 + [False] * (LENGTH - 3)),
    torch.tensor([[5, 6, 7], [-1, 0, 1]]), torch.tensor([[5, 6], [7, 8]]).T,
    torch.tensor([1, 2], dtype=torch.int32), torch.arange(LENGTH) % 7 == 0,
], ids=["int", "neg", "-len", "np-int", "slice", "range", "list", "int32-2d", "uint8",
        "bool-array", "tensor-2d", "tensor-transposed", "tensor-int32", "bool-tensor"])
def test_normalize_index_gives_the_steps_numpy_would_index(index):
    steps = np.arange(LENGTH) * 10
    raw = index.numpy() if isinstance(index, torch.Tensor) else index
    want = np.asarray(steps[raw if not isinstance(raw, range) else list(raw)])
    before = index.clone() if isinstance(index, torch.Tensor) else None
    arr, shape = normalize_index(index, LENGTH)
    assert arr.dtype == np.int64 and arr.ndim == 1
    assert shape == want.shape
    np.testing.assert_array_equal(steps[arr].reshape(shape), want)
    if before is not None:  # the caller's index is never written
        assert torch.equal(index, before)


@pytest.mark.parametrize("bad", [LENGTH, -LENGTH - 1, 2**62, -(2**62)],
                         ids=["len", "-len-1", "huge", "-huge"])
def test_normalize_index_refuses_steps_out_of_range(bad):
    message = f"step index {bad} is out of range for a KnonikStorage of {LENGTH} steps."
    for index in (bad, [0, bad, 3], torch.tensor([[1, bad]])):
        with pytest.raises(IndexError, match=re.escape(message)):
            normalize_index(index, LENGTH)
    with pytest.raises(IndexError, match=re.escape("of 0 steps")):
        normalize_index(torch.tensor([0]), 0)
    assert normalize_index(torch.zeros(0, dtype=torch.int64), 0)[0].size == 0


@pytest.mark.parametrize("index", [
    torch.tensor([1.7]), torch.tensor([[0.0, 2.0]], dtype=torch.float64),
    torch.tensor([1 + 0j]), np.array([1.7]), [0.5, 2.0],
], ids=["tensor-float32", "tensor-float64-2d", "tensor-complex", "array-float", "list-float"])
def test_normalize_index_refuses_non_integer_dtypes(index):
    dtype = index.dtype if hasattr(index, "dtype") else np.asarray(index).dtype
    message = f"KnonikStorage indices must be integers (or a bool mask), got dtype {dtype}."
    with pytest.raises(TypeError, match=re.escape(message)):  # never truncated (1.7 -> 1)
        normalize_index(index, LENGTH)
    assert normalize_index(torch.zeros(0), LENGTH)[0].size == 0  # empty: nothing to select


@pytest.mark.parametrize("mask", [
    torch.tensor([True, False, True]), np.ones(LENGTH + 1, dtype=bool),
    torch.ones(2, LENGTH // 2, dtype=torch.bool), np.ones((LENGTH, 1), dtype=bool),
    [True, False], torch.tensor(True),
], ids=["tensor-short", "array-long", "tensor-2d", "array-2d", "list-short", "tensor-0d"])
def test_normalize_index_refuses_bool_masks_of_another_shape(mask):
    shape = list(np.shape(mask.numpy() if isinstance(mask, torch.Tensor) else mask))
    message = (
        f"a bool mask of shape {shape} does not match the KnonikStorage's shape [{LENGTH}] "
        f"({LENGTH} steps)"
    )
    with pytest.raises(IndexError, match=re.escape(message)):
        normalize_index(mask, LENGTH)


def reference_runs(episodes, local):
    """Maximal runs of consecutive steps of one episode, one step at a time."""
    starts = []
    for i in range(len(episodes)):
        if i == 0 or episodes[i] != episodes[i - 1] or local[i] != local[i - 1] + 1:
            starts.append(i)
    ends = starts[1:] + [len(episodes)]
    return starts, [b - a for a, b in zip(starts, ends, strict=True)]


@pytest.mark.parametrize("dtype", ["int64", "int32"])
def test_runs_match_a_step_by_step_reference(dtype):
    rng = np.random.default_rng(3)
    # windows, padded repeats, a window that crosses into the next episode's step 0
    episodes = np.repeat(rng.integers(0, 4, 40), 5)
    local = (np.tile(np.arange(5), 40) + np.repeat(rng.integers(0, 30, 40), 5)).clip(0, 31)
    episodes[12], local[12] = episodes[11] + 1, 0
    episodes = episodes.astype(dtype)
    starts, lengths = runs(episodes, local)
    want_starts, want_lengths = reference_runs(episodes.tolist(), local.tolist())
    assert starts.tolist() == want_starts and lengths.tolist() == want_lengths
    assert episodes.dtype == dtype  # inputs untouched
    empty = runs(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    assert [a.tolist() for a in empty] == [[], []]


# ------------------------------------------------------------ plan, fill, tensordict
@pytest.mark.parametrize("windows", [True, False], ids=["runs", "by-episode"])
def test_plan_gather_tensors_hold_the_batch_once_filled(windows):
    rng = np.random.default_rng(5)
    cache = episodes_of(rng, [9, 14, 6])
    rows, width = (12, 4) if windows else (1, 300)  # 300 single steps: the fallback path
    if windows:
        ep = np.repeat(rng.integers(0, 3, rows), width)
        anchor = np.repeat(rng.integers(0, 6, rows), width)
        local = np.minimum(np.tile(np.arange(width), rows) + anchor, np.asarray([9, 14, 6])[ep] - 1)
    else:
        ep = rng.integers(0, 3, rows * width)
        local = rng.integers(0, 1000, ep.size) % np.asarray([9, 14, 6])[ep]
    args = (local, (rows, width), ep, local, cache.__getitem__, SPECS)
    want = gather(*args)
    for cuts in (None, runs(ep, local)):
        tensors, fill = plan_gather(*args, BatchBuffers(), cuts=cuts)
        assert list(tensors) == list(SPECS)
        assert all(t.shape == want[k].shape and t.dtype == want[k].dtype
                   for k, t in tensors.items())
        ptrs = {k: t.data_ptr() for k, t in tensors.items()}
        fill()
        for key in SPECS:  # written in place: the very tensors handed out before fill()
            assert tensors[key].data_ptr() == ptrs[key]
            assert torch.equal(tensors[key], want[key])
            expected = np.stack([cache[e][key][s] for e, s in zip(ep, local, strict=True)])
            np.testing.assert_array_equal(want[key].numpy().reshape(expected.shape), expected)
    empty, fill = plan_gather(np.zeros(0, np.int64), (0, 3), np.zeros(0, np.int64),
                              np.zeros(0, np.int64), cache.__getitem__, SPECS)
    fill()
    assert empty["cam"].shape == (0, 3, 4, 4, 3)


def test_batch_tensordict_is_the_validated_constructor_without_the_checks():
    shape = torch.Size([3, 2])
    tree = {"obs": {"cam": torch.zeros(3, 2, 4, 4, 3, dtype=torch.uint8),
                    "joints": torch.ones(3, 2, 7)},
            "actions": torch.zeros(3, 2, 7), "episode": torch.zeros(3, 2, dtype=torch.int64)}
    want = TensorDict({k: dict(v) if isinstance(v, dict) else v for k, v in tree.items()},
                      batch_size=shape)
    got = batch_tensordict(tree, shape)
    assert type(got) is type(want) and type(got["obs"]) is type(want["obs"])
    assert list(got.keys(True, True)) == list(want.keys(True, True))
    for key in want.keys(True, True):
        assert got[key] is want[key]  # the leaves themselves, not copies
    assert got.batch_size == want.batch_size and got["obs"].batch_size == want["obs"].batch_size
    assert (got.device, got["obs"].device) == (want.device, want["obs"].device) == (None, None)
    assert got.names == want.names and got.is_locked == want.is_locked is False
    got.set("mask", torch.ones(3, 2, dtype=torch.bool))  # an ordinary TensorDict afterwards
    with pytest.raises(RuntimeError):
        got.set("bad", torch.ones(4))
