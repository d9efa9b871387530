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

The settings that decide a demonstration's content (:data:`CONTENT_SETTINGS`: ``seed``,
``camera_size``, ``suite``, ``max_steps``, ``max_attempts``; the task is the
``task_XX`` folder) are recorded in ``<out>/.parts/settings.json``. A rerun resumes
only with the same values: with any other, while parts exist, it raises
:class:`~knonik_torchrl.errors.InvalidArgumentError` naming each setting's recorded and
new value, before anything is simulated or written. ``tasks``, ``demos`` and
``workers`` may change (more demos extend each file, other tasks add files). Parts of
an older collector, which wrote no record, are checked against what they show: image
size (``camera_size``), ``collector_seed`` (``seed``), attempts (``max_attempts``) and
length (at most ``max_steps``); they resume if all agree (the record is then written),
``suite`` cannot be checked for them.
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

#: the arguments of :func:`collect_libero` that change a demonstration's content
CONTENT_SETTINGS = ("seed", "camera_size", "suite", "max_steps", "max_attempts")
#: version of the ``.parts/settings.json`` record
SETTINGS_RECORD_VERSION = 1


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


def _settings_path(out: Path) -> Path:
    return out / ".parts" / "settings.json"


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


def _out_dir(out: str | os.PathLike[str]) -> Path:
    """Create ``out`` (and its parents); a file in the way is named, not a traceback."""
    from knonik_torchrl.errors import InvalidArgumentError

    outp = Path(out)
    for path in (outp, *outp.parents):
        if os.path.lexists(path):
            if not path.is_dir():
                what = ("is a file, expected a directory" if path.is_file() else
                        "is not a directory (a dangling link or a special file)")
                where = "" if path == outp else f"{str(path)!r} above it "
                raise InvalidArgumentError(
                    f"--out {str(outp)!r}: {where}{what}; pass "
                    "a new directory or the --out of an earlier collect-libero run; "
                    "nothing was collected"
                )
            break
    outp.mkdir(parents=True, exist_ok=True)
    return outp


def _legacy_differences(out: Path, settings: dict[str, Any]) -> list[str]:
    """How parts written without a settings record disagree with ``settings``.

    Each part shows its image size, its ``collector_seed`` (from ``seed``, its task,
    index and attempt), its attempts and length; each failed marker its attempts. One
    entry per setting, for the first part that disagrees.
    """
    from knonik_torchrl.envs.hdf5 import open_file
    from knonik_torchrl.errors import CorruptEpisodeError

    found: dict[str, str] = {}
    for part in sorted(out.glob(".parts/task_*/demo_*.hdf5")):
        where = str(part.relative_to(out))
        task_id = int(part.parent.name.removeprefix("task_"))
        with open_file(part) as f:
            try:
                group = f["data/demo_0"]
                attrs = {k: int(group.attrs[k]) for k in (
                    "collector_seed", "collector_attempts", "collector_index", "num_samples")}
                size = int(group["obs/agentview_rgb"].shape[1])
            except (KeyError, IndexError) as exc:
                raise CorruptEpisodeError(
                    f"{str(part)!r} is not a part of the scripted collector (it lacks "
                    f"{exc}); delete it to collect that demonstration again"
                ) from None
        expected_seed = demo_seed(settings["seed"], task_id, attrs["collector_index"],
                                  attrs["collector_attempts"] - 1)
        if size != settings["camera_size"]:
            found.setdefault("camera_size", f"camera_size {size} there ({where}), "
                             f"{settings['camera_size']} now")
        if attrs["collector_seed"] != expected_seed:
            found.setdefault("seed", f"seed: {where} has collector_seed "
                             f"{attrs['collector_seed']}, which seed {settings['seed']} "
                             "does not give")
        if attrs["collector_attempts"] > settings["max_attempts"]:
            found.setdefault("max_attempts", f"max_attempts: {where} took "
                             f"{attrs['collector_attempts']} attempts, more than "
                             f"{settings['max_attempts']} now")
        if attrs["num_samples"] > settings["max_steps"]:
            found.setdefault("max_steps", f"max_steps: {where} has {attrs['num_samples']} "
                             f"steps, more than {settings['max_steps']} now")
    for marker in sorted(out.glob(".parts/task_*/demo_*.failed.json")):
        attempts = int(json.loads(marker.read_text())["attempts"])
        if attempts != settings["max_attempts"]:
            found.setdefault("max_attempts", f"max_attempts {attempts} there "
                             f"({marker.relative_to(out)} failed), "
                             f"{settings['max_attempts']} now")
    return [found[k] for k in CONTENT_SETTINGS if k in found]


def check_resume(out: Path, settings: dict[str, Any]) -> None:
    """Refuse to resume ``out``'s parts under other content settings; record ``settings``.

    Args:
        out: the collector's output directory (it exists).
        settings: the run's value of each name of :data:`CONTENT_SETTINGS`.

    Raises:
        InvalidArgumentError: ``out`` holds parts (or failed markers) made with other
            settings: names ``out``, each differing setting's recorded and new value
            and the fix. Nothing is written then.
        CorruptEpisodeError: the record or an older part cannot be read.
    """
    from knonik_torchrl.errors import CorruptEpisodeError, InvalidArgumentError
    from knonik_torchrl.format.io import write_atomic

    record_path = _settings_path(out)
    has_parts = any(out.glob(".parts/task_*/demo_*.hdf5")) or any(
        out.glob(".parts/task_*/demo_*.failed.json"))
    recorded: dict[str, Any] | None = None
    if record_path.exists():
        try:
            recorded = json.loads(record_path.read_text())["settings"]
        except (ValueError, KeyError, TypeError) as exc:
            raise CorruptEpisodeError(
                f"{str(record_path)!r} cannot be read as the collector's settings record "
                f"({type(exc).__name__}: {exc}); delete {str(out / '.parts')!r} to collect "
                "again from scratch, or pass another --out"
            ) from None
    if has_parts:
        if recorded is not None:
            head = (f"holds demonstrations collected with other settings (recorded in "
                    f"{str(record_path)!r})")
            diffs = [f"{k} {repr(recorded[k]) if k in recorded else '(not recorded)'} "
                     f"there, {settings[k]!r} now"
                     for k in CONTENT_SETTINGS if recorded.get(k) != settings[k]]
        else:
            head = ("holds demonstrations of an older collector that recorded no settings, "
                    "and they show other settings")
            diffs = _legacy_differences(out, settings)
        if diffs:
            raise InvalidArgumentError(
                f"--out {str(out)!r} {head}: {'; '.join(diffs)}. Rerun with the same "
                "settings to resume, or pass another or an empty --out; nothing was "
                "collected"
            )
    if recorded != settings:
        record_path.parent.mkdir(parents=True, exist_ok=True)
        body = {"version": SETTINGS_RECORD_VERSION, "settings": settings}
        write_atomic(record_path, (json.dumps(body, indent=1) + "\n").encode())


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

    Raises:
        KnonikError: no task, a task id outside ``suite``, or ``demos`` below 1.
        InvalidArgumentError: ``out`` (or a folder above it) is a file, or ``out``
            holds parts of a run with other content settings (see the module's
            docstring); nothing is simulated then.
    """
    from tqdm import tqdm

    check_tasks(tasks, suite)
    if isinstance(demos, bool) or not isinstance(demos, int) or demos < 1:
        from knonik_torchrl.errors import KnonikError

        raise KnonikError(f"collect_libero: demos must be an int >= 1, got {demos!r}")
    outp = _out_dir(out)
    check_resume(outp, {"seed": int(seed), "camera_size": int(camera_size), "suite": suite,
                        "max_steps": int(max_steps), "max_attempts": int(max_attempts)})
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
    pool = mp.get_context("spawn").Pool(workers) if workers > 1 else None
    try:
        results: Iterator[dict[str, Any]]
        if pool is None:
            results = map(_run_job, jobs)
        else:
            results = pool.imap_unordered(_run_job, jobs, chunksize=1)
        for r in results:
            report.steps += r["steps"]
            ok += r["success"]
            bar.update(1)
            bar.set_postfix(task=r["task_id"], ok=f"{ok}/{bar.n}")
            remaining[r["task_id"]] -= 1
            if remaining[r["task_id"]] == 0:
                finish(r["task_id"])
    except BaseException:
        if pool is not None:  # a worker's error, a merge error or Ctrl-C: stop the rest
            pool.terminate()
        raise
    finally:
        bar.close()
        if pool is not None:  # after the last result (or terminate): workers exit
            pool.close()
            pool.join()
        if workers <= 1 and _WORKER_ENV.get("env") is not None:
            _WORKER_ENV["env"].close()
            _WORKER_ENV.clear()
    report.seconds = time.perf_counter() - t0
    return report
