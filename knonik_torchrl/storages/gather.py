"""Index normalisation and the batch path: copy steps into preallocated tensors.

TensorDict fancy indexing of ``[B, T]`` uint8 images is several times slower than
copying contiguous slices, so :func:`gather` cuts the requested steps into *runs*
(consecutive output rows that read consecutive steps of one episode: a window is one
run, each padded step a run of one) with a few vectorised operations per batch, and
fills each key's output with one ``np.concatenate(..., out=...)`` of the runs' slices.
Nothing else is done per window or per step: the index arithmetic is done once for all
keys, and a batch of 32 windows of 10 steps costs one C call per key. Indices that are no
windows (many short runs, e.g. random single steps) fall back to one fancy-index per
episode and key.

Batch outputs come from a :class:`BatchBuffers` pool: an output array is reused once
every tensor made from it is gone, so a steady loop writes into memory that is already
mapped instead of faulting in a fresh 30 MB batch each step.

On a warm batch the copies are at the numpy copy floor; what remains is Python work,
and after the camera copies have streamed tens of MB through the CPU caches every line
of it runs cold (several times its warm cost). So the copies come last:
:func:`plan_gather` does everything else and hands back the tensors with a ``fill()``,
:func:`batch_tensordict` wraps them without tensordict's per-leaf validation, and a
caller that wraps the read further (the replay buffer, the loader) can queue the copies
until its own work is done (:class:`DeferredCopies`).
"""

from __future__ import annotations

import sys
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

__all__ = [
    "normalize_index",
    "gather",
    "plan_gather",
    "runs",
    "BatchBuffers",
    "DeferredCopies",
    "batch_tensordict",
]


def _dtype_message(dtype: Any) -> str:
    return f"KnonikStorage indices must be integers (or a bool mask), got dtype {dtype}."


def _check_mask(shape: tuple[int, ...], length: int) -> None:
    """A bool mask selects steps: it must be ``(length,)``, as torch indexing requires."""
    if shape != (length,):
        raise IndexError(
            f"a bool mask of shape {list(shape)} does not match the KnonikStorage's shape "
            f"[{length}] ({length} steps): a mask needs one entry per step (1-D, length "
            f"{length}); pass integer step indices to select steps of another shape."
        )


def _out_of_range(bad: int, length: int) -> IndexError:
    return IndexError(f"step index {bad} is out of range for a KnonikStorage of {length} steps.")


def normalize_index(index: Any, length: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """Flat ``np.int64`` step indices and the output batch shape of ``index``.

    Integer arrays and tensors of any shape give that batch shape; a bool mask (numpy or
    torch) must be one-dimensional with one entry per step, as torch indexing requires.

    Raises:
        IndexError: an index is out of ``[-length, length)``, or a bool mask is not of
            shape ``(length,)``.
        TypeError: the index is not an int, slice, range, sequence, array or tensor, or
            its dtype is neither an integer nor bool (floats are never truncated).

    Examples:
        >>> normalize_index(torch.tensor([[1, -1]]), 5)
        (array([1, 4]), (1, 2))
        >>> normalize_index(np.array([True, False, True]), 3)
        (array([0, 2]), (2,))
        >>> normalize_index(torch.tensor([1.7]), 5)
        Traceback (most recent call last):
        ...
        TypeError: KnonikStorage indices must be integers (or a bool mask), got dtype torch.float32.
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
            _check_mask(tuple(index.shape), length)
            index = index.nonzero().squeeze(-1)
        elif index.numel() and (index.is_floating_point() or index.is_complex()):
            raise TypeError(_dtype_message(index.dtype))
        if index.dtype == torch.int64 and index.is_cpu and not index.requires_grad:
            arr = index.numpy()  # a sampler's index: the same view, without conversions
        else:
            arr = index.detach().to("cpu", torch.int64).numpy()
        shape = tuple(arr.shape)
        arr = arr.reshape(-1)
    elif isinstance(index, (np.ndarray, Sequence)):
        arr = np.asarray(index)
        if arr.dtype == bool:
            _check_mask(arr.shape, length)
            arr = np.flatnonzero(arr)
        if arr.size and arr.dtype.kind not in "iu":
            raise TypeError(_dtype_message(arr.dtype))
        if arr.size and arr.dtype.kind == "u" and int(arr.max()) >= length:
            raise _out_of_range(int(arr.max()), length)  # before the cast: 2**64-1 is -1
        arr = arr.astype(np.int64)
        shape = tuple(arr.shape)
        arr = arr.reshape(-1)
    else:
        raise TypeError(
            f"KnonikStorage cannot be indexed with {type(index).__name__}; use an int, "
            "slice, range, list, numpy array or tensor of step indices."
        )
    # one reduction for the usual in-range index: a negative int64 is >= 2**63 as uint64
    if arr.size and int(arr.view(np.uint64).max()) >= length:
        low, high = int(arr.min()), int(arr.max())
        if low < -length or high >= length:
            raise _out_of_range(low if low < -length else high, length)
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


def runs(episodes: np.ndarray, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximal runs of flat steps that read consecutive steps of one episode.

    Args:
        episodes: episode of each step (int64, flat, ids below ``2**31``).
        local: step inside its episode (int64, flat, below ``2**32``).

    Returns:
        ``(starts, lengths)``: the first flat position of each run and its length.

    Examples:
        >>> starts, lengths = runs(np.array([0, 0, 0, 0, 1, 1]), np.array([3, 3, 4, 5, 0, 1]))
        >>> starts.tolist(), lengths.tolist()
        ([0, 1, 4], [1, 3, 2])
    """
    n = episodes.size
    if not n:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    # one int64 per step, in which consecutive steps of one episode differ by exactly 1
    code = episodes.astype(np.int64, copy=False) << 32
    code += local
    cuts = (code[1:] - code[:-1] != 1).nonzero()[0]
    cuts += 1
    edges = np.concatenate(([0], cuts, [n]))
    return edges[:-1], edges[1:] - edges[:-1]


#: Most runs the slice path takes for ``n`` steps: ``max(_MIN_RUNS, n // _STEPS_PER_RUN)``
#: (a window batch has about one run per window); beyond it one fancy index per episode
#: and key is cheaper than a Python view per run.
_MIN_RUNS = 64
_STEPS_PER_RUN = 4


def gather(
    steps: np.ndarray,
    shape: tuple[int, ...],
    episodes: np.ndarray,
    local: np.ndarray,
    arrays: Callable[[int], Mapping[str, np.ndarray]],
    specs: Mapping[str, tuple[tuple[int, ...], np.dtype]],
    buffers: BatchBuffers | None = None,
    *,
    cuts: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, torch.Tensor]:
    """Copy the steps at ``(episodes, local)`` into tensors of batch ``shape``.

    Args:
        steps: flat global step indices (only their count is used; runs are found from
            ``episodes`` and ``local``).
        shape: output batch shape (``()`` for a single step).
        episodes: cache episode id of each step (flat).
        local: step inside its episode (flat).
        arrays: ``arrays(episode) -> {key: array [L, ...]}``.
        specs: ``{key: (per-step shape, dtype)}`` of the output.
        buffers: where output arrays come from (``None``: fresh ones every call).

    Keyword Args:
        cuts: ``runs(episodes, local)`` when the caller has computed it already.

    Examples:
        >>> cache = {7: {"x": np.arange(5.0).reshape(5, 1)}}
        >>> local = np.array([3, 4, 4])  # a window padded at its end
        >>> out = gather(local, (1, 3), np.full(3, 7), local, cache.__getitem__,
        ...              {"x": ((1,), np.dtype("float64"))})
        >>> out["x"].shape, out["x"].flatten().tolist()
        (torch.Size([1, 3, 1]), [3.0, 4.0, 4.0])
    """
    tensors, fill = plan_gather(
        steps, shape, episodes, local, arrays, specs, buffers, cuts=cuts
    )  # fmt: skip
    fill()
    return tensors


def plan_gather(
    steps: np.ndarray,
    shape: tuple[int, ...],
    episodes: np.ndarray,
    local: np.ndarray,
    arrays: Callable[[int], Mapping[str, np.ndarray]],
    specs: Mapping[str, tuple[tuple[int, ...], np.dtype]],
    buffers: BatchBuffers | None = None,
    *,
    cuts: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[dict[str, torch.Tensor], Callable[[], None]]:
    """:func:`gather` in two steps: the output tensors (not yet written) and ``fill()``.

    Everything but the copies happens here (outputs, runs, every key's slices, the
    tensors), so that a caller can also build what wraps the tensors (the batch's
    TensorDict) *before* ``fill()`` streams tens of MB of camera rows through the CPU
    caches: Python work after the copies runs cold (measured: the same views cost 3.5x
    as much built between the copies). The tensors hold their values once ``fill()``
    has returned; it is to be called once. Same arguments as :func:`gather`.

    Examples:
        >>> cache = {0: {"x": np.arange(4.0)}}
        >>> tensors, fill = plan_gather(np.arange(2), (2,), np.zeros(2, np.int64),
        ...                             np.array([2, 3]), cache.__getitem__,
        ...                             {"x": ((), np.dtype("float64"))})
        >>> fill()
        >>> tensors["x"].tolist()
        [2.0, 3.0]
    """
    n = steps.size
    outputs: dict[str, np.ndarray] = {}
    for key, (step_shape, dtype) in specs.items():
        _torch_dtype(dtype)  # refuse dtypes torch cannot hold before any copying
        full = (*shape, *step_shape)
        outputs[key] = (
            np.empty(full, dtype=dtype) if buffers is None else buffers.take(key, full, dtype)
        )
    tensors = {key: torch.from_numpy(out) for key, out in outputs.items()}
    if not n:
        return tensors, _nothing
    starts, lengths = runs(episodes, local) if cuts is None else cuts
    if starts.size > max(_MIN_RUNS, n // _STEPS_PER_RUN):
        return tensors, partial(_fill_by_episode, n, len(shape), episodes, local, arrays, outputs)
    first = local[starts]
    sources = list(map(arrays, episodes[starts].tolist()))
    slices = list(map(slice, first.tolist(), (first + lengths).tolist()))
    # every key's slices first, then the copies, smallest rows first
    jobs = [
        (out.nbytes, out.reshape(n, *out.shape[len(shape):]),  # views: contiguous
         [source[key][cut] for source, cut in zip(sources, slices, strict=True)])
        for key, out in outputs.items()
    ]  # fmt: skip
    jobs.sort(key=lambda job: job[0])
    return tensors, partial(_fill_by_runs, jobs)


def _nothing() -> None:
    return None


def _fill_by_runs(jobs: list[tuple[int, np.ndarray, list[np.ndarray]]]) -> None:
    """One ``np.concatenate`` of the runs' slices per key."""
    for _, flat, parts in jobs:
        np.concatenate(parts, axis=0, out=flat)


def _fill_by_episode(
    n: int,
    batch_dims: int,
    episodes: np.ndarray,
    local: np.ndarray,
    arrays: Callable[[int], Mapping[str, np.ndarray]],
    outputs: Mapping[str, np.ndarray],
) -> None:
    """Indices that are no windows: one fancy index per episode and key."""
    for episode in np.unique(episodes):
        sel = np.flatnonzero(episodes == episode)
        source = arrays(int(episode))
        for key, out in outputs.items():
            out.reshape(n, *out.shape[batch_dims:])[sel] = source[key][local[sel]]


_DTYPES = {
    np.dtype("uint8"): torch.uint8,
    np.dtype("int8"): torch.int8,
    np.dtype("int16"): torch.int16,
    np.dtype("uint16"): torch.uint16,
    np.dtype("int32"): torch.int32,
    np.dtype("uint32"): torch.uint32,
    np.dtype("int64"): torch.int64,
    np.dtype("uint64"): torch.uint64,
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


def batch_tensordict(
    tree: dict[str, Any], batch_size: torch.Size, device: torch.device | None = None
) -> TensorDict:
    """The TensorDict of ``tree`` (nested dicts of tensors), built without validation.

    ``TensorDict(tree, batch_size=...)`` checks every leaf's type, device and leading
    shape; on a warm batch of 32 x 10 windows that is about 0.2 ms of CPU, most of it
    cache misses after the camera copies. The batch path makes every leaf itself (CPU
    tensors whose leading dimensions are ``batch_size``), so tensordict's unchecked
    constructor, the one it uses for results it built itself, gives the same TensorDict:
    nested dicts become TensorDicts of the same batch size and device, no names, unlocked.

    Examples:
        >>> td = batch_tensordict({"obs": {"x": torch.zeros(2, 3)}, "y": torch.ones(2)},
        ...                       torch.Size([2]))
        >>> td.batch_size, td["obs"].batch_size, td["obs", "x"].shape, td.device
        (torch.Size([2]), torch.Size([2]), torch.Size([2, 3]), None)
    """
    return TensorDict._new_unsafe(tree, batch_size=batch_size, device=device)


class DeferredCopies(threading.local):
    """Per thread: whether a batch path copies at once or queues its copies for its caller.

    A caller that wraps a batch read (TorchRL's replay buffer merging the sampler's
    ``info`` into the batch, :class:`~knonik_torchrl.loaders.KnonikLoader` selecting the
    common keys) and can run the copies itself at its end calls :meth:`begin`: its
    wrapping code then runs before the camera copies stream tens of MB through the CPU
    caches instead of after them, cold (measured: 0.1 ms of CPU per warm batch of 32 x
    10 LIBERO windows). The tensors hold their values once every queued copy has been
    called, each once and in order; nothing may read them before.

    Examples:
        >>> deferred, done = DeferredCopies(), []
        >>> deferred.run(lambda: done.append("now"))  # not deferring: copies at once
        >>> copies = deferred.begin()
        >>> deferred.run(lambda: done.append("later"))
        >>> deferred.end()
        >>> done, len(copies)
        (['now'], 1)
        >>> for copy in copies:
        ...     copy()
        >>> done
        ['now', 'later']
    """

    fills: list[Callable[[], None]] | None = None

    def begin(self) -> list[Callable[[], None]]:
        """Queue this thread's copies from now on, in the list returned."""
        self.fills = []
        return self.fills

    def end(self) -> None:
        """Copy at once again (copies queued so far stay in their list)."""
        self.fills = None

    def run(self, fill: Callable[[], None]) -> None:
        """``fill()`` now, or queue it while this thread defers."""
        if self.fills is None:
            fill()
        else:
            self.fills.append(fill)
