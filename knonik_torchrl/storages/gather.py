"""Index normalisation and the batch path: copy windows into preallocated tensors.

TensorDict fancy indexing of ``[B, T]`` uint8 images is several times slower than
copying each window's contiguous slice, so windows that look like windows (one episode,
consecutive steps, edge steps repeated) are copied slice by slice; anything else falls
back to one fancy-index per episode.

Batch outputs come from a :class:`BatchBuffers` pool: an output array is reused once
every tensor made from it is gone, so a steady loop writes into memory that is already
mapped instead of faulting in a fresh 30 MB batch each step.
"""

from __future__ import annotations

import sys
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

__all__ = ["normalize_index", "gather", "BatchBuffers"]


def normalize_index(index: Any, length: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """Flat ``np.int64`` step indices and the output batch shape of ``index``.

    Raises:
        IndexError: an index is out of ``[-length, length)``.
        TypeError: the index is not an int, slice, range, sequence, array or tensor.
    """
    if isinstance(index, tuple):
        if len(index) != 1:
            raise IndexError(
                f"KnonikStorage is one-dimensional (steps); got a {len(index)}-element "
                f"index tuple {index!r}."
            )
        index = index[0]
    if isinstance(index, (int, np.integer)):
        arr = np.asarray([int(index)], dtype=np.int64)
        shape: tuple[int, ...] = ()
    elif isinstance(index, slice):
        arr = np.arange(*index.indices(length), dtype=np.int64)
        shape = (arr.size,)
    elif isinstance(index, range):
        arr = np.asarray(index, dtype=np.int64)
        shape = (arr.size,)
    elif isinstance(index, torch.Tensor):
        if index.dtype == torch.bool:
            index = index.nonzero().squeeze(-1)
        arr = index.detach().to("cpu", torch.int64).numpy()
        shape = tuple(arr.shape)
        arr = arr.reshape(-1)
    elif isinstance(index, (np.ndarray, Sequence)):
        arr = np.asarray(index)
        if arr.dtype == bool:
            arr = np.flatnonzero(arr)
        if arr.size and arr.dtype.kind not in "iu":
            raise TypeError(f"KnonikStorage indices must be integers, got dtype {arr.dtype}.")
        arr = arr.astype(np.int64)
        shape = tuple(arr.shape)
        arr = arr.reshape(-1)
    else:
        raise TypeError(
            f"KnonikStorage cannot be indexed with {type(index).__name__}; use an int, "
            "slice, range, list, numpy array or tensor of step indices."
        )
    if arr.size:
        low, high = int(arr.min()), int(arr.max())
        if low < -length or high >= length:
            bad = low if low < -length else high
            raise IndexError(
                f"step index {bad} is out of range for a KnonikStorage of {length} steps."
            )
        if low < 0:
            arr = np.where(arr < 0, arr + length, arr)
    return arr, shape


def _refs(slots: list[np.ndarray], i: int) -> int:
    return sys.getrefcount(slots[i])


def _probe_free_refs() -> int:
    slots = [np.empty(1)]
    return _refs(slots, 0)


_FREE_REFS = _probe_free_refs()  # references to a pooled array nobody else holds


class BatchBuffers:
    """A pool of batch output arrays, each reused once no tensor made from it is alive.

    ``torch.from_numpy`` keeps a reference to its array for as long as the tensor or any
    view of it lives, so an array whose only references are the pool's is free to
    overwrite. A batch that is still held (the previous step's, a prefetch queue's) is
    never touched: the pool hands out another array, keeping at most ``per_shape`` arrays
    for each ``(key, shape, dtype)`` and allocating unpooled ones beyond that.

    Under a ``max_active_episodes`` cap the storage makes glibc map every large
    allocation afresh (see :func:`~knonik_torchrl.storages.memory.release_freed_memory_to_os`);
    without this pool each batch would then pay a page fault per 4 KiB it writes.

    Args:
        per_shape: arrays kept for each output key and shape (2 covers a loop that holds
            the previous batch while fetching the next).
        max_shapes: distinct ``(key, shape, dtype)`` entries kept (least recently used
            shapes are dropped).
    """

    def __init__(self, per_shape: int = 2, max_shapes: int = 16) -> None:
        if per_shape < 0 or max_shapes < 1:
            raise ValueError(
                f"BatchBuffers: per_shape must be >= 0 and max_shapes >= 1, got "
                f"{per_shape} and {max_shapes}."
            )
        self.per_shape = per_shape
        self.max_shapes = max_shapes
        self._slots: OrderedDict[tuple[Any, ...], list[np.ndarray]] = OrderedDict()
        self._lock = threading.Lock()
        self.reused = 0
        self.allocated = 0

    def take(self, key: str, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
        """An uninitialised ``shape``/``dtype`` array for output ``key``."""
        ident = (key, tuple(shape), np.dtype(dtype).str)
        with self._lock:
            slots = self._slots.get(ident)
            if slots is None:
                slots = self._slots[ident] = []
                while len(self._slots) > self.max_shapes:
                    self._slots.popitem(last=False)
            else:
                self._slots.move_to_end(ident)
            for i in range(len(slots)):
                if _refs(slots, i) == _FREE_REFS:
                    self.reused += 1
                    return slots[i]
            array = np.empty(shape, dtype=dtype)
            self.allocated += 1
            if len(slots) < self.per_shape:
                slots.append(array)
            return array

    def nbytes(self) -> int:
        """Bytes held by the pool's arrays (free or in use)."""
        with self._lock:
            return sum(a.nbytes for slots in self._slots.values() for a in slots)

    def clear(self) -> None:
        """Forget every pooled array (those still in use live on with their tensors)."""
        with self._lock:
            self._slots.clear()


def _window_rows(steps: np.ndarray, episodes: np.ndarray) -> tuple[np.ndarray, ...]:
    """For ``[B, T]`` in-episode steps: which rows are clamped windows, with their layout."""
    width = steps.shape[1]
    lo = steps.min(1)
    hi = steps.max(1)
    front = (steps == lo[:, None]).sum(1) - 1
    expected = np.clip(lo[:, None] - front[:, None] + np.arange(width), lo[:, None], hi[:, None])
    ok = (expected == steps).all(1) & (episodes == episodes[:, :1]).all(1)
    return ok, lo, hi, front


def gather(
    steps: np.ndarray,
    shape: tuple[int, ...],
    episodes: np.ndarray,
    local: np.ndarray,
    arrays: Callable[[int], Mapping[str, np.ndarray]],
    specs: Mapping[str, tuple[tuple[int, ...], np.dtype]],
    buffers: BatchBuffers | None = None,
) -> dict[str, torch.Tensor]:
    """Copy the steps at ``(episodes, local)`` into tensors of batch ``shape``.

    Args:
        steps: flat global step indices (only their count is used; windows are
            recognised from ``episodes`` and ``local``).
        shape: output batch shape (``()`` for a single step).
        episodes: cache episode id of each step (flat).
        local: step inside its episode (flat).
        arrays: ``arrays(episode) -> {key: array [L, ...]}``.
        specs: ``{key: (per-step shape, dtype)}`` of the output.
        buffers: where output arrays come from (``None``: fresh ones every call).
    """
    n = steps.size
    views: dict[str, np.ndarray] = {}
    for key, (step_shape, dtype) in specs.items():
        _torch_dtype(dtype)  # refuse dtypes torch cannot hold before any copying
        full = (n, *step_shape)
        views[key] = (
            np.empty(full, dtype=dtype) if buffers is None else buffers.take(key, full, dtype)
        )
    done = np.zeros(n, dtype=bool)
    if len(shape) == 2 and n:
        rows, width = shape
        ep2 = episodes.reshape(rows, width)
        loc2 = local.reshape(rows, width)
        ok, lo, hi, front = _window_rows(loc2, ep2)
        rows_ok = np.flatnonzero(ok)
        # one pass per key (streaming writes into one output at a time), the windows'
        # layout worked out once: a window is one contiguous slice of its episode, plus
        # the edge step repeated where it is padded
        plan = [
            (arrays(int(e)), base, base + f, base + f + (b - a), base + width, a, b)
            for e, base, f, a, b in zip(
                ep2[rows_ok, 0].tolist(), (rows_ok * width).tolist(), front[rows_ok].tolist(),
                lo[rows_ok].tolist(), (hi[rows_ok] + 1).tolist(), strict=True,
            )
        ]
        for key, view in views.items():
            for source, begin, first, last, end, a, b in plan:
                arr = source[key]
                view[first:last] = arr[a:b]
                if first > begin:
                    view[begin:first] = arr[a]
                if last < end:
                    view[last:end] = arr[b - 1]
        done = np.repeat(ok, width)
    rest = np.flatnonzero(~done)
    if rest.size:
        for episode in np.unique(episodes[rest]):
            sel = rest[episodes[rest] == episode]
            source = arrays(int(episode))
            for key, view in views.items():
                view[sel] = source[key][local[sel]]
    return {
        key: torch.from_numpy(view).reshape(shape + view.shape[1:]) for key, view in views.items()
    }


_DTYPES = {
    np.dtype("uint8"): torch.uint8,
    np.dtype("int8"): torch.int8,
    np.dtype("int16"): torch.int16,
    np.dtype("uint16"): torch.uint16,
    np.dtype("int32"): torch.int32,
    np.dtype("uint32"): torch.uint32,
    np.dtype("int64"): torch.int64,
    np.dtype("float16"): torch.float16,
    np.dtype("float32"): torch.float32,
    np.dtype("float64"): torch.float64,
    np.dtype("bool"): torch.bool,
}


def _torch_dtype(dtype: np.dtype) -> torch.dtype:
    try:
        return _DTYPES[np.dtype(dtype)]
    except KeyError:
        raise TypeError(f"KnonikStorage cannot hold arrays of dtype {dtype} in tensors.") from None
