"""The write path of a writable :class:`~knonik_torchrl.storages.KnonikStorage`.

``ReplayBuffer.extend(batch)`` hands over collector output as TorchRL produces it
(``[T]`` or ``[N, T]``, split trajectories): :func:`~.episodes.trajectory_chunks` cuts
it into per-trajectory chunks, a :class:`~.staging.StagingArea` stages the steps of
unfinished trajectories (durably, bounded in RAM), and each trajectory that ends is
encoded in a background thread pool and committed as one episode, in the order the
trajectories ended, so ``extend`` never waits for a video encode.

Crash safety: a trajectory's staging file is removed only after its episode is in the
manifest, and the episode records the staging file's ``staging_id``, so a writer that
restarts after a crash commits what ended but was not committed, drops the files of
what was, and commits (or drops, or continues: ``resume_staged``) the open ones.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from knonik_torchrl.errors import KnonikError
from knonik_torchrl.format.encode import check_key_layout, encode_episode
from knonik_torchrl.format.spec import SUPPORTED_DTYPES
from knonik_torchrl.format.staging import StagedTrajectory, StagingArea
from knonik_torchrl.storages.episodes import trajectory_chunks

__all__ = ["CLOSE_POLICIES", "RESUME_POLICIES", "EpisodeIngest"]

#: What ``close()`` does with open trajectories: keep them staged, or commit them.
CLOSE_POLICIES = ("keep", "commit")
#: What a restarted writer does with staged open trajectories.
RESUME_POLICIES = ("commit", "drop", "continue")


def _trajectory_json(key: Any) -> Any:
    return list(key) if isinstance(key, tuple) else key


class EpisodeIngest:
    """Stage, encode and commit the trajectories of a writable dataset.

    Args:
        path: the dataset directory.
        preset: codec preset of new episodes (and of a new dataset).
        schema: ``{key: (dtype name, step shape)}`` of the existing dataset, or ``None``.
        committed_ids: the ``staging_id`` of every committed episode (for recovery).

    Keyword Args:
        staging_bytes: RAM bound of staged steps (see :class:`StagingArea`).
        encode_workers: background encode threads (0: encode in ``extend``).
        on_close: :data:`CLOSE_POLICIES`.
        resume_staged: :data:`RESUME_POLICIES`.
        where: how errors name the storage.
    """

    def __init__(
        self,
        path: str,
        preset: str,
        schema: dict[str, tuple[str, tuple[int, ...]]] | None,
        committed_ids: Callable[[], set[str]],
        *,
        staging_bytes: int = 256 << 20,
        encode_workers: int = 1,
        on_close: str = "keep",
        resume_staged: str = "commit",
        where: str,
    ) -> None:
        for name, value, allowed in (
            ("on_close", on_close, CLOSE_POLICIES),
            ("resume_staged", resume_staged, RESUME_POLICIES),
        ):
            if value not in allowed:
                raise ValueError(f"{where}: {name}={value!r}; expected one of {allowed}.")
        if encode_workers < 0:
            raise ValueError(f"{where}: encode_workers must be >= 0, got {encode_workers}.")
        self.path = path
        self.preset = preset
        self.where = where
        self.on_close = on_close
        self.staging = StagingArea(path, ram_bytes=staging_bytes)
        self.staging.set_schema(schema)
        self._pool = (
            ThreadPoolExecutor(encode_workers, thread_name_prefix="knonik-encode")
            if encode_workers
            else None
        )
        self._lock = threading.Lock()  # the queue, the writer, the error, the counters
        self._queue: deque[tuple[StagedTrajectory, Future[Any]]] = deque()
        self._writer: Any = None
        self._error: BaseException | None = None
        #: episodes committed by this writer (the storage refreshes its view when it moves)
        self.commits = 0
        self._recover(committed_ids, resume_staged)

    # ------------------------------------------------------------- recovery
    def _recover(self, committed_ids: Callable[[], set[str]], resume: str) -> None:
        ended = self.staging.recover()
        superseded = self.staging.superseded  # open, of a key a newer file continues
        if not ended and not self.staging.open and not superseded:
            return
        done = committed_ids()
        for traj in ended + superseded + list(self.staging.open.values()):
            if traj.uuid in done:  # committed before the crash; only the file was left
                if self.staging.open.get(traj.key) is traj:
                    del self.staging.open[traj.key]
                self.staging.discard(traj)
        todo = [t for t in ended if t.uuid not in done]
        superseded = [t for t in superseded if t.uuid not in done]
        if resume == "drop":
            for traj in superseded + self.staging.close_open():
                self.staging.discard(traj)
        else:  # ended as truncated: they cannot be continued
            todo += superseded
            if resume == "commit":
                todo += self.staging.close_open()
        for traj in todo:
            self._submit(traj)
        if self._pool is None:  # encoded inline: a failure is known now
            self.raise_error()

    # --------------------------------------------------------------- writes
    def extend(self, data: Any) -> None:
        """Stage ``data``'s steps; queue every trajectory it ends for encode + commit.

        Raises:
            ValueError / SchemaMismatchError / InvalidEpisodeError: ``data`` cannot be
                stored (nothing of it is staged).
            Exception: the error a background encode or commit raised since the last
                call, raised after ``data`` is staged (a note says so: do not extend it
                again); that trajectory stays staged on disk and a restarted writer
                commits it, while the trajectories after it are committed as usual.
        """
        chunks = trajectory_chunks(data, where=self.where)
        if not chunks:  # every step masked out (split_trajs padding only)
            return
        first = chunks[0][1]
        check_key_layout(list(first), where=self.where)
        for key, value in first.items():
            if value.dtype.name not in SUPPORTED_DTYPES:
                raise TypeError(
                    f"{self.where}: key {key!r} has dtype {value.dtype}, which the format "
                    f"does not store; supported: {', '.join(SUPPORTED_DTYPES)}."
                )
        for _, arrays, _ in chunks:
            self.staging.check(arrays, where=self.where)
        for traj in self.staging.stage(chunks):
            self._submit(traj)
        self.raise_error(staged=True)

    def _submit(self, traj: StagedTrajectory, truncated: bool = False) -> None:
        """Queue ``traj`` for encode + commit (a failure is kept for :meth:`raise_error`)."""
        truncated = truncated or not traj.ended
        future: Future[Any]
        if self._pool is None:
            future = Future()
            try:
                future.set_result(self._encode(traj, truncated))
            except BaseException as exc:  # noqa: BLE001 - handed to the caller below
                future.set_exception(exc)
        else:
            future = self._pool.submit(self._encode, traj, truncated)
        with self._lock:
            self._queue.append((traj, future))
        future.add_done_callback(lambda _: self._commit_ready())

    def _encode(self, traj: StagedTrajectory, truncated: bool) -> Any:
        arrays = self.staging.arrays_of(traj)
        metadata = {"staging_id": traj.uuid, "trajectory": _trajectory_json(traj.key)}
        if truncated:
            metadata["truncated_by_writer"] = True
        return encode_episode(arrays, preset=self.preset, metadata=metadata)

    def _commit_ready(self) -> None:
        """Commit the queue's finished head (in order); called from encode threads.

        A trajectory whose encode or commit fails leaves the queue (its staging file
        stays, for a restarted writer to commit) and its error is kept for the next call
        to raise (the first such error, if several); the ones after it go on.
        """
        with self._lock:
            while self._queue and self._queue[0][1].done():
                traj, future = self._queue.popleft()
                try:
                    encoded = future.result()
                    if self._writer is None:
                        from knonik_torchrl.format import DatasetWriter

                        self._writer = DatasetWriter(self.path, preset=self.preset, append=True)
                    self._writer.add_encoded(encoded)
                except BaseException as exc:  # noqa: BLE001 - raised by the next call
                    exc.add_note(
                        f"{self.where}: raised by the background encode or commit of "
                        f"trajectory {traj.key!r}, which stays staged in {traj.file} (a "
                        "writer opened on the dataset later commits it)"
                    )
                    self._error = self._error or exc
                    continue
                self.staging.discard(traj)
                self.commits += 1

    def raise_error(self, *, staged: bool = False) -> None:
        """Raise (once) the error a background encode or commit hit; ``staged``: from an
        ``extend`` whose batch is staged (a note says so)."""
        with self._lock:
            exc, self._error = self._error, None
        if exc is not None:
            if staged:
                exc.add_note(f"{self.where}: the steps of this extend() call are staged; "
                             "do not extend them again")  # fmt: skip
            if isinstance(exc, KnonikError | OSError | ValueError):
                raise exc
            raise RuntimeError(f"{self.where}: a background episode encode failed") from exc

    # ---------------------------------------------------------- flush, close
    @property
    def pending(self) -> int:
        """Trajectories that ended and wait for their encode or commit."""
        with self._lock:
            return len(self._queue)

    def flush(self, *, commit_open: bool = False) -> None:
        """Wait until every ended trajectory is committed; ``commit_open=True`` also ends
        and commits the open ones (marked ``truncated_by_writer`` in their metadata)."""
        if commit_open:
            for traj in self.staging.close_open():
                self._submit(traj, truncated=True)
        while True:
            with self._lock:
                if not self._queue:
                    break
                future = self._queue[0][1]
            try:
                future.exception()  # wait; the commit happens in its callback
            finally:
                self._commit_ready()
        self.raise_error()

    def close(self) -> None:
        """Flush (committing open trajectories if ``on_close="commit"``), stop the pool."""
        try:
            self.flush(commit_open=self.on_close == "commit")
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None
            if self._writer is not None:
                self._writer.close()
            self.staging.close()

    # -------------------------------------------------------------- figures
    @property
    def staged_nbytes(self) -> int:
        """Staged bytes held in RAM."""
        return self.staging.nbytes

    @property
    def staged_steps(self) -> int:
        """Steps of open (unfinished) trajectories."""
        return self.staging.steps
