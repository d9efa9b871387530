"""samplers.windows: window steps, masks and window ids (the sampler's and KnonikDataset's
geometry), pinned against the formulas they are defined by."""

from __future__ import annotations

import numpy as np
import pytest

from knonik_torchrl.samplers import WindowIndex, window_steps


def reference_steps(starts, lengths, episodes, anchors, seq_len, frame_stack):
    """Global steps and mask of each window, one step at a time (clamped to the episode)."""
    index, mask = [], []
    for e, a in zip(episodes, anchors, strict=True):
        local = range(a - (frame_stack - 1), a + seq_len)
        mask.append([0 <= t < lengths[e] for t in local])
        index.append([starts[e] + min(max(t, 0), lengths[e] - 1) for t in local])
    return np.asarray(index, dtype=np.int64), np.asarray(mask, dtype=bool)


@pytest.mark.parametrize("frame_stack", [1, 3], ids=["fs1", "fs3"])
def test_window_steps_clamp_to_the_episode_and_mask_the_padding(frame_stack):
    rng = np.random.default_rng(frame_stack)
    lengths = np.array([12, 1, 7, 30, 0, 5], dtype=np.int64)  # an empty episode too
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    episodes = rng.integers(0, lengths.size, 64)
    anchors = rng.integers(-3, 35, 64)  # before, inside and past each episode
    got_index, got_mask = window_steps(starts, lengths, episodes, anchors, 6,
                                       frame_stack=frame_stack)
    want_index, want_mask = reference_steps(starts.tolist(), lengths.tolist(), episodes.tolist(),
                                            anchors.tolist(), 6, frame_stack)
    assert got_index.dtype == np.int64 and got_mask.dtype == bool
    np.testing.assert_array_equal(got_index, want_index)
    np.testing.assert_array_equal(got_mask, want_mask)


@pytest.mark.parametrize(("pad", "frame_stack"), [(True, 1), (False, 1), (False, 3)],
                         ids=["pad", "no-pad", "no-pad-fs3"])
def test_locate_inverts_window_ids_over_every_window(pad, frame_stack):
    lengths = np.array([12, 3, 20, 9], dtype=np.int64)
    index = WindowIndex(lengths, 5, frame_stack=frame_stack, pad=pad)
    first = 0 if pad else frame_stack - 1
    counts = [n if pad else max(n - (frame_stack - 1 + 5) + 1, 0) for n in lengths.tolist()]
    want = [(e, first + i) for e, n in enumerate(counts) for i in range(n)]
    assert len(index) == len(want)
    episodes, anchors = index.locate(np.arange(len(index)))
    assert list(zip(episodes.tolist(), anchors.tolist(), strict=True)) == want
    assert index.window_id(episodes, anchors).tolist() == list(range(len(index)))
    ids = np.array([len(index) - 1, 0, 4])
    before = ids.copy()
    index.locate(ids)
    assert np.array_equal(ids, before)  # the caller's ids are never written
