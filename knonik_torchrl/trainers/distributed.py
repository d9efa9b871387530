"""Data-parallel training under ``torchrun``: the process group, DDP, and what rank 0 keeps.

``torchrun --nproc-per-node N $(which knonik) train ...`` starts N processes whose
environment names the job (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``,
``MASTER_PORT``); :func:`init_distributed` joins them in one process group (NCCL on
CUDA, each rank on GPU ``LOCAL_RANK``; gloo on CPU). The trainer then

* wraps the policy's loss in ``DistributedDataParallel`` (:func:`wrap_loss`), so every
  step averages the ranks' gradients and the weights stay identical on every rank;
* lets the Knonik loader split the episodes: ``KnonikWindowSampler`` takes its
  ``rank``/``world_size`` from ``torch.distributed``, a seeded split that is the same
  on every rank, so the ranks' episodes are disjoint (with the default ``mmap`` cache
  every rank of a host shares ``$KNONIK_CACHE_DIR``: an episode is decoded once per
  host); the other loader kinds read every episode, seeded ``seed + rank``
  (:func:`loader_seed`);
* averages the step losses and takes the slowest rank's epoch time, so every rank makes
  the same decisions (last epoch, best checkpoint);
* spreads evaluation rollouts over the ranks (rollout ``k`` on rank ``k mod N``,
  :func:`rollout_share`) and gathers them (:func:`gather_rollouts`);
* has rank 0 alone write the run folder: checkpoints, evaluation records, ``history.jsonl``,
  ``timings.npz`` and ``metrics.json``, which also records ``world_size``, ``backend``
  and ``ranks`` (:func:`distributed_metrics`: each rank's batch-fetch, data-wait and
  step-time summary, gathered with ``torch.distributed``);
* saves every rank's sampler position, RNGs and step timer in the checkpoint's
  ``"distributed"`` entry (:func:`rank_states`, plain data: ``weights_only=True`` reads
  it), which ``--resume`` hands back to each rank (:func:`own_rank_state`).

Outside ``torchrun`` (no such environment, no initialised group) nothing here is used
and a run is exactly the single-process one.
"""

from __future__ import annotations

import io
import os
import socket
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from knonik_torchrl.errors import KnonikError

__all__ = [
    "DISTRIBUTED_METRIC_FIELDS",
    "TORCHRUN_ENV",
    "DistributedContext",
    "distributed_metrics",
    "gather_rollouts",
    "init_distributed",
    "loader_seed",
    "own_rank_state",
    "rank_seed",
    "rank_states",
    "rank_summary",
    "rollout_share",
    "under_torchrun",
    "wrap_loss",
]

#: The environment ``torchrun`` gives every process (``init_method="env://"`` reads it).
TORCHRUN_ENV: tuple[str, ...] = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")

#: Keys a distributed run adds to ``metrics.json`` (a single-process run has none of them).
DISTRIBUTED_METRIC_FIELDS: tuple[str, ...] = ("world_size", "backend", "ranks")

#: What each rank contributes to the checkpoint's ``"distributed"`` entry.
_RANK_STATE_KEYS = ("rank", "loader_state", "rng", "timer")


def under_torchrun(environ: dict[str, str] | None = None) -> bool:
    """True when ``environ`` (default ``os.environ``) names a ``torchrun`` job.

    Examples:
        >>> under_torchrun({"RANK": "0", "WORLD_SIZE": "2", "MASTER_ADDR": "localhost",
        ...                 "MASTER_PORT": "29500"})
        True
        >>> under_torchrun({"RANK": "0"})
        False
    """
    env = os.environ if environ is None else environ
    return all(key in env for key in TORCHRUN_ENV)


@dataclass(frozen=True)
class DistributedContext:
    """This process's place in the job, and the few collectives the trainer needs.

    Args:
        rank / world_size: ``torch.distributed.get_rank()`` / ``get_world_size()``.
        local_rank: the rank on this host (``LOCAL_RANK``; picks the GPU).
        backend: ``"gloo"`` or ``"nccl"``.
        device: where this rank computes.
        owns_group: :func:`init_distributed` created the group (and :meth:`close`
            destroys it); False when the caller had initialised it.
    """

    rank: int
    world_size: int
    local_rank: int
    backend: str
    device: torch.device
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes the run folder."""
        return self.rank == 0

    def all_gather(self, obj: Any) -> list[Any]:
        """``obj`` of every rank, in rank order.

        ``obj`` is plain data, tensors and numpy arrays (:func:`~knonik_torchrl.trainers.
        checkpoint.to_plain`: arrays arrive as tensors); it travels as ``torch.save``
        bytes and is read with ``weights_only=True``, like a checkpoint.
        """
        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, _to_bytes(obj))
        return [_from_bytes(b) for b in out]

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank (other ranks' ``obj`` is ignored); the same
        kinds of objects as :meth:`all_gather`."""
        box = [_to_bytes(obj) if self.is_main else None]
        dist.broadcast_object_list(box, src=0)
        return _from_bytes(box[0])

    def _reduce(self, values: list[float], op: Any) -> list[float]:
        device = self.device if self.backend == "nccl" else torch.device("cpu")
        t = torch.tensor(values, dtype=torch.float64, device=device)
        dist.all_reduce(t, op=op)
        return [float(v) for v in t.cpu()]

    def mean(self, values: list[float]) -> list[float]:
        """The element-wise mean over the ranks of equally long lists."""
        return [v / self.world_size for v in self._reduce(values, dist.ReduceOp.SUM)]

    def max(self, value: float) -> float:
        """The largest ``value`` of any rank."""
        return self._reduce([value], dist.ReduceOp.MAX)[0]

    def close(self) -> None:
        """Destroy the process group if :func:`init_distributed` created it."""
        if self.owns_group and dist.is_initialized():
            dist.destroy_process_group()


def _to_bytes(obj: Any) -> bytes:
    from knonik_torchrl.trainers.checkpoint import to_plain

    buf = io.BytesIO()
    torch.save(to_plain(obj, "distributed object"), buf)
    return buf.getvalue()


def _from_bytes(data: Any) -> Any:
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _rank_device(name: str, local_rank: int) -> torch.device:
    """``"auto"`` / ``"cuda"`` -> ``cuda:LOCAL_RANK`` when CUDA is there; else as named."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", local_rank)
    return device


def init_distributed(device: str = "auto") -> DistributedContext | None:
    """Join the job of ``torchrun``'s environment, or the group already initialised.

    Args:
        device: the run's ``--device``: ``"auto"`` and ``"cuda"`` mean GPU ``LOCAL_RANK``
            (NCCL), ``"cpu"`` means gloo; an explicit ``"cuda:N"`` is used as given.

    Returns:
        The context, or ``None`` outside ``torchrun`` when no group is initialised (a
        single-process run).
    """
    if not dist.is_available():
        return None
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if dist.is_initialized():
        backend = str(dist.get_backend())
        name = device if backend != "nccl" or device != "auto" else "cuda"
        dev = _rank_device(name, local_rank)
        return DistributedContext(
            dist.get_rank(), dist.get_world_size(), local_rank, backend, dev, owns_group=False
        )
    if not under_torchrun():
        return None
    dev = _rank_device(device, local_rank)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    dist.init_process_group(backend, init_method="env://")
    return DistributedContext(
        dist.get_rank(), dist.get_world_size(), local_rank, backend, dev, owns_group=True
    )


class _PolicyLoss(nn.Module):
    """``forward(batch, task) = policy.loss(batch, task)``: what DDP wraps.

    DDP reduces gradients only for a backward that follows its own ``forward``.
    """

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: Any, task: int) -> torch.Tensor:
        return self.policy.loss(batch, task)  # type: ignore[operator]


def wrap_loss(policy: nn.Module, ctx: DistributedContext) -> nn.Module:
    """``policy.loss`` behind ``DistributedDataParallel``: call it as ``loss(batch, task)``.

    The wrapper shares ``policy``'s parameters (an optimizer built on them keeps working);
    building it broadcasts rank 0's weights and buffers to every rank.
    """
    from torch.nn.parallel import DistributedDataParallel

    ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    return DistributedDataParallel(_PolicyLoss(policy), device_ids=ids)


def rank_seed(seed: int, rank: int) -> int:
    """The training RNG seed of ``rank`` (augmentation, dropout): rank 0 keeps ``seed``.

    Examples:
        >>> rank_seed(7, 0)
        7
        >>> rank_seed(7, 1) == rank_seed(7, 1) != rank_seed(7, 2)
        True
    """
    if rank == 0:
        return seed
    return (seed * 1_000_003 + rank) % 2**63


def loader_seed(seed: int, kind: str, ctx: DistributedContext | None) -> int:
    """The loader seed of this rank: ``seed`` for ``knonik`` (its sampler splits the
    episodes with the one seed all ranks share), ``seed + rank`` for kinds that read
    every episode (so ranks draw different windows).

    Examples:
        >>> loader_seed(3, "memmap", None), loader_seed(3, "knonik", None)
        (3, 3)
    """
    if ctx is None or kind == "knonik":
        return seed
    return seed + ctx.rank


def rollout_share(rollouts: int, ctx: DistributedContext | None) -> list[int] | None:
    """The rollout indices this rank runs: ``k`` with ``k mod world_size == rank``
    (``None``: all of them, single process).

    Examples:
        >>> ctx = DistributedContext(1, 3, 1, "gloo", torch.device("cpu"))
        >>> rollout_share(8, ctx), rollout_share(8, None)
        ([1, 4, 7], None)
    """
    if ctx is None:
        return None
    return list(range(ctx.rank, rollouts, ctx.world_size))


def gather_rollouts(ctx: DistributedContext, result: Any) -> Any:
    """Every rank's :class:`~knonik_torchrl.trainers.EvalResult` merged into one, on
    every rank: the rollouts sorted by index (what a single process would have run),
    the slowest rank's wall time, the workers of all ranks."""
    from dataclasses import asdict

    from knonik_torchrl.trainers.evaluate import EvalResult, RolloutResult

    parts = ctx.all_gather(
        {"rollouts": [asdict(r) for r in result.rollouts], "wall_time_s": result.wall_time_s,
         "workers": result.workers}
    )
    rows = [RolloutResult(**r) for part in parts for r in part["rollouts"]]
    return EvalResult(
        task_id=result.task_id,
        rollouts=sorted(rows, key=lambda r: r.index),
        wall_time_s=max(p["wall_time_s"] for p in parts),
        workers=sum(p["workers"] for p in parts),
    )


def rank_summary(
    ctx: DistributedContext, timer: Any, *, batch_size: int, train_time_s: float
) -> dict[str, Any]:
    """This rank's line of ``metrics.json``'s ``ranks``: timings as :meth:`StepTimer.summary`."""
    t = timer.summary()
    steps = len(timer.step_times)
    return {
        "rank": ctx.rank,
        "local_rank": ctx.local_rank,
        "host": socket.gethostname(),
        "device": str(ctx.device),
        "steps": steps,
        "batch_fetch_s": t["batch_fetch_s"],
        "inter_step_gap_s": t["inter_step_gap_s"],
        "step_time_s": t["step_time_s"],
        "data_wait_fraction": t["data_wait_fraction"],
        "stall_count": t["stall_count"],
        "throughput_samples_per_s": steps * batch_size / train_time_s if train_time_s > 0
        else None,
    }


def distributed_metrics(
    ctx: DistributedContext, summary: dict[str, Any], *, gather: bool = True
) -> dict[str, Any]:
    """``world_size``, ``backend`` and ``ranks`` (every rank's :func:`rank_summary`).

    A collective: every rank calls it at the same point. ``gather=False`` (after a
    failure, when the other ranks may not get there) lists this rank only.
    """
    ranks = ctx.all_gather(summary) if gather else [summary]
    return {"world_size": ctx.world_size, "backend": ctx.backend, "ranks": ranks}


def rank_states(ctx: DistributedContext, state: Any) -> dict[str, Any]:
    """The checkpoint's ``"distributed"`` entry: every rank's loader position, RNGs and
    timer (from its :class:`~knonik_torchrl.trainers.TrainState`), in rank order.

    A collective: every rank calls it when a checkpoint is taken.
    """
    mine = {"rank": ctx.rank, "loader_state": state.loader_state, "rng": state.rng,
            "timer": state.timer}
    return {"world_size": ctx.world_size, "backend": ctx.backend, "ranks": ctx.all_gather(mine)}


def own_rank_state(
    ckpt: dict[str, Any], ctx: DistributedContext | None, where: str
) -> dict[str, Any] | None:
    """This rank's entry of ``ckpt["distributed"]`` (``None`` for a single-process run
    resuming a single-process checkpoint).

    Raises:
        KnonikError: the checkpoint was written by a job of another world size (a
            single-process checkpoint counts as world size 1), or its entry is malformed.

    Examples:
        >>> own_rank_state({"trainer": {}}, None, "latest.pt") is None
        True
        >>> own_rank_state({"distributed": {"world_size": 2, "ranks": []}}, None, "latest.pt")
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.KnonikError: latest.pt was written by a job of world_size 2, but this run has world_size 1; resume it with torchrun and 2 processes in all (--nnodes x --nproc-per-node), or start a new run
    """  # noqa: E501
    entry = ckpt.get("distributed")
    saved = int(entry["world_size"]) if isinstance(entry, dict) and "world_size" in entry else 1
    current = 1 if ctx is None else ctx.world_size
    if saved != current:
        raise KnonikError(
            f"{where} was written by a job of world_size {saved}, but this run has "
            f"world_size {current}; resume it with "
            + ("a single process (no torchrun)" if saved == 1 else
               f"torchrun and {saved} processes in all (--nnodes x --nproc-per-node)")
            + ", or start a new run"
        )
    if ctx is None or entry is None:
        return None
    ranks = entry.get("ranks")
    if (not isinstance(ranks, list) or len(ranks) != saved
            or any(not isinstance(r, dict) or set(r) != set(_RANK_STATE_KEYS) for r in ranks)):
        raise KnonikError(
            f"{where}: the 'distributed' entry's 'ranks' must list {saved} dicts with keys "
            f"{list(_RANK_STATE_KEYS)}; it was not written by `knonik train` under torchrun: "
            "resume from RUN_DIR/latest.pt of that run"
        )
    return dict(ranks[ctx.rank])
