"""Rollout evaluation in LIBERO, following LIBERO's protocol.

Rollout ``k`` starts from the task's fixed init state ``k mod 50`` (after the env's
10 no-op settle steps), runs the policy for at most ``max_steps`` steps and counts a
success when the simulator reports the goal reached. Observations go through the
policy's own preprocessing, the same path as training. Workers are separate
processes, each with its own simulator.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from knonik_torchrl.metrics.stats import wilson_interval
from knonik_torchrl.policies import BCTransformerPolicy, PolicyConfig

__all__ = ["RolloutResult", "EvalResult", "evaluate", "write_video", "check_action_dim",
           "check_observation_keys", "check_task", "check_evaluable", "CAMERA_SIZE"]

#: Side of the rendered cameras unless told otherwise (the data's: 128).
CAMERA_SIZE = 128
#: Side of the frames a policy without ``image_size`` takes: :class:`BCTransformerPolicy`
#: then builds its encoders' spatial softmax for 128 px frames (``image_size or 128``).
_UNRESIZED_SIDE = 128


@dataclass
class RolloutResult:
    """One rollout: its index, init state, outcome, length (steps) and wall time."""

    index: int
    init_state: int
    success: bool
    length: int
    time_s: float
    video: str | None = None


@dataclass
class EvalResult:
    """Success rate with a Wilson 95% interval, and every rollout."""

    task_id: int
    rollouts: list[RolloutResult] = field(default_factory=list)
    wall_time_s: float = 0.0
    workers: int = 1

    @property
    def n(self) -> int:
        return len(self.rollouts)

    @property
    def successes(self) -> int:
        return sum(r.success for r in self.rollouts)

    @property
    def success_rate(self) -> float:
        return self.successes / self.n if self.n else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.n)

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.interval
        lengths = [r.length for r in self.rollouts]
        return {
            "task_id": self.task_id,
            "rollouts": self.n,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "wilson95": [lo, hi],
            "mean_length": float(np.mean(lengths)) if lengths else None,
            "wall_time_s": self.wall_time_s,
            "workers": self.workers,
            "per_rollout": [asdict(r) for r in self.rollouts],
        }


def write_video(frames: list[np.ndarray], path: str | os.PathLike[str], fps: int = 20) -> Path:
    """Write HWC uint8 frames to an H.264 mp4 with PyAV."""
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = w - w % 2, h - h % 2
        stream.pix_fmt = "yuv420p"
        for f in frames:
            img = np.ascontiguousarray(f[: stream.height, : stream.width])
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _obs_keys(policy: BCTransformerPolicy) -> list[str]:
    cfg = policy.config
    return [*cfg.image_keys, *(k for k, _ in cfg.proprio_keys)]


def _run_rollouts(
    policy: BCTransformerPolicy,
    task_id: int,
    policy_task: int,
    indices: list[int],
    *,
    seed: int,
    max_steps: int,
    suite: str,
    camera_size: int,
    video_dir: str | None,
    video_indices: set[int],
    progress: Any = None,
) -> list[RolloutResult]:
    from knonik_torchrl.envs import make_libero_env

    env = make_libero_env(
        task_id, suite=suite, camera_size=camera_size, seed=seed, init_state_id=0,
        max_episode_steps=max_steps,
    )
    keys = _obs_keys(policy)
    device = next(policy.parameters()).device
    results: list[RolloutResult] = []
    try:
        n_states = len(env.init_states) if getattr(env, "init_states", None) is not None else 50
        dtype = env.action_spec.dtype
        for k in indices:
            t0 = time.perf_counter()
            torch.manual_seed(seed * 100_003 + k)
            env.init_state_id = k % n_states
            policy.reset()
            td = env.reset()
            frames: list[np.ndarray] = []
            success, length = False, 0
            for _ in range(max_steps):
                if k in video_indices:
                    frames.append(td["obs", "agentview_rgb"].numpy()[::-1, ::-1].copy())
                obs = td["obs"].select(*keys).unsqueeze(0).to(device)
                action = policy.act(obs, policy_task)[0].clamp(-1, 1)
                td["action"] = action.to("cpu", dtype)
                td = env.step(td)["next"]
                length += 1
                if bool(td["success"].any()):
                    success = True
                    break
                if bool(td["done"].any()):
                    break
            video = None
            if frames and video_dir is not None:
                tag = "success" if success else "failure"
                video = str(write_video(frames, Path(video_dir) / f"rollout_{k:04d}_{tag}.mp4"))
            results.append(
                RolloutResult(k, k % n_states, success, length, time.perf_counter() - t0, video)
            )
            if progress is not None:
                progress.update(1)
                progress.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
    finally:
        env.close()
    return results


def _worker(args: tuple[Any, ...]) -> list[dict[str, Any]]:
    ckpt, task_id, policy_task, indices, kwargs = args
    torch.set_num_threads(1)
    from knonik_torchrl.trainers.checkpoint import load_policy

    policy, _ = load_policy(ckpt)
    res = _run_rollouts(policy, task_id, policy_task, indices, **kwargs)
    return [asdict(r) for r in res]


def check_action_dim(action_dim: int, *, where: str) -> None:
    """Refuse, before a simulator starts, a policy whose actions LIBERO's robot cannot take.

    Raises:
        InvalidArgumentError: ``action_dim`` is not LIBERO's (names both widths).

    Examples:
        >>> check_action_dim(7, where="ckpt.pt")
        >>> check_action_dim(4, where="ckpt.pt")
        Traceback (most recent call last):
            ...
        knonik_torchrl.errors.InvalidArgumentError: ckpt.pt: the policy's actions have 4 dims, ...
    """
    from knonik_torchrl.envs.libero import ACTION_DIM
    from knonik_torchrl.errors import InvalidArgumentError

    if action_dim != ACTION_DIM:
        raise InvalidArgumentError(
            f"{where}: the policy's actions have {action_dim} dims, but LIBERO's robot takes "
            f"{ACTION_DIM} (a 6-D end-effector delta and the gripper); LIBERO rollouts can "
            f"only evaluate a policy trained on {ACTION_DIM}-D actions (train with "
            "--eval-every 0 for other robots)"
        )


def check_observation_keys(
    config: PolicyConfig, *, camera_size: int = CAMERA_SIZE, where: str
) -> None:
    """Refuse, before a simulator starts, a policy reading observations LIBERO's env lacks.

    Every camera key of ``config`` must be one of the env's cameras, every proprio key one
    of its low-dim entries with the policy's dim, and a policy without ``image_size``
    (which takes 128 px frames only) needs ``camera_size`` 128.

    Raises:
        SchemaMismatchError: a key the env does not provide, or a dim other than the env's
            (names the keys, what the env provides and the fix).
        InvalidArgumentError: ``camera_size`` is not the side the policy's encoders take.

    Examples:
        >>> check_observation_keys(PolicyConfig(), where="ckpt.pt")
        >>> check_observation_keys(PolicyConfig(image_keys=("front_rgb",)), where="ckpt.pt")
        Traceback (most recent call last):
            ...
        knonik_torchrl.errors.SchemaMismatchError: ckpt.pt: the policy reads camera key(s) ['front_rgb'], which LIBERO's env does not provide; ...
    """  # noqa: E501
    from knonik_torchrl.envs.libero import observation_template
    from knonik_torchrl.errors import InvalidArgumentError, SchemaMismatchError

    env = observation_template(camera_size)
    cameras = [k for k, v in env.items() if v.dtype == np.uint8 and v.ndim == 3]
    lowdim = {k: int(v.size) for k, v in env.items() if k not in cameras}
    provides = (
        f"it provides cameras {', '.join(cameras)} ({camera_size}x{camera_size}x3 uint8) and "
        f"low-dim keys {', '.join(f'{k} ({d})' for k, d in lowdim.items())}"
    )
    fix = (
        "LIBERO rollouts can only evaluate a policy trained on these observations: train "
        f"with --image-keys {','.join(cameras)} and --proprio-keys from the low-dim keys "
        "above, or with --eval-every 0 on your own keys"
    )
    proprio = [(k, int(d)) for k, d in config.proprio_keys]
    bad_cams = [k for k in config.image_keys if k not in cameras]
    bad_low = [k for k, _ in proprio if k not in lowdim]
    if bad_cams or bad_low:
        parts = [f"{kind} key(s) {keys}" for kind, keys in
                 (("camera", bad_cams), ("low-dim", bad_low)) if keys]
        raise SchemaMismatchError(
            f"{where}: the policy reads {' and '.join(parts)}, which LIBERO's env does not "
            f"provide; {provides}. {fix}"
        )
    for key, dim in proprio:
        if dim != lowdim[key]:
            raise SchemaMismatchError(
                f"{where}: the policy reads low-dim key {key!r} with dim {dim}, but LIBERO's "
                f"env gives {lowdim[key]}; {provides}. {fix}"
            )
    if config.image_size is None and camera_size != _UNRESIZED_SIDE:
        raise InvalidArgumentError(
            f"{where}: the policy has no image_size, so its image encoders take "
            f"{_UNRESIZED_SIDE}x{_UNRESIZED_SIDE} frames, but the cameras would render "
            f"{camera_size}x{camera_size}; evaluate with --camera-size {_UNRESIZED_SIDE}"
        )


def check_task(task_id: int, *, suite: str, where: str) -> None:
    """Refuse, before a simulator starts, a suite or task id LIBERO does not have.

    Without LIBERO installed nothing is checked: starting the simulator says so itself.

    Raises:
        InvalidArgumentError: an unknown suite or a task id outside the suite's tasks
            (names the suite's range or the known suites).
    """
    from knonik_torchrl.envs.libero import task_info
    from knonik_torchrl.errors import InvalidArgumentError, SimulatorUnavailableError

    try:
        task_info(task_id, suite=suite)
    except SimulatorUnavailableError:
        return
    except ValueError as exc:
        raise InvalidArgumentError(
            f"{where}: {exc}; LIBERO rollouts need a task of the suite: pass --task and "
            "--suite accordingly"
        ) from None


def check_evaluable(
    config: PolicyConfig,
    task_id: int,
    *,
    suite: str,
    where: str,
    camera_size: int = CAMERA_SIZE,
    policy_task: int | None = None,
) -> None:
    """Every check :func:`evaluate` makes before a simulator starts.

    The action width (:func:`check_action_dim`), the observation keys and camera side
    (:func:`check_observation_keys`), ``policy_task`` against the policy's task table,
    then the suite and task id (:func:`check_task`).

    Raises:
        InvalidArgumentError: actions, camera side, policy task, suite or task id.
        SchemaMismatchError: observation keys or dims the env does not provide.
    """
    from knonik_torchrl.errors import InvalidArgumentError

    check_action_dim(config.action_dim, where=where)
    check_observation_keys(config, camera_size=camera_size, where=where)
    if policy_task is not None and not 0 <= policy_task < config.num_tasks:
        raise InvalidArgumentError(
            f"{where}: policy task {policy_task} is not in the policy's task table, which "
            f"holds tasks 0..{config.num_tasks - 1}; pass policy_task=0..{config.num_tasks - 1}"
        )
    check_task(task_id, suite=suite, where=where)


def evaluate(
    policy: BCTransformerPolicy | str | os.PathLike[str],
    task_id: int,
    *,
    rollouts: int = 20,
    workers: int = 1,
    seed: int = 0,
    max_steps: int = 280,
    suite: str = "libero_object",
    camera_size: int = CAMERA_SIZE,
    policy_task: int | None = None,
    video_dir: str | os.PathLike[str] | None = None,
    videos: int = 0,
    out: str | os.PathLike[str] | None = None,
    progress: bool = True,
    indices: Sequence[int] | None = None,
) -> EvalResult:
    """Run ``rollouts`` episodes of ``policy`` on LIBERO task ``task_id``.

    Args:
        policy: a policy or the path of a checkpoint from :func:`~knonik_torchrl.trainers.train`.
        task_id: task index in ``suite``.

    Keyword Args:
        rollouts: number of rollouts; rollout ``k`` starts from init state ``k mod 50``.
        workers: simulator processes (``1`` runs in this process).
        seed: seeds the simulator and the policy's action sampling.
        max_steps: step limit per rollout (280 is LIBERO-Object's protocol).
        suite: LIBERO suite.
        camera_size: rendered camera side (the data's: 128).
        policy_task: task id the policy was trained with (its embedding row); defaults
            to the checkpoint's, else ``task_id``.
        video_dir: where mp4s go; ``videos`` rollouts (the first ones) are recorded.
        out: optional JSON path for the result.
        progress: show a progress bar.
        indices: run only these rollouts of ``range(rollouts)`` (a distributed run
            spreads them over its ranks); ``None``: all of them.

    Returns:
        An :class:`EvalResult`.

    Raises:
        SimulatorUnavailableError: LIBERO is not installed.
        ValueError: an index outside ``range(rollouts)``.
        InvalidArgumentError: the policy's action width is not LIBERO's, its encoders do
            not take ``camera_size`` frames, ``policy_task`` is outside its task table, or
            ``suite``/``task_id`` is not a LIBERO task (all before any simulator starts).
        SchemaMismatchError: the policy reads observation keys (or dims) LIBERO's env does
            not provide (:func:`check_observation_keys`).
    """
    from knonik_torchrl.trainers.checkpoint import load_checkpoint

    ckpt: dict[str, Any] | None = None
    if not isinstance(policy, BCTransformerPolicy):
        ckpt = load_checkpoint(policy)
        if policy_task is None:
            policy_task = int(ckpt.get("train_config", {}).get("task", task_id))
        pcfg = PolicyConfig.from_dict(ckpt["policy_config"])
    else:
        pcfg = policy.config
    if policy_task is None:
        policy_task = task_id
    check_evaluable(  # before any simulator starts
        pcfg, task_id, suite=suite, camera_size=camera_size, policy_task=policy_task,
        where=str(policy) if ckpt is not None else "the policy",
    )
    kwargs: dict[str, Any] = {
        "seed": seed,
        "max_steps": max_steps,
        "suite": suite,
        "camera_size": camera_size,
        "video_dir": str(video_dir) if video_dir is not None else None,
        "video_indices": set(range(videos)) if video_dir is not None else set(),
    }
    chosen = _rollout_indices(rollouts, indices)
    t0 = time.perf_counter()
    result = EvalResult(task_id=task_id, workers=max(1, min(workers, len(chosen))))
    if not chosen:
        pass  # this share is empty: no simulator to start
    elif result.workers <= 1:
        result.rollouts = _evaluate_here(
            policy, ckpt, task_id, policy_task, chosen, kwargs, progress=progress
        )
    else:
        result.rollouts = _evaluate_in_workers(
            policy, ckpt, task_id, policy_task, chosen, kwargs,
            workers=result.workers, progress=progress,
        )
    result.wall_time_s = time.perf_counter() - t0
    if out is not None:
        from knonik_torchrl.format.io import write_atomic

        Path(out).parent.mkdir(parents=True, exist_ok=True)
        write_atomic(str(out), json.dumps(result.to_dict(), indent=2).encode())
    return result


def _rollout_indices(rollouts: int, indices: Sequence[int] | None) -> list[int]:
    """The sorted rollout indices to run: ``indices`` (checked), else all.

    Examples:
        >>> _rollout_indices(4, None), _rollout_indices(4, [3, 1])
        ([0, 1, 2, 3], [1, 3])
        >>> _rollout_indices(4, [4])
        Traceback (most recent call last):
        ...
        ValueError: evaluate: rollout index 4 is outside range(rollouts=4); pass indices k with 0 <= k < 4
    """  # noqa: E501
    if indices is None:
        return list(range(rollouts))
    chosen = sorted({int(k) for k in indices})
    bad = [k for k in chosen if not 0 <= k < rollouts]
    if bad:
        raise ValueError(
            f"evaluate: rollout index {bad[0]} is outside range(rollouts={rollouts}); pass "
            f"indices k with 0 <= k < {rollouts}"
        )
    return chosen


def _evaluate_here(
    policy: BCTransformerPolicy | str | os.PathLike[str],
    ckpt: dict[str, Any] | None,
    task_id: int,
    policy_task: int,
    indices: list[int],
    kwargs: dict[str, Any],
    *,
    progress: bool,
) -> list[RolloutResult]:
    """The rollouts in this process, in eval mode (the policy's mode is restored after)."""
    from tqdm.auto import tqdm

    from knonik_torchrl.trainers.checkpoint import load_policy

    if ckpt is not None:
        pol, _ = load_policy(ckpt)
    else:
        assert isinstance(policy, BCTransformerPolicy)
        pol = policy
    was_training = pol.training
    pol.eval()
    bar = tqdm(total=len(indices), desc=f"eval task {task_id}", disable=not progress, leave=False)
    try:
        return _run_rollouts(pol, task_id, policy_task, indices, progress=bar, **kwargs)
    finally:
        bar.close()
        pol.train(was_training)


def _evaluate_in_workers(
    policy: BCTransformerPolicy | str | os.PathLike[str],
    ckpt: dict[str, Any] | None,
    task_id: int,
    policy_task: int,
    indices: list[int],
    kwargs: dict[str, Any],
    *,
    workers: int,
    progress: bool,
) -> list[RolloutResult]:
    """The rollouts in ``workers`` spawned processes (rollout ``k`` in worker ``k mod
    workers``), each loading the policy from its checkpoint; sorted by rollout index."""
    from tqdm.auto import tqdm

    from knonik_torchrl.trainers.checkpoint import load_checkpoint, save_checkpoint

    if ckpt is None:
        assert isinstance(policy, BCTransformerPolicy)
        tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"knonik_eval_{os.getpid()}.pt"
        save_checkpoint(tmp, policy)
        ckpt = load_checkpoint(tmp)
        tmp.unlink(missing_ok=True)
    chunks = [indices[w::workers] for w in range(workers)]
    ctx = mp.get_context("spawn")
    jobs = [(ckpt, task_id, policy_task, c, kwargs) for c in chunks]
    with ctx.Pool(workers) as pool:
        bar = tqdm(total=len(indices), desc=f"eval task {task_id}", disable=not progress)
        rows: list[dict[str, Any]] = []
        for part in pool.imap_unordered(_worker, jobs):
            rows.extend(part)
            bar.update(len(part))
        bar.close()
    return sorted((RolloutResult(**r) for r in rows), key=lambda r: r.index)
