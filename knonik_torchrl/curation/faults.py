"""Episodes made bad on purpose: the faults the Score Agent must catch.

Used by the tests and ``benchmarks/bench_curation.py`` to inject each fault kind into
clean episodes. Every function is pure (returns a new dict, never changes its input)
and deterministic for a seed.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = [
    "FAULTS",
    "freeze_camera",
    "drop_sensor",
    "fail_episode",
    "jitter_actions",
    "exact_duplicate",
    "near_duplicate",
]

Episode = Mapping[str, np.ndarray]


def _copy(ep: Episode) -> dict[str, np.ndarray]:
    return {k: np.array(v, copy=True) for k, v in ep.items()}


def _window(length: int, start: float, span: float, minimum: int) -> tuple[int, int]:
    s = int(round(start * length))
    n = max(minimum, int(round(span * length)))
    return max(0, min(s, length - n)), min(length, max(0, min(s, length - n)) + n)


def freeze_camera(ep: Episode, *, key: str = "obs/agentview_rgb", start: float = 0.35,
                  span: float = 0.25) -> dict[str, np.ndarray]:
    """The camera ``key`` repeats one frame for ``span`` of the episode from ``start``
    (fractions of its length; at least 8 frames)."""
    out = _copy(ep)
    s, e = _window(len(out[key]), start, span, 8)
    out[key][s:e] = out[key][s]
    return out


def drop_sensor(ep: Episode, *, key: str = "obs/ee_pos", start: float = 0.5,
                span: float = 0.1) -> dict[str, np.ndarray]:
    """The float sensor ``key`` reads NaN for ``span`` of the episode (at least 3 steps)."""
    out = _copy(ep)
    s, e = _window(len(out[key]), start, span, 3)
    out[key] = out[key].astype(np.result_type(out[key].dtype, np.float32))
    out[key][s:e] = np.nan
    return out


def fail_episode(ep: Episode, *, keep: float = 0.6) -> dict[str, np.ndarray]:
    """A failed attempt: the episode stops after ``keep`` of its steps (before the object
    reaches the goal) and never reports success (rewards and dones all zero)."""
    n = max(2, int(round(keep * len(next(iter(ep.values()))))))
    out = {k: np.array(v[:n], copy=True) for k, v in ep.items()}
    for k in ("rewards", "dones"):
        if k in out:
            out[k][:] = 0
    return out


def jitter_actions(ep: Episode, *, std: float = 0.05, seed: int = 0) -> dict[str, np.ndarray]:
    """Gaussian noise of ``std`` (action units) on the arm dimensions of ``actions``,
    clipped back to [-1, 1]: a shaky teleoperator or a noisy command link."""
    out = _copy(ep)
    rng = np.random.default_rng(seed)
    a = out["actions"].astype(np.float64)
    a[:, :-1] = np.clip(a[:, :-1] + rng.normal(0.0, std, a[:, :-1].shape), -1.0, 1.0)
    out["actions"] = a.astype(out["actions"].dtype)
    return out


def exact_duplicate(ep: Episode) -> dict[str, np.ndarray]:
    """A byte-for-byte copy."""
    return _copy(ep)


def near_duplicate(ep: Episode, *, seed: int = 0, trim: int = 2, pixel_noise: float = 3.0,
                   brightness: float = 4.0, action_noise: float = 0.002,
                   sensor_noise: float = 1e-4) -> dict[str, np.ndarray]:
    """The same demonstration recorded again: started ``trim`` steps later (it ends the
    same, success included), with pixel noise and a brightness shift on every camera and
    tiny noise on actions and sensors."""
    rng = np.random.default_rng(seed)
    length = len(next(iter(ep.values())))
    sl = slice(trim, None) if length > trim + 2 else slice(None)
    out = {}
    for k, v in ep.items():
        v = np.array(v[sl], copy=True)
        if v.dtype == np.uint8 and v.ndim >= 3:
            noisy = v.astype(np.float32) + brightness + rng.normal(0.0, pixel_noise, v.shape)
            v = np.clip(np.round(noisy), 0, 255).astype(np.uint8)
        elif v.dtype.kind == "f":
            scale = action_noise if k == "actions" else sensor_noise
            v = v + rng.normal(0.0, scale, v.shape).astype(v.dtype)
            if k == "actions":
                v = np.clip(v, -1.0, 1.0)
        out[k] = v
    return out


#: fault name -> (injector, the flag the Score Agent must raise for it)
FAULTS = {
    "frozen_camera": (freeze_camera, "frozen_camera"),
    "dropped_sensor": (drop_sensor, "nan_values"),
    "failed_episode": (fail_episode, "task_failed"),
    "jittered_actions": (jitter_actions, "jerky_actions"),
    "exact_duplicate": (exact_duplicate, "exact_duplicate"),
    "near_duplicate": (near_duplicate, "near_duplicate"),
}
