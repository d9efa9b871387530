"""KnonikStorage: a TorchRL storage over a Knonik dataset directory.

It is a :class:`~torchrl.data.replay_buffers.TensorStorage` as far as TorchRL can tell
(``get`` returns a TensorDict whose batch shape is the index shape, so the replay buffer
uses the identity collate), but the steps live compressed on disk and are decoded per
episode into an :class:`~knonik_torchrl.storages.cache.EpisodeCache`, whose residency
budget (:class:`~knonik_torchrl.storages.budget.ResidencyBudget`) the storage owns.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data.replay_buffers.checkpointers import StorageCheckpointerBase
from torchrl.data.replay_buffers.storages import Storage

from knonik_torchrl.errors import ReadOnlyDatasetError, SchemaMismatchError, StorageURLError
from knonik_torchrl.format.encode import check_key_layout
from knonik_torchrl.format.io import is_url
from knonik_torchrl.storages.backends import cache_limits, warn_unbounded_mapping
from knonik_torchrl.storages.budget import ResidencyBudget
from knonik_torchrl.storages.cache import EpisodeCache
from knonik_torchrl.storages.episodes import nested_of, select_keys
from knonik_torchrl.storages.gather import (
    BatchBuffers,
    DeferredCopies,
    batch_tensordict,
    normalize_index,
    plan_gather,
    runs,
)
from knonik_torchrl.storages.ingest import EpisodeIngest
from knonik_torchrl.storages.memory import release_freed_memory_to_os
from knonik_torchrl.storages.step_storage import StepStorage
from knonik_torchrl.storages.writable import WritePath

__all__ = ["KnonikStorage", "KnonikStorageCheckpointer"]

_STATE_FILE = "knonik_storage.json"
_STATE_KEYS = ("path", "episodes", "checksums", "keys", "num_steps")
_UNBOUNDED = 2**62


def _check_remote(path: str, options: dict[str, Any] | None, writable: bool) -> dict[str, Any]:
    """The storage options of ``path``; a dataset URL (object store) cannot be writable."""
    if writable and is_url(path) and not path.startswith("file://"):
        raise ReadOnlyDatasetError(
            f"KnonikStorage({path!r}, writable=True): a writable storage stages unfinished "
            "trajectories on the local disk; write to a local dataset and copy it, or "
            "append episodes with DatasetWriter(url, append=True)"
        )
    return dict(options or {})


#: The ``float_dtype`` values: floating torch dtypes numpy also has (the cache casts in numpy).
_FLOAT_DTYPES = (torch.float16, torch.float32, torch.float64)


def _check_float_dtype(float_dtype: Any) -> torch.dtype | None:
    """``float_dtype`` if it is None or one of :data:`_FLOAT_DTYPES` (floats are cast to it).

    Examples:
        >>> _check_float_dtype(torch.float16)
        torch.float16
        >>> _check_float_dtype(torch.int32)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: KnonikStorage: float_dtype=torch.int32 is not a floating dtype ...
    """
    if float_dtype is None or (
        isinstance(float_dtype, torch.dtype) and float_dtype in _FLOAT_DTYPES
    ):
        return float_dtype
    allowed = ", ".join(str(d) for d in _FLOAT_DTYPES)
    raise ValueError(
        f"KnonikStorage: float_dtype={float_dtype!r} is not a floating dtype the storage "
        f"can cast to; pass one of {allowed}, or None to keep the stored float dtypes "
        "(only floating-point arrays are cast)."
    )


def _writer_preset(dataset: Any, preset: str | None, path: str) -> str:
    """The preset a writable storage encodes with: the dataset's own (``preset`` may only
    name it), or ``preset`` (default ``"lossless"``) for a dataset not created yet.

    Raises:
        SchemaMismatchError: ``preset`` names another preset than the dataset's.
    """
    if dataset is None:
        return "lossless" if preset is None else preset
    recorded = str(dataset.preset)
    if preset is not None and preset != recorded:
        raise SchemaMismatchError(
            f"KnonikStorage({path!r}): preset={preset!r}, but the dataset was written with "
            f"preset {recorded!r}; appending would mix presets in one dataset: omit preset= "
            "to keep the dataset's, or write to a new dataset"
        )
    return recorded


def _batch_tree(
    tensors: dict[str, torch.Tensor], episodes: np.ndarray, local: np.ndarray,
    shape: tuple[int, ...],
) -> dict[str, Any]:
    """The batch as nested dicts: ``"obs/x"`` under ``["obs"]["x"]``, plus ``episode`` and
    ``step`` (int64 source indices)."""
    tree: dict[str, Any] = {}
    for key, tensor in tensors.items():
        parts = nested_of(key)
        node = tree
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = tensor
    tree["episode"] = torch.from_numpy(episodes.reshape(shape))
    tree["step"] = torch.from_numpy(local.reshape(shape))
    return tree


def _copy_or_queue(deferred: DeferredCopies | None, fill: Callable[[], None]) -> None:
    """The batch's copies, last: nothing but the return runs after them, cold; or queued
    for the caller while this thread defers them (:meth:`KnonikStorage.defer_copies`)."""
    if deferred is None:
        fill()
    else:
        deferred.run(fill)


def _prefetch_remote(dataset: Any, cache: EpisodeCache, ids: list[int], keys: list[str]) -> None:
    """On an object store, also fetch the compressed bytes of the hinted episodes that are
    neither resident nor decoding (:meth:`~knonik_torchrl.format.Dataset.prefetch`, bounded
    by its ``prefetch_bytes``), so that remote latency is hidden behind decoding."""
    if not getattr(dataset, "remote", False):  # local, none, or an HDF5 episode source
        return
    busy = cache.snapshot()
    skip = {*busy.resident, *busy.in_flight}
    dataset.prefetch([e for e in ids if e not in skip], keys=keys)


def _restore_view(storage: KnonikStorage, state: dict[str, Any]) -> None:
    """Open ``storage`` on the view ``state`` (a :meth:`KnonikStorage.state_dict`) describes.

    The saved key selection is restored whatever ``keys`` the storage was built with (a
    state saved before a writable storage's first write has none: the schema then decides
    them). The state lists its episodes explicitly, so episodes appended to the dataset
    since stay out of the view (a writable storage shows those it commits from now on).

    Raises:
        ValueError: ``state`` is not a state of a ``KnonikStorage``; a saved episode's
            content changed (checksums differ); or the view holds another number of steps
            than saved (e.g. the dataset is gone from a writable storage's path).
        IndexError / KeyError: a saved episode or key is not in the dataset.
    """
    missing = [key for key in _STATE_KEYS if key not in state]
    if missing:
        raise ValueError(
            f"KnonikStorage.load_state_dict: the state lacks {missing}: it is not a "
            "KnonikStorage.state_dict(); pass the state this storage class saved."
        )
    previous = (storage.path, storage.episodes_requested, storage.keys_requested,
                storage.exclude_quarantined, storage._cache_obj)  # fmt: skip
    storage.path = state["path"]
    storage.episodes_requested = [int(e) for e in state["episodes"]]
    saved_keys = list(state["keys"])
    storage.keys_requested = saved_keys if saved_keys or storage.episodes_requested else None
    storage.exclude_quarantined = False  # the saved view is restored exactly
    try:
        storage._open()
        _check_restored(storage, state)
    except BaseException:
        (storage.path, storage.episodes_requested, storage.keys_requested,
         storage.exclude_quarantined, cache) = previous  # fmt: skip
        storage._open()
        storage._cache_obj = cache
        raise
    if previous[-1] is not None:
        previous[-1].close()


def _check_restored(storage: KnonikStorage, state: dict[str, Any]) -> None:
    """The view ``storage`` just opened from ``state`` is the one ``state`` describes."""
    dataset = storage.dataset
    if dataset is not None:
        now = [str(dataset.episode(int(i)).checksum) for i in storage.episode_ids]
        if now != list(state["checksums"]):
            raise ValueError(
                f"{storage.path}: the saved KnonikStorage state names episodes whose "
                "content changed since it was saved (checksums differ); load it with the "
                "dataset it was saved from."
            )
    saved, steps = int(state["num_steps"]), storage._num_steps
    if steps != saved:
        raise ValueError(
            f"{storage.path}: the saved KnonikStorage state describes a view of {saved} "
            f"steps over {len(state['episodes'])} episode(s), but those episodes hold "
            f"{steps} steps here now; load it with the dataset it was saved from."
        )


class KnonikStorageCheckpointer(StorageCheckpointerBase):
    """Saves what identifies a :class:`KnonikStorage` view (the data stays where it is)."""

    def dumps(self, storage: KnonikStorage, path: str | os.PathLike) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / _STATE_FILE).write_text(json.dumps(storage.state_dict(), indent=1))

    def loads(self, storage: KnonikStorage, path: str | os.PathLike) -> None:
        file = Path(path) / _STATE_FILE
        if not file.exists():
            raise FileNotFoundError(
                f"{file}: no KnonikStorage state here; pass the directory given to dumps()."
            )
        storage.load_state_dict(json.loads(file.read_text()))


def _view_record(storage: KnonikStorage) -> dict[str, Any]:
    """What :func:`_check_restored` checks a reopened view against (part of
    :meth:`KnonikStorage.state_dict`, and of a pickled copy): its episodes, their
    checksums and its step count."""
    dataset = storage.dataset
    return {
        "episodes": storage.episode_ids.tolist(),
        "checksums": [] if dataset is None else [
            str(dataset.episode(int(i)).checksum) for i in storage.episode_ids
        ],
        "num_steps": storage._num_steps,  # not len(): no sync with the writer here
    }  # fmt: skip


#: per-process parts of a storage, rebuilt on unpickling (the budget holds its methods)
_UNPICKLED = ("_dataset", "_cache_obj", "_buffers_obj", "_deferred_obj", "_workspace_memo",
              "_budget")  # fmt: skip


def _episode_ids(episodes: Any) -> list[int]:
    """``episodes=`` as a list of ints: integer ids (a bool mask would select episodes 0
    and 1: refused, as floats are).

    Raises:
        TypeError: an entry that is not an integer (names it and the fix).
    """
    values = episodes.tolist() if isinstance(episodes, np.ndarray | torch.Tensor) else episodes
    out = []
    for e in values:
        if isinstance(e, bool | np.bool_) or not isinstance(e, int | np.integer):
            raise TypeError(
                f"KnonikStorage: episodes= takes integer episode ids, got {e!r} "
                f"({type(e).__name__}); for a boolean mask pass np.flatnonzero(mask)"
            )
        out.append(int(e))
    return out


def _pickled_state(storage: KnonikStorage, state: dict[str, Any]) -> dict[str, Any]:
    """A storage's pickled state: a reader (a copy reads; only the original writes) of
    exactly this view, the same episodes, not the dataset's quarantine list or episode
    count when a DataLoader worker unpickles it (a parent sampler's step indices would
    then name other episodes); :func:`_check_restored` checks the copy against it."""
    for name in _UNPICKLED:
        state.pop(name, None)
    state["_ingest"] = None
    state["_copy_of_writer"] = bool(storage.writable)  # named by extend()'s refusal
    state["writable"] = False
    state["episodes_requested"] = storage.episode_ids.tolist()
    state["exclude_quarantined"] = False
    state["_pickled_view"] = _view_record(storage)
    return state


def _open_unpickled(storage: KnonikStorage) -> None:
    """Reopen an unpickled storage; a ``memory://`` dataset another process cannot see
    is named as such, not as a missing manifest."""
    try:
        storage._open()
    except FileNotFoundError:
        if not storage.path.lower().startswith("memory://"):
            raise
        raise StorageURLError(
            f"{storage.path}: a memory:// dataset lives only in the memory of the process "
            f"that wrote it, so a KnonikStorage unpickled in another process (pid "
            f"{os.getpid()}: a DataLoader worker, a spawned job) cannot open it; load in "
            "the writing process (num_workers=0), or write the dataset to a local path "
            "or an object store (s3://...)"
        ) from None


def _cache_suffixes(specs: Mapping[str, Any], keys: Sequence[str], cast: Any) -> dict[str, str]:
    """The mmap entry suffix of each key: ``".float32"`` and such for the float keys
    ``cast`` converts, ``""`` for the others, so their entries (the cameras) are shared
    with storages of another ``float_dtype`` on one ``cache_dir``."""
    name = "" if cast is None else "." + str(cast).replace("torch.", "")
    return {key: name if specs[key][1].kind == "f" else "" for key in keys}


class KnonikStorage(WritePath, StepStorage):
    """TorchRL storage of compressed demonstrations with a capped decoded-episode cache.

    ``len(storage)`` is the number of (visible) steps; ``storage[index]`` is a TensorDict
    of batch shape ``index.shape`` with nested keys mirroring the stored paths
    (``("obs", "agentview_rgb")`` uint8 HWC, ``"actions"``, ...) plus ``"episode"`` and
    ``"step"`` (int64 source indices).

    Args:
        path: the dataset directory (created on the first ``extend`` when
            ``writable=True`` and it does not exist).

    Keyword Args:
        cache: ``"mmap"`` (decoded episodes as memory-mapped files under ``cache_dir``,
            shared by every process on the host, surviving restarts) or ``"ram"``.
        max_active_episodes: at most this many decoded episodes resident (LRU), decodes in
            flight included, and at most this many mean-sized episodes' bytes
            (:attr:`max_active_bytes`; a decode in flight counts its output and its
            decoder's workspace, :meth:`decode_workspace`), so that long episodes count
            for more and memory stays within ``k`` decoded episodes whatever their
            lengths and codecs; ``None``: no cap. Both caps and the rules that keep them
            are :attr:`budget`; :class:`~knonik_torchrl.samplers.KnonikWindowSampler`
            sizes its active pool from it. With a cap, the storage calls
            :func:`~knonik_torchrl.storages.memory.release_freed_memory_to_os` (a
            process-wide glibc setting) when it builds its cache, so that evicted
            episodes leave the RSS.
        cache_dir: mmap cache location (default ``$KNONIK_CACHE_DIR`` or
            ``~/.cache/knonik/decoded``).
        cache_limit: ``"mmap"``: most bytes of decoded entries under ``cache_dir`` (an int
            or ``"20GB"``), least recently used episodes evicted across every process
            sharing it (:mod:`~knonik_torchrl.storages.disk_budget`). ``None``: no limit.
        tier_limit: ``"ram"``: most bytes of a second tier of decoded episodes kept
            zstd-compressed (:mod:`~knonik_torchrl.storages.tier`), from which an evicted
            episode is rebuilt instead of decoded; the cap still counts decoded episodes.
        keys: stored paths (or nested tuples, or prefixes such as ``"obs"``) to load;
            default all.
        num_workers: background decode threads (default: CPU count, at most 8).
        device: device of the returned TensorDicts.
        episodes: dataset episode indices to expose (e.g. from
            :func:`~knonik_torchrl.storages.episodes_where`); default all.
        exclude_quarantined: hide the dataset's quarantined episodes.
        writable: accept ``ReplayBuffer.extend`` of collector output (``[T]`` or
            ``[N, T]`` batches, trajectories split across batches): the steps of
            unfinished trajectories are staged (durably, at most ``staging_bytes`` in
            RAM) and each trajectory is encoded in the background and committed as an
            episode when it ends; committed episodes are sampled at once, staged steps
            never. See :meth:`flush` and :mod:`~knonik_torchrl.storages.ingest`.
        preset: codec preset of a new dataset (``None``, the default: ``"lossless"``);
            appended episodes use the dataset's own preset, and naming another one is
            a :class:`~knonik_torchrl.errors.SchemaMismatchError` (one dataset never
            mixes presets). Read-only storages ignore it.
        staging_bytes: RAM bound of staged steps (they are also on disk, in the
            dataset's ``staging/`` directory).
        encode_workers: background encode threads (0: ``extend`` encodes and commits
            before it returns).
        on_close: ``"keep"`` (default) leaves open trajectories staged for the next
            writer; ``"commit"`` commits them as episodes marked ``truncated_by_writer``.
        resume_staged: what a writable storage does on opening with trajectories a
            previous writer left open: ``"commit"`` (default: commit them as episodes
            marked ``truncated_by_writer``), ``"drop"``, or ``"continue"`` (later steps
            with the same trajectory id, or the same row, continue them: only for a
            source that resumes the same trajectories; a restarted TorchRL collector
            numbers its trajectories from 0 again over fresh resets, which continuing
            would glue onto the old steps).
        float_dtype: floating-point arrays are returned in this dtype (default
            ``torch.float32``; ``torch.float16``/``torch.float64`` too; ``None`` keeps
            the stored dtype; anything else is a ``ValueError``).
        storage_options: options of a dataset URL's filesystem (``s3://``...), as
            :class:`~knonik_torchrl.format.Dataset` takes them (see :func:`_prefetch_remote`).

    Raises:
        EpisodeNotFoundError: ``path`` is not a dataset (and ``writable`` is False).
    """

    supports_conditional_update = False
    _default_checkpointer = KnonikStorageCheckpointer

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        cache: str = "mmap",
        max_active_episodes: int | None = None,
        cache_dir: str | os.PathLike | None = None,
        cache_limit: int | str | None = None,
        tier_limit: int | str | None = None,
        keys: Sequence[str | tuple[str, ...]] | None = None,
        num_workers: int | None = None,
        device: torch.device | str = "cpu",
        episodes: Sequence[int] | None = None,
        exclude_quarantined: bool = True,
        writable: bool = False,
        preset: str | None = None,
        float_dtype: torch.dtype | None = torch.float32,
        checkpointer: StorageCheckpointerBase | None = None,
        staging_bytes: int = 256 << 20,
        encode_workers: int = 1,
        on_close: str = "keep",
        resume_staged: str = "commit",
        storage_options: dict[str, Any] | None = None,
    ) -> None:
        Storage.__init__(self, _UNBOUNDED, checkpointer=checkpointer)
        self.path = os.fspath(path)
        self.storage_options = _check_remote(self.path, storage_options, writable)
        self.cache_mode = cache
        self._max_active_episodes = max_active_episodes
        self.cache_dir = None if cache_dir is None else os.fspath(cache_dir)
        self.cache_limit, self.tier_limit = cache_limits(cache, cache_limit, tier_limit)
        self.keys_requested = (
            None if keys is None else [k if isinstance(k, str) else tuple(k) for k in keys]
        )
        self.num_workers = num_workers
        self.device = torch.device(device)
        self.episodes_requested = None if episodes is None else _episode_ids(episodes)
        self.exclude_quarantined = exclude_quarantined
        self.writable = writable
        self.float_dtype = _check_float_dtype(float_dtype)
        self.initialized = True
        self._storage = None
        self._last_cursor = None
        self.__dict__["_storage_keys"] = None
        self._open()
        #: the preset appended episodes are encoded with; read-only: the source's (an
        #: HDF5 view has none)
        self.preset: str | None = getattr(self._dataset, "preset", None)
        self._ingest: EpisodeIngest | None = None
        self._seen_commits = 0
        if writable:
            self.preset = _writer_preset(self._dataset, preset, self.path)
            self._ingest = EpisodeIngest(
                self.path, self.preset, self._schema_specs(), self._staging_ids,
                staging_bytes=staging_bytes, encode_workers=encode_workers,
                on_close=on_close, resume_staged=resume_staged,
                where=f"KnonikStorage({self.path!r})",
            )  # fmt: skip
            self._sync()

    # -------------------------------------------------------------- opening
    def _open(self) -> None:
        from knonik_torchrl.format import Dataset, is_dataset

        exists = is_dataset(self.path, storage_options=self.storage_options)
        if not exists and (self.writable or self.__dict__.get("_copy_of_writer")):
            self._dataset = None  # nothing committed yet (a writer creates it, a copy waits)
            self._set_view(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), {})
            return
        dataset = Dataset(self.path, storage_options=self.storage_options)
        self._dataset = dataset
        lengths = np.asarray(dataset.episode_lengths, dtype=np.int64)
        if self.episodes_requested is None:
            ids = np.arange(lengths.size, dtype=np.int64)
        else:
            ids = np.asarray(list(dict.fromkeys(self.episodes_requested)), dtype=np.int64)
            bad = ids[(ids < 0) | (ids >= lengths.size)]
            if bad.size:
                raise IndexError(
                    f"{self.path}: episodes={bad[:5].tolist()} are not in the dataset, which "
                    f"holds episodes 0..{lengths.size - 1}."
                )
        if self.exclude_quarantined:
            quarantined = set(getattr(dataset, "quarantined", ()) or ())
            ids = np.asarray([i for i in ids if int(i) not in quarantined], dtype=np.int64)
        schema = {key: spec for key, spec in dataset.schema.items()}
        # A dataset written before key layouts were checked can hold keys this storage
        # would overwrite (episode, step, mask...) or could not nest (obs and obs/rgb).
        check_key_layout(list(schema), where=self.path, error=SchemaMismatchError)
        self._set_view(ids, lengths[ids], schema)

    def _set_view(self, ids: np.ndarray, lengths: np.ndarray, schema: dict[str, Any]) -> None:
        self._ids = ids
        self._ids_are_positions = bool(np.array_equal(ids, np.arange(ids.size)))  # id = position
        self._lengths = lengths
        self._starts = (
            np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
            if lengths.size
            else np.zeros(0, dtype=np.int64)
        )
        self._num_steps = int(lengths.sum())
        self._schema = schema
        self._keys = select_keys(schema, self.keys_requested, where=self.path) if schema else []
        self._specs = {}
        for key in self._keys:
            spec = schema[key]
            dtype = np.dtype(spec.dtype)
            if self.float_dtype is not None and dtype.kind == "f":
                dtype = np.dtype(str(self.float_dtype).replace("torch.", ""))
            self._specs[key] = (tuple(spec.shape), dtype)
        self._step_bytes = sum(
            int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            for shape, dtype in self._specs.values()
        )
        dataset = self.__dict__.get("_dataset")
        self._dataset_lengths = (
            np.asarray(dataset.episode_lengths, dtype=np.int64) if dataset is not None else lengths
        )
        self._cache_obj: EpisodeCache | None = None
        self._workspace_memo: dict[int, int] = {}  # per view: the keys decide it
        self._budget = ResidencyBudget.mean_sized(
            self._max_active_episodes,
            lengths,
            self._step_bytes,
            nbytes=self.episode_nbytes,
            workspace=self.decode_workspace,
        )

    @property
    def cache(self) -> EpisodeCache:
        """The decoded-episode cache (built on first use; not pickled)."""
        cache = self.__dict__.get("_cache_obj")
        if cache is None:
            if self._budget.capped:
                release_freed_memory_to_os()
            warn_unbounded_mapping(self.cache_limit, self._budget.capped,
                                   self._num_steps * self._step_bytes, self.path)
            suffix = _cache_suffixes(self._specs, self._keys, self.float_dtype)
            cache = EpisodeCache(
                self._decode,
                self._token,
                self._keys,
                mode=self.cache_mode,
                budget=self._budget,
                cache_dir=self.cache_dir,
                cache_limit=self.cache_limit,
                tier_limit=self.tier_limit,
                num_workers=self.num_workers,
                transform=self._cast,
                suffix=suffix,
                expect=self._expected,
            )
            self._cache_obj = cache
        return cache

    @property
    def _buffers(self) -> BatchBuffers:
        """Recycled batch outputs (reused once the tensors of an earlier batch are gone)."""
        buffers = self.__dict__.get("_buffers_obj")
        if buffers is None:
            buffers = self.__dict__["_buffers_obj"] = BatchBuffers()
        return buffers

    def _decode(self, episode: int, keys: Sequence[str]) -> dict[str, np.ndarray]:
        assert self._dataset is not None
        return self._dataset.read_episode(episode, keys=list(keys))

    def _token(self, episode: int) -> str:
        assert self._dataset is not None
        return self._dataset.cache_token(episode)

    def _expected(self, episode: int, key: str) -> tuple[np.dtype, tuple[int, ...]]:
        """What the cache must hold for ``key`` of dataset episode ``episode`` (cast dtype,
        full shape): an mmap entry of another dtype or shape is dropped and re-decoded."""
        shape, dtype = self._specs[key]
        return dtype, (int(self._dataset_lengths[int(episode)]), *shape)

    def _cast(self, key: str, array: np.ndarray) -> np.ndarray:
        """``array`` in the returned dtype: only floats are converted (``float_dtype``).

        Raises:
            SchemaMismatchError: a decoded array's dtype is not the schema's (the format
                layer cross-checks headers against the manifest, so this means a bug or a
                custom decoder; data is never cast to another kind).
        """
        dtype = self._specs[key][1]
        if array.dtype == dtype:
            return array
        if array.dtype.kind == "f" and dtype.kind == "f" and self.float_dtype is not None:
            return array.astype(dtype)
        raise SchemaMismatchError(
            f"{self.path}: key {key!r}: decoded dtype {array.dtype} differs from the "
            f"dataset schema's {dtype}; refusing to cast it. Verify the dataset with "
            f"`knonik verify --deep {self.path}`."
        )

    @property
    def step_bytes(self) -> int:
        """Decoded bytes of one step over the loaded keys (in the returned dtypes)."""
        return self._step_bytes

    def episode_nbytes(self, episode: int) -> int:
        """Decoded bytes of dataset episode ``episode`` over the loaded keys."""
        return int(self._dataset_lengths[int(episode)]) * self._step_bytes

    def decode_workspace(self, episode: int) -> int:
        """Bytes a decode of dataset episode ``episode`` holds besides its output (a bound).

        From the manifest (blob sizes and codec chains): see
        :meth:`knonik_torchrl.format.Dataset.decode_workspace`.
        """
        episode = int(episode)
        work = self._workspace_memo.get(episode)
        if work is None:
            assert self._dataset is not None
            work = int(self._dataset.decode_workspace(episode, self._keys))
            self._workspace_memo[episode] = work
        return work

    @property
    def budget(self) -> ResidencyBudget:
        """The cache's residency budget: caps, sizes and the admission and eviction rules.

        ``max_active_episodes`` episodes and as many mean-sized decoded episodes' bytes
        (:meth:`ResidencyBudget.mean_sized` over the visible episodes; rebuilt when the
        view changes). The sampler sizes its active pool from it.
        """
        return self._budget

    @property
    def max_active_episodes(self) -> int | None:
        """The cache's count cap (``budget.capacity``); ``None``: no cap."""
        return self._budget.capacity

    @property
    def max_active_bytes(self) -> int | None:
        """The cache's byte cap (``budget.capacity_bytes``): ``max_active_episodes``
        mean-sized decoded episodes, the mean over the visible episodes; ``None``
        without a cap (or episodes)."""
        return self._budget.capacity_bytes

    @property
    def dataset(self) -> Any:
        """The underlying :class:`~knonik_torchrl.format.Dataset` (None before any write)."""
        return self._dataset

    # ------------------------------------------------ the sampler's interface
    @property
    def episode_lengths(self) -> np.ndarray:
        """Lengths of the visible episodes, ``np.int64 [N]``."""
        self._sync()
        return self._lengths

    @property
    def episode_ids(self) -> np.ndarray:
        """Dataset index of each visible episode, ``np.int64 [N]``."""
        return self._ids

    @property
    def episode_starts(self) -> np.ndarray:
        """First step (in this storage's numbering) of each visible episode."""
        return self._starts

    def prefetch(self, episode_ids: Sequence[int]) -> None:
        """Hint: decode these visible episodes next, in the background (priority order)."""
        if len(self._ids):
            ids = [int(self._ids[int(e)]) for e in episode_ids]
            self.cache.prefetch(ids)
            _prefetch_remote(self._dataset, self.cache, ids, self._keys)

    @property
    def keys(self) -> list[str]:
        """The stored paths this storage loads."""
        return list(self._keys)

    # ---------------------------------------------------------------- reads
    def __len__(self) -> int:
        self._sync()
        return self._num_steps

    def get(self, index: Any) -> TensorDict:
        """The steps at ``index``: a TensorDict of batch shape ``index.shape``."""
        self._sync()
        steps, shape = normalize_index(index, self._num_steps)
        visible = self._starts.searchsorted(steps, "right") - 1
        local = steps - self._starts[visible]
        episodes = visible if self._ids_are_positions else self._ids[visible]
        cuts = runs(episodes, local)
        wanted = sorted(set(episodes[cuts[0]].tolist()))  # np.unique(episodes), from the runs
        loaded = self.cache.get_many(wanted) if wanted else {}
        tensors, fill = plan_gather(steps, shape, episodes, local, loaded.__getitem__,
                                    self._specs, self._buffers, cuts=cuts)  # fmt: skip
        out = batch_tensordict(_batch_tree(tensors, episodes, local, shape), torch.Size(shape))
        if self.device.type != "cpu":
            fill()
            return out.to(self.device, non_blocking=True)
        _copy_or_queue(self.__dict__.get("_deferred_obj"), fill)
        return out

    def defer_copies(self) -> list[Callable[[], None]]:
        """Until :meth:`end_deferred_copies`, this thread's :meth:`get` calls return their
        TensorDicts before copying into them and queue the copies in the list returned
        (:class:`~knonik_torchrl.storages.gather.DeferredCopies`; CPU storages only)."""
        deferred = self.__dict__.get("_deferred_obj")
        if deferred is None:
            deferred = self.__dict__["_deferred_obj"] = DeferredCopies()
        return deferred.begin()

    def end_deferred_copies(self) -> None:
        """Back to copying inside :meth:`get` in this thread (queued copies stay queued)."""
        deferred = self.__dict__.get("_deferred_obj")
        if deferred is not None:
            deferred.end()

    # ---------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        self._sync()
        view = _view_record(self)
        return {
            "path": self.path if is_url(self.path) else os.path.abspath(self.path),
            "episodes": view["episodes"],
            "checksums": view["checksums"],
            "keys": list(self._keys),
            "num_steps": view["num_steps"],
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore the saved view: the dataset at ``path``, its episodes (by index and
        checksum, in order) and its keys, without re-applying quarantine. A dataset grown
        by appends since is accepted and the appended episodes stay hidden (a sampler state
        saved beside it still fits). A changed episode or step count (``ValueError``), a
        missing episode or key (``IndexError``/``KeyError``) is refused, and the storage
        then keeps its view. See :func:`_restore_view`."""
        _restore_view(self, state_dict)
        self._bump_mutation_revision()

    def __getstate__(self) -> dict[str, Any]:
        return _pickled_state(self, Storage.__getstate__(self))

    def __setstate__(self, state: dict[str, Any]) -> None:
        view = state.pop("_pickled_view", None)
        Storage.__setstate__(self, state)
        _open_unpickled(self)
        if view is not None:
            _check_restored(self, view)

    def close(self) -> None:
        """Commit what ended (and, with ``on_close="commit"``, what is open), stop the
        encode, decode and fetch threads and drop the decoded episodes."""
        ingest, self._ingest = self.__dict__.get("_ingest"), None
        if ingest is not None:
            self._writer_closed = True  # named by a later extend()'s refusal
            ingest.close()
            self._ingest = ingest
            self._sync()
            self._ingest = None
        if self._cache_obj is not None:
            self._cache_obj.close()
            self._cache_obj = None
        close = getattr(self.__dict__.get("_dataset"), "close", None)
        if close is not None:  # a Dataset's prefetch threads and the bytes they fetched
            close()
        self.__dict__.pop("_buffers_obj", None)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(path={self.path!r}, episodes={len(self._ids)}, "
            f"steps={self._num_steps}, cache={self.cache_mode!r}, "
            f"max_active_episodes={self.max_active_episodes}, keys={len(self._keys)}, "
            f"writable={self.writable})"
        )
