"""Where :func:`~knonik_torchrl.envs.convert.convert` encodes: a local pool or a Ray cluster.

Both engines take the same jobs and yield their results **in job order**, whatever order
they finish in, so the driver commits episode ``i`` as episode ``i`` of the dataset and
the output is the same bytes with either engine and any number of workers.

* ``local``: this process (``workers=1``) or a spawned ``multiprocessing`` pool.
* ``ray``: one Ray task per job (``num_cpus=1``; a task whose worker dies is retried).
  ``ray.init()`` starts a local instance of ``workers`` CPUs when no address is given
  (and shuts it down afterwards); with an address (``"auto"``, ``"ray://host:10001"``,
  ``"host:6379"``) it joins that cluster, whose nodes must have ``knonik-torchrl``
  installed and read the source at the same path (a shared file system). A Ray instance
  already initialised in this process is used as it is. At most two jobs per cluster
  CPU are in flight or waiting to be committed, so the driver holds a bounded number
  of encoded episodes.

Ray is optional (``pip install 'knonik-torchrl[distributed]'``): :func:`require_ray`
names the fix when it is missing.
"""

from __future__ import annotations

import multiprocessing as mp
import socket
from collections.abc import Callable, Generator, Sequence
from typing import Any, TypeVar

from knonik_torchrl.errors import ClusterUnavailableError, DependencyUnavailableError

#: Seconds a ``--ray-address HOST:PORT`` may take to accept a connection.
_CONNECT_TIMEOUT_S = 5.0

__all__ = ["ENGINES", "check_engine", "require_ray", "run_in_order"]

#: The conversion engines, the default first.
ENGINES: tuple[str, ...] = ("local", "ray")

J = TypeVar("J")
R = TypeVar("R")


def require_ray() -> Any:
    """The ``ray`` module.

    Raises:
        DependencyUnavailableError: Ray is not installed; the message says how to get it.
    """
    try:
        import ray
    except ImportError as exc:
        raise DependencyUnavailableError(
            f"--engine ray needs Ray, which is not installed here ({exc}); install the "
            "'distributed' extra: pip install 'knonik-torchrl[distributed]' (or pip install "
            "'ray>=2.9'), or convert with --engine local"
        ) from None
    return ray


def check_engine(engine: str, ray_address: str | None = None) -> None:
    """Refuse an engine that cannot run here, before anything is written.

    Raises:
        ValueError: an unknown engine, or ``ray_address`` with ``engine="local"``.
        DependencyUnavailableError: ``engine="ray"`` without Ray installed.

    Examples:
        >>> check_engine("local")
        >>> check_engine("spark")
        Traceback (most recent call last):
        ...
        ValueError: unknown engine 'spark'; expected one of ['local', 'ray']
    """
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; expected one of {list(ENGINES)}")
    if ray_address is not None and engine != "ray":
        raise ValueError(
            f"ray_address={ray_address!r} applies only with engine='ray' (--engine ray); "
            "drop it or pass --engine ray"
        )
    if engine == "ray":
        require_ray()
        if ray_address is not None:
            _check_reachable(ray_address)


def _check_reachable(address: str) -> None:
    """Refuse at once a ``HOST:PORT`` (or ``ray://HOST:PORT``) nothing listens on: Ray
    itself retries such an address for ever.

    Raises:
        ClusterUnavailableError: the connection is refused or times out (names the fix).
    """
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():  # "auto", "local", a bare host: Ray resolves it
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=_CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ClusterUnavailableError(
            f"--ray-address {address!r}: nothing answers at {host}:{port} ({exc}); start the "
            "cluster there (ray start --head), pass its address, or drop --ray-address to "
            "start a local Ray instance"
        ) from None


def _join_ray(ray: Any, address: str) -> None:
    """``ray.init(address=address)``, its failures as library errors."""
    try:
        ray.init(address=address)
    except ConnectionError as exc:
        raise ClusterUnavailableError(
            f"--ray-address {address!r}: {exc}; start a cluster (ray start --head) or drop "
            "--ray-address to start a local Ray instance"
        ) from None
    except ValueError as exc:
        if "ray[client]" not in str(exc):
            raise
        raise DependencyUnavailableError(
            f"--ray-address {address!r}: a ray:// address needs Ray's client: pip install "
            "'ray[client]'"
        ) from None


def run_in_order(
    fn: Callable[[J], R],
    jobs: Sequence[J],
    *,
    engine: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
) -> Generator[R, None, None]:
    """``fn(job)`` of every job, yielded in the order of ``jobs``.

    ``fn`` and the jobs must be picklable (``fn`` a module-level function). Close the
    iterator (or exhaust it) to release the pool or the Ray tasks still running.

    Args:
        fn: the work of one job.
        jobs: the jobs.

    Keyword Args:
        engine: ``"local"`` or ``"ray"``.
        workers: local processes, or the CPUs of a Ray instance started here.
        ray_address: the Ray cluster to join (``None``: a local instance); ``ray`` only.

    Raises:
        ValueError: an unknown engine, or ``ray_address`` with ``engine="local"``.
        DependencyUnavailableError: ``engine="ray"`` without Ray installed.

    Examples:
        >>> list(run_in_order(abs, [-2, 1, -3]))
        [2, 1, 3]
    """
    check_engine(engine, ray_address)
    if engine == "local":
        return _local(fn, jobs, workers)
    return _ray(fn, jobs, workers, ray_address)


def _local(fn: Callable[[J], R], jobs: Sequence[J], workers: int) -> Generator[R, None, None]:
    if workers <= 1 or len(jobs) <= 1:
        yield from map(fn, jobs)
        return
    pool = mp.get_context("spawn").Pool(workers)
    try:
        yield from pool.imap(fn, jobs, chunksize=1)
        pool.close()
        pool.join()
    finally:
        pool.terminate()


def _ray(
    fn: Callable[[J], R], jobs: Sequence[J], workers: int, address: str | None
) -> Generator[R, None, None]:
    ray = require_ray()
    started = not ray.is_initialized()
    if started and address is None:
        ray.init(num_cpus=max(1, workers), include_dashboard=False)
    elif started and address is not None:
        _join_ray(ray, address)
    pending: dict[Any, int] = {}
    try:
        task = ray.remote(num_cpus=1, max_retries=3)(fn)
        window = max(2, 2 * int(ray.cluster_resources().get("CPU", workers)))
        finished: dict[int, R] = {}
        submitted = 0
        for index in range(len(jobs)):
            while index not in finished:
                while submitted < len(jobs) and len(pending) + len(finished) < window:
                    pending[task.remote(jobs[submitted])] = submitted
                    submitted += 1
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    finished[pending.pop(ref)] = _get(ray, ref)
            yield finished.pop(index)
    finally:
        # Abandoned tasks (an error, an interrupt, the caller stopped iterating) are not
        # cancelled: ``ray.cancel`` of a task that is finishing races with its reply and
        # aborts the driver on a RAY_CHECK ("Tried to complete task that was not
        # pending", ray-project/ray#54798; seen with Ray 2.61). An instance started here
        # goes down with its workers; on one joined or already running, the at most
        # ``window`` tasks in flight run to their end and their results are dropped
        # with ``pending`` (the driver commits episodes, so nothing is written twice).
        pending.clear()
        if started:
            ray.shutdown()


def _get(ray: Any, ref: Any) -> Any:
    """``ray.get(ref)``; a task's :class:`~knonik_torchrl.errors.KnonikError` (bad data,
    named by file and key) is raised as itself, as the local engine raises it."""
    from knonik_torchrl.errors import KnonikError

    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        if isinstance(exc.cause, KnonikError):
            raise exc.cause from None
        raise
