"""Sensor consistency: frozen, black or jumping camera frames, NaN/inf and out-of-range
values, stuck (dropped) proprioceptive sensors, and timestamp gaps."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from knonik_torchrl.curation._signals import flat2d, frame_deltas, step_speed, to_gray, true_runs
from knonik_torchrl.curation.report import (
    BLACK_FRAMES,
    FRAME_JUMP,
    FROZEN_CAMERA,
    NAN_VALUES,
    OUT_OF_RANGE,
    SENSOR_DROPOUT,
    TIMESTAMP_GAP,
    SubScore,
)
from knonik_torchrl.curation.thresholds import ScoreThresholds

__all__ = ["camera_keys", "schema_camera_keys", "camera_stats", "CameraStats", "sensor_score"]

#: float sensors whose exact repetition while the arm is commanded to move means a dropout
STUCK_KEYS = ("obs/ee_pos", "obs/joint_states")
TIMESTAMP_KEYS = ("timestamps", "timestamp", "obs/timestamps", "obs/timestamp")
#: side of the grey thumbnails the camera checks work on (fast, and blind to codec noise)
CHECK_SIZE = 64
#: grey-level change of a thumbnail pixel that counts as "changed" (above codec noise)
CHANGE_LEVEL = 10.0


def _is_image(dtype: Any, step: tuple[int, ...]) -> bool:
    """uint8 with a per-step shape (H, W) or (H, W, 1|3|4), H and W at least 8."""
    if np.dtype(dtype) != np.uint8 or len(step) not in (2, 3) or min(step[:2]) < 8:
        return False
    return len(step) == 2 or step[-1] in (1, 3, 4)


def camera_keys(arrays: Mapping[str, np.ndarray]) -> list[str]:
    """Keys holding images: uint8 (T, H, W) or (T, H, W, 1|3|4) with H, W >= 8."""
    return sorted(k for k, v in arrays.items() if _is_image(v.dtype, tuple(v.shape[1:])))


def schema_camera_keys(schema: Mapping[str, Any]) -> list[str]:
    """:func:`camera_keys` of a dataset's schema (``{key: ArraySpec}``, per-step shapes)."""
    return sorted(k for k, spec in schema.items() if _is_image(spec.dtype, tuple(spec.shape)))


class CameraStats:
    """One camera reduced for the checks: grey thumbnails (T, 64, 64), their means (T,),
    consecutive mean absolute deltas (T - 1,) and the fraction of thumbnail pixels that
    changed by more than ``CHANGE_LEVEL`` grey levels (T - 1,): a moving arm changes a
    few pixels a lot, codec noise changes many pixels a little, a frozen camera neither."""

    def __init__(self, frames: np.ndarray) -> None:
        gray = to_gray(frames, size=CHECK_SIZE)
        self.gray = gray
        self.means = gray.mean(axis=(1, 2))
        self.deltas = frame_deltas(gray)
        if gray.shape[0] > 1:
            self.changed = (np.abs(np.diff(gray, axis=0)) > CHANGE_LEVEL).mean(axis=(1, 2))
        else:
            self.changed = np.zeros(0, dtype=np.float64)


def camera_stats(arrays: Mapping[str, np.ndarray]) -> dict[str, CameraStats]:
    return {k: CameraStats(arrays[k]) for k in camera_keys(arrays)}


def _motion(arrays: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """Per-step (T - 1,) end-effector displacement, or ``None`` without ``obs/ee_pos``."""
    if "obs/ee_pos" in arrays:
        return step_speed(arrays["obs/ee_pos"])
    return None


def _check_cameras(arrays, stats, th: ScoreThresholds, out: SubScore) -> None:
    motion = _motion(arrays)
    if stats:
        out.ran("cameras")
    for key, st in stats.items():
        d = st.deltas
        if d.size == 0:
            continue
        # frozen: a run of k unchanged deltas is k + 1 identical-looking frames
        for s, e in true_runs(st.changed <= th.frozen_max_changed):
            frames = e - s + 1
            if frames < th.frozen_min_steps:
                continue
            if motion is not None:
                moved = float(motion[s:e].sum())
                moving = moved >= th.frozen_min_motion
                why = f"while the end effector moved {moved:.3f} m"
            else:  # no proprio: another camera changing is the evidence
                others = [o.changed[s:e].mean() for k2, o in stats.items() if k2 != key]
                moving = bool(others) and max(others) > 4 * th.frozen_max_changed
                why = "while another camera changed"
            if moving or frames >= th.frozen_always_steps:
                out.measure(f"frozen_steps.{key}", frames)
                out.flag(FROZEN_CAMERA, f"{key}: {frames} unchanged frames (steps {s}-{e}) "
                         f"{why if moving else 'for longer than frozen_always_steps'}")
                break
        dark = st.means < th.black_max_mean
        if int(dark.sum()) >= th.black_min_steps:
            first = int(np.flatnonzero(dark)[0])
            out.flag(BLACK_FRAMES, f"{key}: {int(dark.sum())} black frames (mean grey < "
                     f"{th.black_max_mean}), first at step {first}")
        ref = float(np.percentile(d, 95)) if d.size >= 10 else float(d.max())
        limit = max(th.jump_min_delta, th.jump_factor * ref)
        jumps = np.flatnonzero(d > limit)
        out.measure(f"max_delta.{key}", float(d.max()))
        if jumps.size:
            out.flag(FRAME_JUMP, f"{key}: frame-to-frame change {float(d[jumps[0]]):.1f} grey "
                     f"levels at step {int(jumps[0]) + 1} > {limit:.1f} "
                     f"(jump_factor x 95th percentile, at least jump_min_delta)")


def _check_values(arrays: Mapping[str, np.ndarray], th: ScoreThresholds, out: SubScore) -> None:
    arm = None
    if "actions" in arrays and flat2d(arrays["actions"]).shape[1]:
        a = flat2d(np.nan_to_num(np.asarray(arrays["actions"], dtype=np.float64)))
        arm = np.abs(a[:, :-1] if a.shape[1] > 1 else a).max(axis=1)
    for key in sorted(arrays):
        v = arrays[key]
        if v.dtype.kind != "f":
            continue
        out.ran("finite_values")
        flat = flat2d(v)
        bad = ~np.isfinite(flat).all(axis=1)
        if bad.any():
            runs = true_runs(bad)
            s, e = max(runs, key=lambda r: r[1] - r[0])
            out.measure(f"nan_steps.{key}", int(bad.sum()))
            out.flag(NAN_VALUES, f"{key}: {int(bad.sum())} steps with NaN/inf values "
                     f"(longest run steps {s}-{e})")
        bounds = th.range_for(key, tuple(v.shape[1:]))
        if bounds is not None:
            out.ran("value_ranges")
            lo, hi = bounds
            fin = flat[np.isfinite(flat)]
            if fin.size and (fin.min() < lo - 1e-6 or fin.max() > hi + 1e-6):
                out.flag(OUT_OF_RANGE, f"{key}: values in [{fin.min():.4g}, {fin.max():.4g}] "
                         f"outside value_ranges[{key!r}]=({lo}, {hi})")
        if not key.startswith("obs/") or arm is None:
            continue
        out.ran("sensor_dropout")
        if len(flat) < th.stuck_min_steps:
            continue
        # all zeros is a dropout only while the arm is commanded to move: force
        # sensors, contact flags and the like read 0 for long stretches legitimately
        zero = (flat == 0).all(axis=1)
        for s, e in true_runs(zero):
            if e - s >= th.stuck_min_steps and not zero.all() and arm[s:e].mean() > 0.3:
                out.flag(SENSOR_DROPOUT, f"{key}: all zeros for {e - s} steps ({s}-{e}) "
                         "while the arm was commanded to move")
                break
        if key in STUCK_KEYS:
            with np.errstate(invalid="ignore"):  # inf - inf is NaN: not "the same value"
                same = (np.diff(flat, axis=0) == 0).all(axis=1)
            for s, e in true_runs(same):
                if e - s + 1 >= th.stuck_min_steps and arm[s : e + 1].mean() > 0.3:
                    out.flag(SENSOR_DROPOUT, f"{key}: the same value for {e - s + 1} steps "
                             f"({s}-{e + 1}) while the arm was commanded to move")
                    break


def _check_timestamps(arrays: Mapping[str, np.ndarray], th: ScoreThresholds, out: SubScore) -> None:
    for key in TIMESTAMP_KEYS:
        if key not in arrays or len(arrays[key]) < 3 or not flat2d(arrays[key]).shape[1]:
            continue
        out.ran("timestamps")
        t = flat2d(np.asarray(arrays[key], dtype=np.float64))[:, 0]
        dt = np.diff(t)
        med = float(np.median(dt))
        if med <= 0 or (dt <= 0).any() or (dt > th.max_timestamp_gap * med).any():
            worst = float(dt.max())
            out.flag(TIMESTAMP_GAP, f"{key}: steps not increasing evenly (median {med:.4g}, "
                     f"largest {worst:.4g}, smallest {float(dt.min()):.4g}; "
                     f"max_timestamp_gap={th.max_timestamp_gap} medians)")


def sensor_score(
    arrays: Mapping[str, np.ndarray],
    thresholds: ScoreThresholds | None = None,
    *,
    stats: dict[str, CameraStats] | None = None,
) -> SubScore:
    """Sub-score ``sensors``: 1 when every camera and sensor is consistent, 0 with a flag
    per kind of fault otherwise. ``stats`` reuses :func:`camera_stats` already computed."""
    th = thresholds or ScoreThresholds()
    out = SubScore("sensors")
    _check_cameras(arrays, camera_stats(arrays) if stats is None else stats, th, out)
    _check_values(arrays, th, out)
    _check_timestamps(arrays, th, out)
    return out
