"""The offline BC trainer: one policy, one task, one loader, and where the wall time goes.

LIBERO's recipe: AdamW (lr 1e-4, betas 0.9/0.999, weight decay 1e-4), cosine
annealing over the epochs down to 1e-5 (per epoch, :func:`cosine_lr`), gradient clipping
at 100, batch 32 of 10-step windows, augmentation on. Every step is timed
(:class:`~knonik_torchrl.metrics.StepTimer`) and a 2 Hz hardware monitor runs
alongside; ``RUN_DIR`` receives ``metrics.json``, ``timings.npz``, ``hardware.jsonl``,
``history.jsonl`` and the ``best.pt`` / ``latest.pt`` checkpoints. Under ``torchrun`` the
run is one DDP job (:mod:`knonik_torchrl.trainers.distributed`): rank 0 writes the folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import random
import time
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from knonik_torchrl.errors import KnonikError
from knonik_torchrl.metrics import HardwareMonitor, StepTimer
from knonik_torchrl.policies import BCTransformerPolicy, PolicyConfig, get_policy_config
from knonik_torchrl.trainers.checkpoint import (
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from knonik_torchrl.trainers.data import (
    InstructionWarning,
    TrainData,
    open_training_data,
    policy_keys,
)
from knonik_torchrl.trainers.distributed import (
    DistributedContext,
    distributed_metrics,
    gather_rollouts,
    init_distributed,
    loader_seed,
    own_rank_state,
    rank_seed,
    rank_states,
    rank_summary,
    rollout_share,
    wrap_loss,
)
from knonik_torchrl.trainers.report import build_metrics
from knonik_torchrl.trainers.schema import fit_policy_config, source_schema
from knonik_torchrl.trainers.state import TrainState

__all__ = ["TrainConfig", "Trainer", "TrainState", "cosine_lr", "train"]


@dataclass
class TrainConfig:
    """Everything one training run depends on (stored in every checkpoint).

    Args:
        data: dataset path (Knonik dataset or LIBERO HDF5 file/folder).
        task: LIBERO task id (its episodes are trained on; its env is evaluated).
        out: run directory.
        policy: policy config name (``"paper"``, ``"cpu-small"``).
        policy_overrides: :class:`~knonik_torchrl.policies.PolicyConfig` fields to change.
        language: ``"learned"`` task embedding or ``"minilm"`` sentence embedding.
        seed: seeds torch, numpy, python and the sampler.
        loader: ``"knonik"``, ``"robomimic-hdf5"`` or ``"memmap"``.
        loader_kwargs: extra loader options (cache mode, ``max_active_episodes``, ...).
        num_workers: loader worker processes.
        epochs / batch_size / seq_len: LIBERO: 50 / 32 / 10.
        steps_per_epoch: batches per epoch (default: one pass of the loader; without
            replacement, the sampler's epoch of full batches: ``epoch_batches``).
        lr, betas, weight_decay, eta_min, grad_clip: LIBERO's optimizer and schedule.
        eval_every: evaluate every N epochs (0: never; the last epoch is evaluated when
            N > 0); ``eval_rollouts`` rollouts with ``eval_workers`` simulators,
            ``eval_max_steps`` steps each.
        max_train_time_s: stop after the epoch during which this much training time passed.
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``...
        num_threads: torch intra-op threads during the run (``None``: torch's default).
            On a shared, oversubscribed CPU, 1 thread can be several times faster.
        hourly_rate: price of the machine per hour, for the cost estimate.
        resume: checkpoint to continue from (``latest.pt`` of an earlier run).
        progress: progress bars.
    """

    data: str | None = None
    task: int = 0
    out: str = "runs/train"
    policy: str = "cpu-small"
    policy_overrides: dict[str, Any] = field(default_factory=dict)
    language: str = "learned"
    seed: int = 0
    loader: str = "knonik"
    loader_kwargs: dict[str, Any] = field(default_factory=dict)
    num_workers: int | None = None
    epochs: int = 50
    batch_size: int = 32
    seq_len: int = 10
    steps_per_epoch: int | None = None
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-4
    eta_min: float = 1e-5
    grad_clip: float = 100.0
    eval_every: int = 0
    eval_rollouts: int = 20
    eval_workers: int = 1
    eval_max_steps: int = 280
    suite: str = "libero_object"
    max_train_time_s: float | None = None
    device: str = "auto"
    num_threads: int | None = None
    hourly_rate: float = 2.0
    resume: str | None = None
    progress: bool = True

    def to_dict(self) -> dict[str, Any]:
        """The config as plain data (``metrics.json``, checkpoints): storage options keep
        only values known not to be secrets (credentials are never written)."""
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        options = d["loader_kwargs"].get("storage_options")
        if options is not None:
            d["loader_kwargs"]["storage_options"] = redact_storage_options(options)
        return d


#: storage option names whose values are kept in written configs (no credentials)
_PUBLIC_OPTIONS = frozenset({"endpoint_url", "anon", "region", "region_name", "use_ssl",
                             "requester_pays", "client_kwargs", "config_kwargs", "project",
                             "account_name", "connect_timeout", "read_timeout", "retries",
                             "max_attempts", "mode", "signature_version", "addressing_style",
                             "s3"})


def redact_storage_options(options: Any) -> Any:
    """``options`` with every value not named in a known non-secret option replaced by
    ``"<redacted>"`` (nested mappings: the same rule).

    Examples:
        >>> redact_storage_options({"endpoint_url": "http://s3", "key": "AK", "secret": "S",
        ...                         "client_kwargs": {"region_name": "eu", "token": "T"}})
        {'endpoint_url': 'http://s3', 'key': '<redacted>', 'secret': '<redacted>', 'client_kwargs': {'region_name': 'eu', 'token': '<redacted>'}}
    """  # noqa: E501
    if not isinstance(options, Mapping):
        return "<redacted>"
    return {k: (redact_storage_options(v) if isinstance(v, Mapping) and k in _PUBLIC_OPTIONS
                else v if k in _PUBLIC_OPTIONS else "<redacted>")
            for k, v in options.items()}  # fmt: skip


def cosine_lr(epoch: int, epochs: int, base: float, eta_min: float) -> float:
    """LIBERO's schedule, ``CosineAnnealingLR(T_max=epochs, eta_min)`` stepped per epoch.

    In closed form, so a resumed (or extended) run follows the curve of its ``epochs``.

    Examples:
        >>> cosine_lr(0, 50, 1e-4, 1e-5)
        0.0001
        >>> round(cosine_lr(25, 50, 1e-4, 1e-5), 10)
        5.5e-05
    """
    t = max(1, epochs)
    return eta_min + (base - eta_min) * (1 + math.cos(math.pi * epoch / t)) / 2


def _device(name: str) -> torch.device:
    """The device ``name`` names, when this machine has it.

    Raises:
        KnonikError: not a device name, or a device this build or machine lacks.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise KnonikError(f"device {name!r} is not a torch device ({exc}); use 'auto', "
                          "'cpu', 'cuda' or 'cuda:N'") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0 or (device.index or 0) >= count:
            have = "no CUDA device" if count == 0 else f"CUDA devices 0..{count - 1}"
            raise KnonikError(
                f"device {name!r} is not available: this machine (torch {torch.__version__}) "
                f"has {have}; pass --device cpu or --device auto"
            )
    elif device.type not in ("cpu", "meta") and not hasattr(torch, device.type):
        raise KnonikError(f"device {name!r} is not available here; pass --device cpu or auto")
    return device


def _task_instruction(task: int, suite: str) -> str | None:
    try:
        from knonik_torchrl.envs import task_info

        return str(task_info(task, suite=suite)["language_instruction"])
    except Exception:
        return None


def _refuse_changed(
    saved: PolicyConfig, asked: PolicyConfig, fields: Mapping[str, Any], *, where: str
) -> None:
    """Refuse a resume whose policy fields ``fields`` differ from the checkpoint's.

    Raises:
        KnonikError: names each differing field with the checkpoint's and the run's value.
    """
    have, want = saved.to_dict(), PolicyConfig.from_dict(asked.to_dict()).to_dict()
    changed = [k for k in fields if k in have and have[k] != want.get(k)]
    if changed:
        diffs = "; ".join(f"{k}: checkpoint {have[k]!r}, this run {want.get(k)!r}" for k in changed)
        raise KnonikError(
            f"--resume {where!r}: the checkpoint's policy differs from this run's in "
            f"{changed} ({diffs}); resume with the checkpoint's values, or start a new run "
            "(another --out) to train the changed policy"
        )


def _check_task(config: TrainConfig, pcfg: PolicyConfig) -> None:
    """The task id indexes the policy's task table; when evaluating, the policy must be one
    LIBERO's rollouts can run (:func:`~knonik_torchrl.trainers.evaluate.check_evaluable`).

    Raises:
        KnonikError: ``task`` is outside ``0..num_tasks-1``.
        InvalidArgumentError: evaluating, the actions are not LIBERO's, or the suite or
            task id is not LIBERO's.
        SchemaMismatchError: evaluating, the policy reads observations LIBERO's env lacks.
    """
    task = config.task
    if not 0 <= task < pcfg.num_tasks:
        raise KnonikError(
            f"--task {task} is not a task of the policy, whose task table holds tasks "
            f"0..{pcfg.num_tasks - 1}; pass --task 0..{pcfg.num_tasks - 1} (or a larger "
            f"--policy-set num_tasks=N)"
        )
    if config.eval_every > 0 and config.eval_rollouts > 0:  # before any training
        from knonik_torchrl.trainers.evaluate import check_evaluable

        # what Trainer.evaluate's rollouts need: LIBERO's actions and observation keys, a
        # task of the suite (without LIBERO installed, evaluation says so itself)
        check_evaluable(pcfg, task, suite=config.suite, policy_task=task, where="--eval-every")


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class _Batches:
    """An endless iterator over a loader that restarts finite loaders (epoch-style)."""

    def __init__(self, loader: Any) -> None:
        self.loader = loader
        self._it: Iterator[Any] | None = None

    def __next__(self) -> Any:
        # Loaders draw from torch's global RNG (a DataLoader seeds its workers from it on
        # every new iterator); fork it so the training stream (augmentation, dropout) is the
        # same whichever loader feeds the run.
        with torch.random.fork_rng(devices=[]):
            if self._it is None:
                self._it = iter(self.loader)
            try:
                return next(self._it)
            except StopIteration:
                self._it = iter(self.loader)
                return next(self._it)


def _write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as strict JSON: NaN and infinities (empty statistics) become null."""
    from knonik_torchrl.format.io import write_atomic

    text = json.dumps(_finite(obj), indent=2, default=_json_default, allow_nan=False)
    write_atomic(str(path), text.encode())


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (numpy's too) replaced by ``None``.

    Examples:
        >>> _finite({"mean": float("nan"), "n": [1.0, float("inf")], "x": np.float64(2)})
        {'mean': None, 'n': [1.0, None], 'x': 2.0}
    """
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def train(config: TrainConfig, *, data: TrainData | None = None) -> dict[str, Any]:
    """Train a BC-Transformer on one task and write ``RUN_DIR/metrics.json``.

    ``train(config, data=data)`` is ``Trainer(config, data=data).run()``.

    Args:
        config: the run.

    Keyword Args:
        data: a ready :class:`TrainData` (e.g. a custom or synthetic loader); by default
            ``config.data`` is opened with ``config.loader``.

    Returns:
        The metrics dict written to ``metrics.json``.
    """
    return Trainer(config, data=data).run()


def epoch_length(cfg: TrainConfig, data: TrainData, dist: Any) -> int:
    """Batches per epoch: ``steps_per_epoch``, else the loader's pass (its ``len``, or its
    ``epoch_batches`` without replacement), else one pass over the windows."""
    if cfg.steps_per_epoch is not None:
        return int(cfg.steps_per_epoch)
    if hasattr(data.loader, "__len__"):
        return len(data.loader)  # type: ignore[arg-type]
    epoch = getattr(data.loader, "epoch_batches", None)
    if epoch is not None:  # without replacement: the sampler's epoch, never past it
        return int(epoch)
    if data.windows:  # one pass over the windows, shared by the ranks of a job
        ranks = 1 if dist is None else dist.world_size
        return math.ceil(data.windows / (cfg.batch_size * ranks))
    raise ValueError("cannot tell the epoch length of this loader: set steps_per_epoch")


def _open_history(out: Path, history: list[dict[str, Any]]) -> Any:
    """``out/history.jsonl`` holding the run's epochs so far (a resume's checkpoint), open
    to append: a fresh run into an old RUN_DIR, or a crash between an epoch's line and its
    checkpoint, left other or repeated epochs in it."""
    from knonik_torchrl.format.io import write_atomic

    path = out / "history.jsonl"
    write_atomic(str(path), "".join(json.dumps(r) + "\n" for r in history).encode())
    return open(path, "a")  # noqa: SIM115


class Trainer:
    """One training run of a :class:`TrainConfig`.

    :meth:`run` calls :meth:`setup` (seeds, policy, data, optimizer, and a resumed
    checkpoint), then :meth:`run_epoch` for every remaining epoch (which calls
    :meth:`evaluate` and :meth:`checkpoint`), then writes the final :meth:`metrics`.
    Everything a resumed run continues from is :attr:`state`, a :class:`TrainState`
    saved whole as each checkpoint's ``"trainer"`` entry; the policy and optimizer are
    saved beside it. A ``Trainer`` runs once.

    Under ``torchrun`` (or in a process whose ``torch.distributed`` group is already
    initialised) the run is one data-parallel job: :meth:`run` joins the group, the loss
    goes through ``DistributedDataParallel``, every collective point (epoch end,
    evaluation, checkpoint, metrics) is reached by every rank, and only rank 0 writes
    ``RUN_DIR`` (see :mod:`knonik_torchrl.trainers.distributed`).

    Args:
        config: the run.

    Keyword Args:
        data: a ready :class:`TrainData`; by default ``config.data`` is opened with
            ``config.loader`` (and closed when the run ends).
        dist: the job's :class:`DistributedContext`; by default :meth:`run` builds it
            from ``torchrun``'s environment (``None`` outside it: one process).
    """

    policy_config: PolicyConfig
    policy: BCTransformerPolicy
    optimizer: torch.optim.Optimizer
    data: TrainData
    timer: StepTimer
    monitor: HardwareMonitor
    steps_per_epoch: int

    def __init__(
        self,
        config: TrainConfig,
        *,
        data: TrainData | None = None,
        dist: DistributedContext | None = None,
    ) -> None:
        self.config = config
        self.out = Path(config.out)
        self.dist = dist
        self.device = dist.device if dist is not None else _device(config.device)
        self.state = TrainState()
        self._given_data = data
        self._instructions: list[str] = []
        self._known_instruction = False
        self._wall_t0 = 0.0
        self._wall_before = 0.0  # wall time of the epochs a resumed checkpoint holds

    @property
    def is_main(self) -> bool:
        """True on the process that writes ``RUN_DIR`` (rank 0, or the only one)."""
        return self.dist is None or self.dist.is_main

    def run(self) -> dict[str, Any]:
        """Set up, train the remaining epochs, and return the final ``metrics.json``."""
        if self.dist is None:
            self.dist = init_distributed(self.config.device)
            if self.dist is not None:
                self.device = self.dist.device
        created = self.is_main and not self.out.exists()
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        threads_before = torch.get_num_threads()
        if self.config.num_threads:
            torch.set_num_threads(self.config.num_threads)
        try:
            try:
                self.setup()
            except BaseException:
                if created:  # a refused run leaves no empty RUN_DIR behind
                    with contextlib.suppress(OSError):
                        self.out.rmdir()
                raise
            completed = False
            try:
                for epoch in range(self.state.next_epoch, self.config.epochs):
                    if self.run_epoch(epoch):
                        break
                completed = True
            finally:
                result = self._finish(completed=completed)
            return result
        finally:
            torch.set_num_threads(threads_before)
            if self.dist is not None:
                self.dist.close()

    # -- setup ---------------------------------------------------------------------------

    def setup(self) -> None:
        """Seed, build the policy, open the data, build the optimizer, restore ``resume``.

        The order is part of the contract: the initial weights, the loader's seeding and
        the training RNG stream depend on it.
        """
        cfg = self.config
        _seed_all(cfg.seed)
        ckpt = self._load_resume()
        self.policy_config = self._policy_config(ckpt)
        self._wall_t0 = time.perf_counter()
        self.policy = self._build_policy()
        if self.dist is not None:  # ranks draw their own augmentation (rank 0: as alone)
            _seed_all(rank_seed(cfg.seed, self.dist.rank))
        # Time to first batch counts from opening the data.
        self.timer = StepTimer(sync=torch.cuda.synchronize if self.device.type == "cuda" else None)
        self.timer.start()
        self.data = self._open_data()
        self._use_data_instruction()
        self.optimizer = torch.optim.AdamW(
            self.policy.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay
        )
        self.steps_per_epoch = epoch_length(cfg, self.data, self.dist)
        if ckpt is not None:
            self._restore(ckpt, str(cfg.resume))
        # DDP after the restore: building it broadcasts rank 0's (restored) weights.
        self._loss = self.policy.loss if self.dist is None else wrap_loss(self.policy, self.dist)
        log = self.out / "hardware.jsonl" if self.is_main else None
        self.monitor = HardwareMonitor(hz=2.0, log_path=log).start()
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
        self._batches = _Batches(self.data.loader)
        self._history_file = _open_history(self.out, self.state.history) if self.is_main else None

    def _load_resume(self) -> dict[str, Any] | None:
        """The ``resume`` checkpoint; in a job rank 0 reads it and hands it to every rank
        (a path only rank 0's host may hold), or its error."""
        resume = self.config.resume
        if self.dist is None:
            return load_checkpoint(resume) if resume else None
        got: dict[str, Any] | None = None
        failed: KnonikError | None = None
        if resume and self.dist.is_main:
            try:
                got = load_checkpoint(resume)
            except KnonikError as exc:
                failed = exc
        sent = self.dist.broadcast({"checkpoint": got, "error": str(failed) if failed else None})
        if failed is not None:
            raise failed
        if sent["error"] is not None:
            raise KnonikError(f"rank 0 could not resume: {sent['error']}")
        return got if self.dist.is_main else sent["checkpoint"]

    def _policy_config(self, ckpt: dict[str, Any] | None) -> PolicyConfig:
        """The config's policy (its overrides checked even on resume), else the checkpoint's.

        Either is checked against the data's schema (:func:`fit_policy_config`: keys
        present, dims equal; proprio dims without a value and an ``action_dim`` the run
        does not set come from the data), and the task id against the policy's task table.
        """
        cfg = self.config
        asked = {"language": cfg.language, "seq_len": cfg.seq_len, **cfg.policy_overrides}
        schema = None
        if self._given_data is None and cfg.data is not None:
            schema = source_schema(cfg.loader, cfg.data, task=cfg.task, suite=cfg.suite,
                                   storage_options=cfg.loader_kwargs.get("storage_options"))
        pcfg = fit_policy_config(get_policy_config(cfg.policy).replace(**asked), schema,
                                 given=set(cfg.policy_overrides))
        if ckpt is not None:
            saved = PolicyConfig.from_dict(ckpt["policy_config"])
            was = ckpt.get("train_config", {}).get("policy", cfg.policy)
            if was != cfg.policy:  # the checkpoint's architecture would be trained instead
                raise KnonikError(
                    f"--resume {str(cfg.resume)!r}: the checkpoint was trained with --config "
                    f"{was}, not {cfg.policy}; resume with --config {was}, or start a new "
                    "run (another --out) to train the other configuration"
                )
            _refuse_changed(saved, pcfg, asked, where=str(cfg.resume))
            pcfg = fit_policy_config(saved, schema, given=set(saved.to_dict()))
        _check_task(cfg, pcfg)
        return pcfg

    def _build_policy(self) -> BCTransformerPolicy:
        cfg, pcfg = self.config, self.policy_config
        self._instructions = [""] * pcfg.num_tasks
        known = _task_instruction(cfg.task, cfg.suite)
        self._known_instruction = bool(known)
        if known and 0 <= cfg.task < pcfg.num_tasks:
            self._instructions[cfg.task] = known
        # Reseed: looking the instruction up may import the simulator, which draws from the
        # global RNGs the first time only; the initial weights must not depend on that.
        _seed_all(cfg.seed)
        instructions = self._instructions if known else None
        return BCTransformerPolicy(pcfg, instructions=instructions).to(self.device)

    def _open_data(self) -> TrainData:
        cfg = self.config
        if self._given_data is not None:
            return self._given_data
        if cfg.data is None:
            raise ValueError("TrainConfig.data is None: pass a dataset path or data=TrainData(...)")
        return open_training_data(
            cfg.loader, cfg.data, task=cfg.task, batch_size=cfg.batch_size,
            seq_len=cfg.seq_len, seed=loader_seed(cfg.seed, cfg.loader, self.dist),
            obs_keys=policy_keys(self.policy_config),
            num_workers=cfg.num_workers, suite=cfg.suite, **cfg.loader_kwargs,
        )

    def _use_data_instruction(self) -> None:
        """Prefer the data's instruction (its episodes' metadata) to the task's LIBERO one.

        Without one in the data the LIBERO lookup stands; where both exist and differ an
        :class:`InstructionWarning` names them.
        """
        task, found = self.config.task, self.data.instruction
        if not found or not 0 <= task < self.policy_config.num_tasks:
            return
        known = self._instructions[task] if self._known_instruction else None
        if known == found:
            return
        if known:
            warnings.warn(
                f"task {task} of {self.config.suite!r} is {known!r} in LIBERO, but the "
                f"episodes of {self.data.path!r} carry language_instruction {found!r}; "
                "training on the data's",
                InstructionWarning,
                stacklevel=2,
            )
        self._instructions[task] = found
        self.policy.instructions = self._instructions
        self.policy.task_embedding.set_instructions(self._instructions)

    def _restore(self, ckpt: dict[str, Any], where: str) -> None:
        """Continue from ``ckpt``: weights, optimizer, records, timer, loader, RNGs last."""
        if "trainer" not in ckpt:
            raise KnonikError(
                f"{where!r} has no 'trainer' entry: it holds a policy only; resume from "
                "RUN_DIR/latest.pt written by `knonik train`"
            )
        self.state = TrainState.from_dict(ckpt["trainer"], where=repr(where))
        own = own_rank_state(ckpt, self.dist, repr(where))
        if own is not None:  # this rank's position, RNGs and timer
            self.state.loader_state, self.state.rng = own["loader_state"], own["rng"]
            self.state.timer = own["timer"]
        self.policy.load_state_dict(ckpt["policy"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.timer.load_state_dict(self.state.timer)
        if self.state.history:  # the run's wall time goes on from its last kept epoch
            self._wall_before = float(self.state.history[-1].get("wall_time_s", 0.0))
        self.data.load_state_dict(self.state.loader_state)
        set_rng_state(self.state.rng)

    # -- epochs --------------------------------------------------------------------------

    def run_epoch(self, epoch: int) -> bool:
        """Train epoch ``epoch`` (0-based), evaluate if due, checkpoint, write metrics.

        Returns:
            ``True`` when this was the last epoch (``config.epochs`` reached, or
            ``config.max_train_time_s`` spent).
        """
        cfg, st = self.config, self.state
        losses, epoch_time = self._train_steps(epoch)
        if self.dist is not None:  # the same records, hence decisions, on every rank
            losses, epoch_time = self.dist.mean(losses), self.dist.max(epoch_time)
        bad = [i for i, v in enumerate(losses) if not math.isfinite(v)]
        if bad:  # before any checkpoint: latest.pt stays the last good epoch
            raise KnonikError(
                f"epoch {epoch + 1}: the loss is {losses[bad[0]]} from step {bad[0] + 1} of "
                f"{len(losses)} on: a batch holds non-finite values (`knonik score` flags "
                "nan_values; quarantine those episodes) or the optimiser diverged (a lower "
                "--lr); nothing of this epoch was saved"
            )
        st.epoch = epoch
        st.step_losses.extend(losses)
        st.train_time_s += epoch_time
        rec: dict[str, Any] = {
            "epoch": epoch + 1, "loss": float(np.mean(losses)),
            "lr": self.optimizer.param_groups[0]["lr"], "epoch_time_s": epoch_time,
            "train_time_s": st.train_time_s, "wall_time_s": self._wall_time(),
            "steps": len(losses),
        }
        last = epoch + 1 == cfg.epochs or (
            cfg.max_train_time_s is not None and st.train_time_s >= cfg.max_train_time_s
        )
        if cfg.eval_every > 0 and cfg.eval_rollouts > 0 and (
            (epoch + 1) % cfg.eval_every == 0 or last
        ):
            ev = self.evaluate()
            rec["success_rate"] = ev["success_rate"]
            rec["wilson95"] = ev["wilson95"]
        st.history.append(rec)
        self._log(rec, epoch_time)
        self.checkpoint("latest.pt")
        if not st.evals and last:
            self.checkpoint("best.pt")  # without evaluation the latest is the best we know
        metrics = self.metrics(final=False)
        if self.is_main:
            _write_json(self.out / "metrics.json", metrics)
        self.timer.exclude_until_now()  # the next epoch's first fetch still counts
        return last

    def _train_steps(self, epoch: int) -> tuple[list[float], float]:
        """Run one epoch's steps at the epoch's cosine lr: ``(losses, seconds)``."""
        from tqdm.auto import tqdm

        cfg = self.config
        self.policy.train()
        for group in self.optimizer.param_groups:
            group["lr"] = cosine_lr(epoch, cfg.epochs, cfg.lr, cfg.eta_min)
        t0 = time.perf_counter()
        losses: list[float] = []
        bar = tqdm(
            range(self.steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}",
            disable=not (cfg.progress and self.is_main), leave=False,
        )
        for _ in bar:
            value = self._step()
            losses.append(value)
            bar.set_postfix(loss=f"{value:.3f}")
        bar.close()
        return losses, time.perf_counter() - t0

    def _step(self) -> float:
        """One timed fetch and one timed optimizer step; the step's loss."""
        cfg = self.config
        with self.timer.fetch():
            batch: TensorDictBase = next(self._batches)
            batch = batch.to(self.device, non_blocking=True)
        if self.state.time_to_first_batch_s is None:
            self.state.time_to_first_batch_s = self.timer.time_to_first_batch
        with self.timer.step():
            loss = self._loss(batch, cfg.task)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip)
            self.optimizer.step()
            return float(loss.detach())

    def _wall_time(self) -> float:
        """Wall time of the run: this process's, after the epochs a resume continues
        (so wall time and cost add up over the run's processes)."""
        return self._wall_before + time.perf_counter() - self._wall_t0

    def _log(self, rec: dict[str, Any], epoch_time: float) -> None:
        from tqdm.auto import tqdm

        if self._history_file is None:  # not rank 0
            return
        cfg, train_time = self.config, self.state.train_time_s
        msg = (f"epoch {rec['epoch']}/{cfg.epochs}: loss {rec['loss']:.4f}, "
               f"{epoch_time:.0f} s, training {train_time / 60:.1f} min")
        if "success_rate" in rec:
            msg += f", success {100 * rec['success_rate']:.0f}%"
        tqdm.write(msg)
        self._history_file.write(json.dumps(rec) + "\n")
        self._history_file.flush()

    # -- evaluation, checkpoints, metrics ------------------------------------------------

    def evaluate(self) -> dict[str, Any]:
        """Roll the policy out in LIBERO; record it, and save ``best.pt`` on a new best.

        Returns:
            The evaluation record appended to ``state.evals``.
        """
        from knonik_torchrl.trainers.evaluate import evaluate

        cfg, st = self.config, self.state
        res = evaluate(
            self.policy, cfg.task, rollouts=cfg.eval_rollouts, workers=cfg.eval_workers,
            seed=cfg.seed, max_steps=cfg.eval_max_steps, suite=cfg.suite,
            policy_task=cfg.task, progress=cfg.progress and self.is_main,
            indices=rollout_share(cfg.eval_rollouts, self.dist),
        )
        if self.dist is not None:  # every rank ran its share; all of them see the whole
            res = gather_rollouts(self.dist, res)
        ev = res.to_dict()
        ev["epoch"] = st.epoch + 1
        ev["train_time_s"] = st.train_time_s
        st.evals.append(ev)
        if ev["success_rate"] > st.best_success:
            st.best_success = ev["success_rate"]
            self.checkpoint("best.pt")
        return ev

    def checkpoint(self, name: str) -> Path:
        """Write ``RUN_DIR/name``: policy, config, optimizer and the whole :attr:`state`.

        The timer, loader and RNG snapshots in :attr:`state` are taken now (the RNGs
        last, after everything that could draw from them). In a job every rank takes
        its snapshots and rank 0 writes them all in the ``"distributed"`` entry.
        """
        st = self.state
        st.timer = self.timer.state_dict()
        st.loader_state = self.data.state_dict()
        st.rng = rng_state()
        extra = {} if self.dist is None else {"distributed": rank_states(self.dist, st)}
        if not self.is_main:
            return self.out / name
        return save_checkpoint(
            self.out / name, self.policy,
            train_config=self.config.to_dict(),
            optimizer=self.optimizer.state_dict(),
            trainer=st.to_dict(),
            **extra,
        )

    def metrics(self, *, final: bool, gather: bool = True) -> dict[str, Any]:
        """The ``metrics.json`` dict of the run so far (``complete`` is ``final``).

        In a job it adds ``world_size``, ``backend`` and ``ranks`` (every rank's timings,
        gathered: a collective unless ``gather=False``).
        """
        st = self.state
        metrics = build_metrics(
            config=self.config, policy_config=self.policy_config, data=self.data,
            device=self.device, timer=self.timer, monitor=self.monitor, history=st.history,
            evals=st.evals, step_losses=st.step_losses, train_time_s=st.train_time_s,
            wall_time_s=self._wall_time(),
            time_to_first_batch_s=st.time_to_first_batch_s, final=final,
        )
        if self.dist is not None:
            mine = rank_summary(self.dist, self.timer, batch_size=self.config.batch_size,
                                train_time_s=st.train_time_s)
            metrics.update(distributed_metrics(self.dist, mine, gather=gather))
        return metrics

    def _finish(self, *, completed: bool = True) -> dict[str, Any]:
        """Close the logs, write ``timings.npz`` and the final ``metrics.json``.

        After a failure (``completed=False``) a job's ranks are not gathered: the others
        may never reach this point.
        """
        if self._history_file is not None:
            self._history_file.close()
        self.monitor.stop()
        if not completed:  # the epochs a resume continues from (an unfinished epoch's
            self.timer.rewind(self.state.timer)  # steps would disagree with its losses)
        # ``complete`` only when every epoch ran: an interrupted run is resumed, not skipped
        result = self.metrics(final=completed, gather=completed)
        if self.is_main:
            arrays = {"loss": np.asarray(self.state.step_losses), **self.timer.arrays()}
            np.savez(self.out / "timings.npz", **arrays)  # type: ignore[arg-type]
            _write_json(self.out / "metrics.json", result)
        if self._given_data is None:
            self.data.close()
        return result
