"""Small numpy helpers shared by the curation checks (private).

Everything here is a pure function of arrays: no file access, no torch.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "true_runs",
    "longest_run",
    "flat2d",
    "to_gray",
    "frame_deltas",
    "step_speed",
    "sample_indices",
    "resample",
]


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open ``(start, end)`` intervals where a 1-D boolean mask is true.

    Examples:
        >>> true_runs(np.array([0, 1, 1, 0, 1], dtype=bool))
        [(1, 3), (4, 5)]
    """
    m = np.asarray(mask, dtype=bool).ravel()
    if m.size == 0:
        return []
    padded = np.concatenate([[False], m, [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [(int(s), int(e)) for s, e in zip(edges[::2], edges[1::2], strict=True)]


def longest_run(mask: np.ndarray) -> tuple[int, int]:
    """The longest true run of ``mask`` as ``(start, end)``; ``(0, 0)`` when there is none.

    Examples:
        >>> longest_run(np.array([1, 0, 1, 1, 1, 0], dtype=bool))
        (2, 5)
    """
    runs = true_runs(mask)
    if not runs:
        return (0, 0)
    return max(runs, key=lambda r: (r[1] - r[0], -r[0]))


#: ITU-R BT.601 luma weights of R, G, B
LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def flat2d(x: np.ndarray) -> np.ndarray:
    """A (T, ...) array as (T, D) with ``D`` the product of the per-step shape.

    Unlike ``reshape(len(x), -1)`` this works for a 0-step episode too.

    Examples:
        >>> flat2d(np.zeros((0, 2, 3))).shape, flat2d(np.zeros(4)).shape
        ((0, 6), (4, 1))
    """
    a = np.asarray(x)
    return a.reshape(a.shape[0], int(np.prod(a.shape[1:], dtype=np.int64)))


def to_gray(frames: np.ndarray, *, size: int | None = None) -> np.ndarray:
    """(T, H, W[, C]) uint8 frames -> (T, h, w) float32 luma, block-averaged to ``size``.

    One or two channels (grey, grey + alpha): the first channel is the grey level;
    three or more (RGB, RGBA): the BT.601 luma of the first three. ``size`` (when
    given) is the side of the output; H and W are cropped to a multiple of the block
    so the averaging is exact.

    Examples:
        >>> g = np.full((1, 2, 2, 1), 200, np.uint8)
        >>> float(to_gray(g)[0, 0, 0]), float(to_gray(np.repeat(g, 4, axis=-1))[0, 0, 0])
        (200.0, 200.0)
    """
    f = np.asarray(frames)
    if f.ndim == 4:
        f = f[..., 0].astype(np.float32) if f.shape[-1] < 3 else (
            f[..., :3].astype(np.float32) @ LUMA)
    else:
        f = f.astype(np.float32)
    if size is None:
        return f
    t, h, w = f.shape
    bh, bw = max(1, h // size), max(1, w // size)
    oh, ow = h // bh, w // bw
    f = f[:, : oh * bh, : ow * bw].reshape(t, oh, bh, ow, bw).mean(axis=(2, 4))
    return f.astype(np.float32)


def frame_deltas(gray: np.ndarray) -> np.ndarray:
    """Mean absolute difference between consecutive frames, shape (T - 1,)."""
    if gray.shape[0] < 2:
        return np.zeros(0, dtype=np.float32)
    return np.abs(np.diff(gray, axis=0)).mean(axis=(1, 2))


def step_speed(pos: np.ndarray) -> np.ndarray:
    """Per-step displacement norm of a (T, D) trajectory, shape (T - 1,); NaN-safe (NaN -> 0)."""
    p = np.asarray(pos, dtype=np.float64)
    if p.shape[0] < 2:
        return np.zeros(0)
    with np.errstate(invalid="ignore", over="ignore"):  # inf - inf: NaN, set to 0 below
        d = np.linalg.norm(flat2d(np.diff(p, axis=0)), axis=1)
    return np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)


def sample_indices(length: int, count: int) -> np.ndarray:
    """``count`` evenly spaced step indices over ``[0, length)`` (deterministic).

    Examples:
        >>> sample_indices(10, 4).tolist()
        [0, 3, 6, 9]
    """
    if length <= 0:
        return np.zeros(0, dtype=np.int64)
    return np.round(np.linspace(0, length - 1, min(count, length))).astype(np.int64)


def resample(x: np.ndarray, count: int) -> np.ndarray:
    """Linearly resample a (T, D) series to (count, D) over normalised time."""
    a = flat2d(np.asarray(x, dtype=np.float64))
    if a.shape[0] == 1:
        return np.repeat(a, count, axis=0)
    src = np.linspace(0.0, 1.0, a.shape[0])
    dst = np.linspace(0.0, 1.0, count)
    return np.stack([np.interp(dst, src, a[:, d]) for d in range(a.shape[1])], axis=1)
