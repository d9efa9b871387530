"""storages.gather: the batch path copies windows exactly as fancy indexing would."""

from __future__ import annotations

import numpy as np
import pytest

from knonik_torchrl.storages.gather import BatchBuffers, gather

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
