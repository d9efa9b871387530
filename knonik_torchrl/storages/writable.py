"""The write path of :class:`~knonik_torchrl.storages.KnonikStorage` (a mixin).

Everything ``ReplayBuffer.extend`` reaches: :meth:`WritePath.set` hands collector output
to the storage's :class:`~knonik_torchrl.storages.ingest.EpisodeIngest`, and
:meth:`WritePath._sync` shows the episodes it committed in the background (the read
methods call it first). The host class provides the view: ``_open()``, ``_dataset``,
``_dataset_lengths``, ``_schema``, ``_keys``, ``_cache_obj``, ``_budget``,
``episodes_requested``, ``path`` and TorchRL's ``_set_last_cursor`` /
``_bump_mutation_revision``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from tensordict import TensorDict

from knonik_torchrl.errors import ReadOnlyDatasetError
from knonik_torchrl.storages.ingest import EpisodeIngest

__all__ = ["WritePath"]


class WritePath:
    """``set``/``flush``/staging figures of a writable storage over a dataset view."""

    _ingest: EpisodeIngest | None
    _seen_commits: int
    path: str
    _dataset: Any
    _dataset_lengths: Any
    _schema: dict[str, Any]
    _keys: list[str]
    _cache_obj: Any
    _budget: Any
    episodes_requested: list[int] | None
    _open: Callable[[], None]
    _set_last_cursor: Callable[[Any], None]
    _bump_mutation_revision: Callable[[], None]

    def _schema_specs(self) -> dict[str, tuple[str, tuple[int, ...]]] | None:
        if self._dataset is None or not self._schema:
            return None
        return {k: (str(v.dtype), tuple(v.shape)) for k, v in self._schema.items()}

    def _staging_ids(self) -> set[str]:
        if self._dataset is None:
            return set()
        self._dataset.refresh()
        episodes = (self._dataset.episode(i) for i in range(len(self._dataset)))
        return {str(e.metadata.get("staging_id")) for e in episodes}

    def _sync(self) -> None:
        """Show the episodes the background writer committed since the last call."""
        ingest = self.__dict__.get("_ingest")
        if ingest is None or ingest.commits == self._seen_commits:
            return
        self._seen_commits = ingest.commits
        before = len(self._dataset_lengths) if self._dataset is not None else 0
        old_cache = self._cache_obj
        self._open_grown(before)
        if old_cache is not None and old_cache.keys == self._keys:
            self._cache_obj = old_cache  # decoded episodes stay valid: the data is append-only
            old_cache.budget = self._budget  # the mean length moved
        self._bump_mutation_revision()

    def _open_grown(self, before: int) -> None:
        if self.episodes_requested is None:
            self._open()
            return
        from knonik_torchrl.format import Dataset

        now = len(Dataset(self.path))
        self.episodes_requested = self.episodes_requested + list(range(before, now))
        self._open()

    # --------------------------------------------------------------- writes
    def set(self, cursor: Any, data: Any, *, set_cursor: bool = True) -> None:
        """Stage collector output; commit each trajectory it ends (``ReplayBuffer.extend``).

        ``data`` is ``[T]`` or ``[N, T]`` steps; a ``[]`` TensorDict (``ReplayBuffer.add``
        of one step) is ``data.unsqueeze(0)``: one step of the stream ``[T]`` batches
        continue, so steps added one by one form the episode one ``extend`` would.

        Background decodes finish first; an error one of them raised (a corrupt episode
        hinted for prefetch, say) is raised here, before anything is written. Episodes
        are committed in the background: ``len(storage)`` and the sampler see each one
        as soon as it is committed; :meth:`flush` waits for them.

        Raises:
            ReadOnlyDatasetError: the storage is not writable, or ``set_cursor=False``.
            TypeError: ``data`` is not a TensorDict.
            ValueError: ``data`` is not ``[]``/``[T]``/``[N, T]`` steps with done flags
                or ids.
        """
        where = f"KnonikStorage({self.path!r})"
        if self._ingest is None:
            n = len(data) if hasattr(data, "__len__") else 1
            if self.__dict__.get("_copy_of_writer"):
                raise ReadOnlyDatasetError(
                    f"{where} is a copy, in process {os.getpid()}, of a writable storage "
                    f"(pickled: a DataLoader or collector worker, e.g. MultiSyncCollector("
                    f"..., replay_buffer=rb)), so it cannot store {n} new step(s): only the "
                    "storage that opened the dataset writes. Extend the buffer in that "
                    "process: iterate the collector there and call rb.extend(batch) (leave "
                    "out replay_buffer=)."
                )
            if self.__dict__.get("_writer_closed"):
                raise ReadOnlyDatasetError(
                    f"{where} was closed, so it cannot store {n} new step(s); open a new "
                    "KnonikStorage(path, writable=True) to append more episodes."
                )
            raise ReadOnlyDatasetError(
                f"{where} is read-only: it cannot store {n} new step(s). Open it with "
                "KnonikStorage(path, writable=True) to append episodes."
            )
        if not set_cursor:
            raise ReadOnlyDatasetError(
                f"{where} is append-only: stored steps cannot be overwritten in place. "
                "Append new steps with ReplayBuffer.extend instead."
            )
        if not isinstance(data, TensorDict) and not hasattr(data, "batch_size"):
            raise TypeError(
                f"{where}: extend() takes a TensorDict of steps, got {type(data).__name__}."
            )
        if not data.batch_size:  # ReplayBuffer.add(step): one step, as TorchRL's storages
            data = data.unsqueeze(0)
        if self._cache_obj is not None:
            self._cache_obj.wait()
        self._ingest.extend(data)
        self._sync()
        if set_cursor:
            self._set_last_cursor(cursor)

    def flush(self, *, commit_open: bool = False) -> None:
        """Wait until every ended trajectory is committed (and visible here).

        ``commit_open=True`` also commits the open trajectories, as episodes marked
        ``truncated_by_writer``; by default they stay staged.
        """
        if self._ingest is not None:
            self._ingest.flush(commit_open=commit_open)
            self._sync()

    @property
    def staged_steps(self) -> int:
        """Steps of unfinished trajectories (staged, not sampled)."""
        return 0 if self._ingest is None else self._ingest.staged_steps

    @property
    def staged_nbytes(self) -> int:
        """RAM held by staged steps (at most ``staging_bytes``)."""
        return 0 if self._ingest is None else self._ingest.staged_nbytes

    def _empty(self) -> None:
        raise ReadOnlyDatasetError(
            f"KnonikStorage({self.path!r}) cannot be emptied: its episodes live in the "
            "dataset directory; open another dataset instead."
        )
