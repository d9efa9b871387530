"""Scripted LIBERO-Object demonstrations in the real simulator, in LIBERO's HDF5 layout.

:func:`collect_libero` runs :class:`~knonik_torchrl.envs.scripted.PickPlacePolicy`
in :func:`~knonik_torchrl.envs.make_libero_env` environments reset with the
simulator's own random placements (seeded per demonstration, never the task's fixed
evaluation init states), keeps successful episodes and writes one file per task,
``<out>/<task_name>_demo.hdf5``.

Resuming: every finished demonstration is first written atomically to
``<out>/.parts/task_XX/demo_YYYYY.hdf5`` (or a ``.failed.json`` marker when all
attempts failed); a rerun skips those and only merges. Demonstration ``i`` of task
``t`` tries the seeds derived from ``(seed, t, i, attempt)``, so the output does not
depend on the number of workers or on interruptions.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.envs.hdf5 import read_demo, read_demo_attrs, write_demos
from knonik_torchrl.envs.libero import IMAGE_CONVENTION, robot_state_from_raw
from knonik_torchrl.envs.scripted import PHASE_NAMES_JSON, PickPlacePolicy

__all__ = ["CollectReport", "collect_libero", "demo_seed", "run_scripted_episode", "task_file"]


def demo_seed(seed: int, task_id: int, demo: int, attempt: int) -> int:
    """The simulator seed of one attempt (stable across runs, workers and machines).

    Examples:
        >>> demo_seed(0, 3, 7, 0) == demo_seed(0, 3, 7, 0)
        True
        >>> demo_seed(0, 3, 7, 0) != demo_seed(0, 3, 7, 1)
        True
    """
    return int(np.random.SeedSequence([seed, task_id, demo, attempt]).generate_state(1)[0])


def task_file(out: str | os.PathLike[str], task_name: str) -> Path:
    """Where a task's merged file lives: ``<out>/<task_name>_demo.hdf5`` (LIBERO's naming)."""
    return Path(out) / f"{task_name}_demo.hdf5"


def _part_path(out: Path, task_id: int, demo: int) -> Path:
    return out / ".parts" / f"task_{task_id:02d}" / f"demo_{demo:05d}.hdf5"


def _failed_path(out: Path, task_id: int, demo: int) -> Path:
    return out / ".parts" / f"task_{task_id:02d}" / f"demo_{demo:05d}.failed.json"


def run_scripted_episode(env: Any, *, max_steps: int = 400) -> tuple[bool, dict[str, np.ndarray]]:
    """Reset ``env`` (a single :func:`make_libero_env` env) and run the scripted policy.

    Returns:
        ``(success, arrays)`` with arrays in the dataset layout (``actions``,
        ``obs/*``, ``states``, ``robot_states``, ``phase``, ``rewards``, ``dones``).
    """
    import torch

    td = env.reset()
    control = env._env  # libero ControlEnv
    raw_env = control.env
    target, basket = raw_env.obj_of_interest
    others = [n for n in raw_env.objects_dict if n not in (target, basket)]
    body = {n: raw_env.objects_dict[n].root_body for n in raw_env.objects_dict}
    policy = PickPlacePolicy(raw_env.sim, body[target], body[basket], [body[n] for n in others])
    rec: dict[str, list[np.ndarray]] = {}

    def push(key: str, value: np.ndarray) -> None:
        rec.setdefault(key, []).append(value)

    success = False
    for _ in range(max_steps):
        obs = td["obs"]
        for key in obs.keys():
            push(f"obs/{key}", obs[key].numpy())
        push("states", control.get_sim_state().astype(np.float64))
        push("robot_states", robot_state_from_raw(env.last_raw_obs))
        action, phase = policy(obs["ee_pos"].numpy())
        push("actions", action)
        push("phase", np.asarray(phase, dtype=np.int8))
        td["action"] = torch.as_tensor(action, dtype=torch.float32)
        td = env.step(td)["next"]
        success = bool(td["success"].item())
        if policy.finished:
            break
    arrays = {k: np.stack(v) for k, v in rec.items()}
    n = len(arrays["actions"])
    arrays["rewards"] = np.zeros(n, dtype=np.uint8)
    arrays["dones"] = np.zeros(n, dtype=np.uint8)
    arrays["rewards"][-1] = arrays["dones"][-1] = 1
    return success and policy.finished, arrays


# --- worker side -------------------------------------------------------------------
_WORKER_ENV: dict[str, Any] = {}


def _worker_env(task_id: int, suite: str, camera_size: int) -> Any:
    from knonik_torchrl.envs.libero import make_libero_env

    key = (task_id, suite, camera_size)
    if _WORKER_ENV.get("key") != key:
        if _WORKER_ENV.get("env") is not None:
            _WORKER_ENV["env"].close()
        _WORKER_ENV["env"] = None
        _WORKER_ENV["env"] = make_libero_env(
            task_id, suite=suite, camera_size=camera_size, random_placements=True,
            max_episode_steps=100_000,
        )
        _WORKER_ENV["key"] = key
    return _WORKER_ENV["env"]


@dataclass(frozen=True)
class _Job:
    out: str
    suite: str
    task_id: int
    demo: int
    seed: int
    camera_size: int
    max_attempts: int
    max_steps: int


def _run_job(job: _Job) -> dict[str, Any]:
    env = _worker_env(job.task_id, job.suite, job.camera_size)
    out = Path(job.out)
    t0 = time.perf_counter()
    steps = 0
    for attempt in range(job.max_attempts):
        s = demo_seed(job.seed, job.task_id, job.demo, attempt)
        env.set_seed(s)
        ok, arrays = run_scripted_episode(env, max_steps=job.max_steps)
        steps += len(arrays["actions"])
        if ok:
            attrs = {
                "num_samples": len(arrays["actions"]),
                "init_state": arrays["states"][0],
                "phase_names": PHASE_NAMES_JSON,
                "collector_seed": s,
                "collector_attempts": attempt + 1,
                "collector_index": job.demo,
                "collector_steps_total": steps,
            }
            write_demos(_part_path(out, job.task_id, job.demo), {"demo_0": (arrays, attrs)})
            break
    else:
        path = _failed_path(out, job.task_id, job.demo)
        from knonik_torchrl.format.io import write_atomic

        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(str(path), json.dumps({"attempts": job.max_attempts, "steps": steps}).encode())
        attempt = job.max_attempts
        ok = False
    return {
        "task_id": job.task_id,
        "demo": job.demo,
        "success": ok,
        "attempts": attempt + 1 if ok else job.max_attempts,
        "steps": steps,
        "seconds": time.perf_counter() - t0,
    }


# --- parent side -------------------------------------------------------------------
@dataclass
class CollectReport:
    """What :func:`collect_libero` did, per task."""

    files: dict[int, Path] = field(default_factory=dict)
    demos: dict[int, int] = field(default_factory=dict)
    attempts: dict[int, int] = field(default_factory=dict)
    steps: int = 0  # env steps simulated in this run (resumed demos excluded)
    seconds: float = 0.0

    def success_rate(self, task_id: int) -> float:
        return self.demos[task_id] / max(self.attempts[task_id], 1)

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        lines = [f"{'task':>4}  {'demos':>5}  {'attempts':>8}  {'success':>7}  file"]
        for t in sorted(self.demos):
            lines.append(
                f"{t:>4}  {self.demos[t]:>5}  {self.attempts[t]:>8}  "
                f"{self.success_rate(t):>7.1%}  {self.files.get(t, '-')}"
            )
        lines.append(
            f"simulated {self.steps} env steps in {self.seconds:.0f} s "
            f"({self.steps_per_second:.1f} steps/s over all workers)"
        )
        return "\n".join(lines)


def _file_attrs(task_id: int, suite: str, camera_size: int) -> dict[str, Any]:
    from libero.libero.envs import bddl_utils

    from knonik_torchrl.envs.libero import task_info

    info = task_info(task_id, suite=suite)
    problem = bddl_utils.get_problem_info(info["bddl_file"])
    env_kwargs = {
        "robots": ["Panda"],
        "controller": "OSC_POSE",
        "camera_names": ["agentview", "robot0_eye_in_hand"],
        "camera_heights": camera_size,
        "camera_widths": camera_size,
        "control_freq": 20,
        "settle_steps": 10,
    }
    with open(info["bddl_file"]) as f:
        bddl = f.read()
    return {
        "env_name": problem["problem_name"],
        "problem_info": json.dumps(problem),
        "macros_image_convention": IMAGE_CONVENTION,
        "env_args": json.dumps(
            {
                "type": 1,
                "env_name": problem["problem_name"],
                "problem_name": problem["problem_name"],
                "bddl_file": info["bddl_file"],
                "env_kwargs": env_kwargs,
            }
        ),
        "bddl_file_name": info["bddl_file"],
        "bddl_file_content": bddl,
        "language_instruction": info["language_instruction"],
        "suite": suite,
        "task_id": task_id,
        "task_name": info["name"],
        "tag": "knonik_scripted",
    }


def _merge_task(
    out: Path, task_id: int, n_demos: int, suite: str, camera_size: int
) -> tuple[Path, int, int]:
    from knonik_torchrl.envs.libero import task_info

    demos: dict[str, tuple[dict[str, np.ndarray], dict[str, Any]]] = {}
    attempts = 0
    for i in range(n_demos):
        part = _part_path(out, task_id, i)
        if part.exists():
            attrs = read_demo_attrs(part, "demo_0")
            attempts += int(attrs["collector_attempts"])
            demos[f"demo_{len(demos)}"] = (read_demo(part, "demo_0"), attrs)
        else:
            failed = json.loads(_failed_path(out, task_id, i).read_text())
            attempts += int(failed["attempts"])
    path = task_file(out, task_info(task_id, suite=suite)["name"])
    write_demos(path, demos, file_attrs=_file_attrs(task_id, suite, camera_size))
    return path, len(demos), attempts


def check_tasks(tasks: Sequence[int], suite: str) -> None:
    """Check every id of ``tasks`` against ``suite``'s task count, before any simulator starts.

    Raises:
        SimulatorUnavailableError: LIBERO is not installed.
        KnonikError: no task, an unknown suite or a task id outside it (names the range).
    """
    from knonik_torchrl.envs.libero import task_info
    from knonik_torchrl.errors import KnonikError

    if not tasks:
        raise KnonikError(f"no task to collect; pass task ids of {suite!r}, e.g. 0-9")
    for task in sorted({int(t) for t in tasks}, reverse=True):  # the largest fails first
        try:
            task_info(task, suite=suite)
        except ValueError as exc:
            raise KnonikError(f"--tasks {task}: {exc}; nothing was collected") from None


def collect_libero(
    tasks: Sequence[int],
    demos: int,
    out: str | os.PathLike[str],
    *,
    workers: int = 1,
    seed: int = 0,
    camera_size: int = 128,
    suite: str = "libero_object",
    max_attempts: int = 5,
    max_steps: int = 400,
    progress: bool = True,
) -> CollectReport:
    """Collect ``demos`` successful scripted demonstrations for each task.

    Args:
        tasks: task ids of ``suite``.
        demos: demonstrations per task (``demo_0`` .. ``demo_<demos-1>`` in each file).
        out: output directory; one ``<task_name>_demo.hdf5`` per task.

    Keyword Args:
        workers: simulator processes.
        seed: base seed; the output is a pure function of it.
        camera_size: camera height and width.
        suite: LIBERO suite.
        max_attempts: attempts per demonstration before it is given up.
        max_steps: step limit of one attempt.
        progress: show a tqdm bar.

    Returns:
        A :class:`CollectReport` (files, kept demos, attempts, steps/s).
    """
    from tqdm import tqdm

    check_tasks(tasks, suite)
    if isinstance(demos, bool) or not isinstance(demos, int) or demos < 1:
        from knonik_torchrl.errors import KnonikError

        raise KnonikError(f"collect_libero: demos must be an int >= 1, got {demos!r}")
    outp = Path(out)
    outp.mkdir(parents=True, exist_ok=True)
    jobs = [
        _Job(str(outp), suite, t, i, seed, camera_size, max_attempts, max_steps)
        for t in tasks
        for i in range(demos)
        if not _part_path(outp, t, i).exists() and not _failed_path(outp, t, i).exists()
    ]
    remaining = {t: sum(1 for j in jobs if j.task_id == t) for t in tasks}
    report = CollectReport()
    t0 = time.perf_counter()

    def finish(task_id: int) -> None:
        path, kept, attempts = _merge_task(outp, task_id, demos, suite, camera_size)
        report.files[task_id], report.demos[task_id] = path, kept
        report.attempts[task_id] = attempts

    for t in tasks:
        if remaining[t] == 0:
            finish(t)
    bar = tqdm(total=len(jobs), desc="collect-libero", unit="demo", disable=not progress)
    ok = 0
    try:
        results: Iterator[dict[str, Any]]
        if workers <= 1:
            results = map(_run_job, jobs)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(workers)
            results = pool.imap_unordered(_run_job, jobs, chunksize=1)
        for r in results:
            report.steps += r["steps"]
            ok += r["success"]
            bar.update(1)
            bar.set_postfix(task=r["task_id"], ok=f"{ok}/{bar.n}")
            remaining[r["task_id"]] -= 1
            if remaining[r["task_id"]] == 0:
                finish(r["task_id"])
        if pool is not None:
            pool.close()
            pool.join()
    finally:
        bar.close()
        if workers <= 1 and _WORKER_ENV.get("env") is not None:
            _WORKER_ENV["env"].close()
            _WORKER_ENV.clear()
    report.seconds = time.perf_counter() - t0
    return report
