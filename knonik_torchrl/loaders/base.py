"""What every loader is: an endless iterable of common-format batches with a position.

The common batch is a TensorDict ``[B, T]`` with ``("obs", "agentview_rgb")`` and
``("obs", "eye_in_hand_rgb")`` uint8 ``[B, T, H, W, 3]``, float32 proprio
``("obs", <key>)``, float32 ``"actions"`` and a bool ``"mask"`` (False on padded steps).

:class:`Loader` is the protocol a trainer relies on; :class:`LoaderBase` is the base of
the library's loaders: a subclass names its ``kind``, converts its raw batches
(:meth:`LoaderBase.to_common`), and saves and restores its own sampling position.
"""

from __future__ import annotations

import numbers
import os
import queue
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

from tensordict import TensorDict, TensorDictBase

from knonik_torchrl.errors import InvalidArgumentError
from knonik_torchrl.loaders.keys import DEFAULT_OBS_KEYS

__all__ = [
    "Loader",
    "LoaderBase",
    "LoaderOptions",
    "check_positive_int",
    "stop_dataloader_workers",
]

_BATCH_UNIT = "windows per batch"
_WINDOW_UNIT = "steps per window"


def check_positive_int(value: Any, name: str, *, where: str, unit: str) -> int:
    """``value`` as an ``int``, when it is an integer >= 1 (a bool is not one).

    The one check of the loaders' sizes (``batch_size``, ``seq_len``, ``num_batches``).

    Args:
        value: what the caller passed.
        name: the argument's name, for the message.

    Keyword Args:
        where: the function or class the argument was given to.
        unit: what one of ``value`` counts (``"windows per batch"``).

    Raises:
        InvalidArgumentError: ``value`` is a bool, not an integer, or < 1 (a
            ``ValueError``: no ``[batch_size, seq_len]`` batch has that shape).

    Examples:
        >>> check_positive_int(4, "batch_size", where="make_loader", unit="windows per batch")
        4
        >>> check_positive_int(0, "batch_size", where="make_loader", unit="windows per batch")
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.InvalidArgumentError: make_loader: batch_size must be an int >= 1 (windows per batch), got 0.
    """  # noqa: E501
    if isinstance(value, numbers.Integral) and not isinstance(value, bool) and int(value) >= 1:
        return int(value)
    raise InvalidArgumentError(f"{where}: {name} must be an int >= 1 ({unit}), got {value!r}.")


@runtime_checkable
class Loader(Protocol):
    """An endless iterable of common-format batches that can save its position.

    ``iter(loader)`` continues where the last batch left off (it restarts nothing);
    ``state_dict()`` / ``load_state_dict()`` save and restore the position in the
    sampling sequence, so a resumed run sees the batches the interrupted one would have
    seen next; ``info`` holds the objects behind the loader (storage, buffer, dataset)
    for inspection; ``close()`` releases workers, caches and scratch files.
    """

    @property
    def kind(self) -> str: ...

    @property
    def info(self) -> Mapping[str, Any]: ...

    def __iter__(self) -> Iterator[TensorDict]: ...

    def close(self) -> None: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


@dataclass(frozen=True)
class LoaderOptions:
    """Every option :func:`~knonik_torchrl.loaders.make_loader` takes; each kind reads its own.

    Attributes:
        batch_size, seq_len: windows per batch and steps per window (ints >= 1, checked
            on construction: a ``ValueError`` names the argument and value).
        obs_keys: observation keys under ``obs/``.
        seed: sampling seed.
        num_workers: ``knonik``: decode threads; ``robomimic-hdf5``: DataLoader workers.
        cache, max_active_episodes, cache_dir, episodes: ``knonik`` storage options.
        cache_limit, tier_limit: ``knonik``: the mmap cache's disk budget and the ram
            cache's compressed tier (bytes or ``"20GB"``).
        scratch_dir: where ``memmap`` writes its files.
        prefetch: ``knonik``/``memmap``/``compressed``: replay-buffer prefetch depth.
        storage_options: ``knonik``: options of a dataset URL's filesystem (``s3://``...).
        without_replacement: ``knonik``: each window once per pass, in a seeded order
            (robomimic's order), instead of uniformly with replacement.
    """

    batch_size: int = 32
    seq_len: int = 10
    obs_keys: Sequence[str] = DEFAULT_OBS_KEYS
    seed: int = 0
    num_workers: int | None = None
    cache: str = "mmap"
    max_active_episodes: int | None = None
    cache_dir: str | os.PathLike[str] | None = None
    episodes: Sequence[int] | None = None
    scratch_dir: str | os.PathLike[str] | None = None
    prefetch: int | None = None
    storage_options: Mapping[str, Any] | None = None
    cache_limit: int | str | None = None
    tier_limit: int | str | None = None
    without_replacement: bool = False

    def __post_init__(self) -> None:
        # every kind samples windows: refuse sizes that give empty or no batches up front
        where = "make_loader"
        check_positive_int(self.batch_size, "batch_size", where=where, unit=_BATCH_UNIT)
        check_positive_int(self.seq_len, "seq_len", where=where, unit=_WINDOW_UNIT)


class LoaderBase(ABC):
    """Base of the library's loaders (implements :class:`Loader`).

    A subclass sets :attr:`kind`, builds itself from :class:`LoaderOptions` in
    :meth:`open`, and implements :meth:`to_common`, :meth:`next_batch`, and the three
    hooks behind the public methods: ``_position`` (the state without ``"kind"``),
    ``_restore`` (its inverse) and ``_release`` (called once, by the first ``close()``).

    Args:
        batch_size, seq_len: windows per batch and steps per window (ints >= 1).
        obs_keys: observation keys under ``obs/``.

    Raises:
        ValueError: ``batch_size`` or ``seq_len`` is not an int >= 1.
    """

    #: The registry name, also saved in :meth:`state_dict`.
    kind: ClassVar[str]
    #: Whether ``knonik train`` offers this kind (a benchmark-only baseline says False).
    for_training: ClassVar[bool] = True

    def __init__(self, *, batch_size: int, seq_len: int, obs_keys: Sequence[str]) -> None:
        where = type(self).__name__
        self.batch_size = check_positive_int(batch_size, "batch_size", where=where,
                                             unit=_BATCH_UNIT)  # fmt: skip
        self.seq_len = check_positive_int(seq_len, "seq_len", where=where, unit=_WINDOW_UNIT)
        self.obs_keys = obs_keys
        self.info: dict[str, Any] = {}
        self._closed = False

    @classmethod
    @abstractmethod
    def open(cls, source: Any, options: LoaderOptions) -> LoaderBase:
        """A loader of this kind over ``source``, with the options this kind reads."""

    @classmethod
    @abstractmethod
    def to_common(
        cls, batch: Any, *, batch_size: int, seq_len: int, obs_keys: Sequence[str]
    ) -> TensorDict:
        """One raw batch of this kind as the common ``[B, T]`` TensorDict."""

    @classmethod
    def _require_tensordict(cls, batch: Any) -> TensorDictBase:
        """``batch`` itself, when it is a TensorDict (what every kind's buffer returns).

        Raises:
            TypeError: it is not.
        """
        if not isinstance(batch, TensorDictBase):
            raise TypeError(
                f"to_common: a {cls.kind!r} batch should be a TensorDict, got "
                f"{type(batch).__name__}."
            )
        return batch

    @abstractmethod
    def next_batch(self) -> TensorDict:
        """The next common-format batch."""

    @abstractmethod
    def _position(self) -> dict[str, Any]:
        """The sampling position (without ``"kind"``)."""

    @abstractmethod
    def _restore(self, state: dict[str, Any]) -> None:
        """Continue from a position made by :meth:`_position`."""

    @abstractmethod
    def _release(self) -> None:
        """Release what the loader holds (workers, caches, scratch files)."""

    def __iter__(self) -> Iterator[TensorDict]:
        while True:
            yield self.next_batch()

    def state_dict(self) -> dict[str, Any]:
        """The sampling position: ``{"kind": ..., ...}``."""
        return {"kind": self.kind, **self._position()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from a position saved by :meth:`state_dict` of the same kind of loader.

        Raises:
            ValueError: the state was saved by another kind of loader.
        """
        if state.get("kind") != self.kind:
            raise ValueError(
                f"load_state_dict: the state was saved by a {state.get('kind')!r} loader, "
                f"this one is {self.kind!r}; restore it with a {state.get('kind')!r} loader."
            )
        self._restore({k: v for k, v in state.items() if k != "kind"})

    def close(self) -> None:
        """Release workers, caches and scratch files; later calls do nothing."""
        if not self._closed:
            self._closed = True
            self._release()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(batch_size={self.batch_size}, seq_len={self.seq_len}, "
            f"obs_keys={tuple(self.obs_keys)})"
        )


#: Longest :func:`stop_dataloader_workers` waits for the batches in flight (seconds).
DRAIN_TIMEOUT_S = 60.0


def stop_dataloader_workers(iterator: Any, *, timeout: float = DRAIN_TIMEOUT_S) -> int:
    """Stop the workers of a multi-process ``DataLoader`` iterator once their batches are in.

    ``_shutdown_workers()`` alone (what ``DataLoader`` does when its iterator goes) tells
    the workers to exit while they may still be sending the batches they prefetched. A
    worker started with ``spawn`` (the start method once ``torchrl`` is imported: it sets
    it for the whole process) then runs interpreter finalisation while its result
    queue's feeder thread still pickles and frees that batch's tensors; finalisation
    ends such a daemon thread with ``pthread_exit`` when it next takes the GIL, and that
    happens inside torch's tensor deallocation (C++), where the forced unwind calls
    ``std::terminate``: the worker prints ``terminate called without an active
    exception``, dies of SIGABRT, and the main process's SIGCHLD handler raises
    ``DataLoader worker (pid ...) is killed by signal: Aborted`` from the call that
    stopped it (``fork`` workers leave through ``os._exit`` and never finalise).

    So this receives, and drops, every batch the workers have in flight first (no new
    index is sent meanwhile), which leaves each feeder thread idle, and only then stops
    the workers. Errors while receiving them (a worker that died) propagate, after the
    workers are stopped.

    Args:
        iterator: what ``iter(dataloader)`` returned; other iterators (a single-process
            one, one already stopped) are left alone.

    Keyword Args:
        timeout: longest wait for the batches in flight (seconds); after it, or when a
            worker has died, the workers are stopped as they are.

    Returns:
        The batches received and dropped.
    """
    shutdown = getattr(iterator, "_shutdown_workers", None)
    if shutdown is None or getattr(iterator, "_shutdown", True):
        return 0
    drained = 0
    try:
        # torch's own bookkeeping (private, pinned torch version): the tasks sent whose
        # results have not been received yet, and the queue they arrive on
        outstanding = int(getattr(iterator, "_tasks_outstanding", 0))
        results = iterator._data_queue
        workers = list(iterator._workers)
        deadline = time.monotonic() + timeout
        while drained < outstanding:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                results.get(timeout=min(left, 1.0))
            except queue.Empty:
                if not all(w.is_alive() for w in workers):
                    break
                continue
            drained += 1
    finally:
        shutdown()
    return drained
