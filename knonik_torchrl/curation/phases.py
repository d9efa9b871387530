"""Phase segmentation of pick-and-place episodes: approach, grasp, transport, release,
retreat.

The gripper command (last action dimension, -1 open / +1 close; the finger width from
``obs/gripper_states`` when there are no actions) splits an episode into before, during
and after the grasp. Inside the closed stretch, *transport* starts when the arm starts
to lift (an upward arm command, or the end effector rising); after the gripper opens,
*retreat* starts when the arm moves again. Labels use the scripted collector's numbers
(``knonik_torchrl.envs.scripted``): 0 approach, 1 grasp, 2 transport, 3 release, 4 retreat.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from knonik_torchrl.curation._signals import flat2d, true_runs

__all__ = [
    "PHASE_NAMES",
    "PhaseSegmentation",
    "segment_phases",
    "phase_boundaries",
    "phase_segments",
    "boundary_agreement",
]

PHASE_NAMES: tuple[str, ...] = ("approach", "grasp", "transport", "release", "retreat")
APPROACH, GRASP, TRANSPORT, RELEASE, RETREAT = range(5)


@dataclass(frozen=True)
class PhaseSegmentation:
    """Per-step labels (T,) int8 and the start step of each phase (``None`` if absent)."""

    labels: np.ndarray
    starts: dict[str, int | None]

    def segments(self) -> list[dict[str, Any]]:
        return phase_segments(self.labels)


def _finger_width(arrays: Mapping[str, np.ndarray]) -> np.ndarray | None:
    if "obs/gripper_states" not in arrays:
        return None
    g = np.nan_to_num(np.asarray(arrays["obs/gripper_states"], dtype=np.float64))
    return np.abs(flat2d(g)).sum(axis=1)


def has_gripper_signal(arrays: Mapping[str, np.ndarray]) -> bool:
    """Whether the episode says when the gripper closes (``actions`` or the finger width)."""
    return "actions" in arrays or "obs/gripper_states" in arrays


def _closed_command(arrays: Mapping[str, np.ndarray]) -> np.ndarray | None:
    if "actions" in arrays:
        a = flat2d(np.nan_to_num(np.asarray(arrays["actions"], dtype=np.float64)))
        return a[:, -1] > 0 if a.shape[1] else np.zeros(len(a), dtype=bool)
    width = _finger_width(arrays)
    if width is not None:  # closing fingers: width below the midpoint
        lo, hi = float(width.min()), float(width.max())
        if hi - lo < 1e-4:
            return np.zeros(len(width), dtype=bool)
        return width < (lo + hi) / 2
    return None


def _motion_start(width: np.ndarray, t: int, sign: float, eps: float = 5e-5) -> int:
    """Walk back from a midpoint crossing at ``t`` to the command that started the finger
    motion (``sign`` -1 closing, +1 opening); the fingers move one step after it."""
    while t > 1 and sign * (width[t - 1] - width[t - 2]) > eps:
        t -= 1
    return max(0, t - 1)


def _onset(arrays: Mapping[str, np.ndarray], start: int, stop: int, *, lift: bool,
           command: float, rise: float) -> int | None:
    """First step in ``[start, stop)`` where the arm starts moving (up, when ``lift``)."""
    if stop <= start:
        return None
    if "actions" in arrays:
        a = flat2d(np.nan_to_num(np.asarray(arrays["actions"], dtype=np.float64)))
        arm = a[start:stop, : max(1, a.shape[1] - 1)]
        moving = arm[:, 2] > command if (lift and arm.shape[1] >= 3) else (
            np.abs(arm).max(axis=1) > command)
        # the onset must last: two consecutive steps (one-step spikes are not a phase)
        lasting = moving[:-1] & moving[1:] if moving.size > 1 else moving
        hits = np.flatnonzero(lasting)
        if hits.size:
            return start + int(hits[0])
        if moving.size and moving[-1]:
            return stop - 1
        return None
    if "obs/ee_pos" in arrays and flat2d(arrays["obs/ee_pos"]).shape[1] >= 3:
        z = flat2d(np.asarray(arrays["obs/ee_pos"], dtype=np.float64))[:, 2]
        if not np.isfinite(z).any():
            return None
        z = np.nan_to_num(z, nan=float(np.nanmedian(z)))
        dz = np.diff(z[start : stop + 1]) if stop < len(z) else np.diff(z[start:stop])
        if dz.size == 0 or dz.max() <= rise / 4:
            return None
        # a deliberate rise: faster than a third of the stretch's fastest, at least rise/4
        hits = np.flatnonzero(dz > max(rise / 4, dz.max() / 3))
        return start + int(hits[0])
    return None


def segment_phases(
    arrays: Mapping[str, np.ndarray],
    *,
    min_closed_steps: int = 3,
    command: float = 0.3,
    rise: float = 0.004,
    length: int | None = None,
) -> PhaseSegmentation:
    """Label every step of a pick-and-place episode with its phase.

    Args:
        arrays: the episode; uses ``actions`` (or ``obs/gripper_states``) and
            ``obs/ee_pos``.

    Keyword Args:
        min_closed_steps: shorter closed-gripper stretches are ignored (chatter).
        command: arm command magnitude (action units) that counts as moving.
        rise: without actions, a lift is a rise faster than ``rise / 4`` metres per step
            (and than a third of the fastest rise of the stretch).
        length: the episode's steps (default: the length of its first array); needed
            when ``arrays`` holds none of the keys above (then it is all approach).

    Returns:
        A :class:`PhaseSegmentation`; an episode whose gripper never closes is all
        approach.

    Examples:
        >>> a = np.zeros((20, 7)); a[:, 6] = -1; a[5:15, 6] = 1
        >>> a[:5, 2] = -0.5; a[9:15, 2] = 1; a[17:, 2] = 1
        >>> segment_phases({"actions": a}).labels.tolist()
        [0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 3, 3, 4, 4, 4]
    """
    closed = _closed_command(arrays)
    if length is None:
        length = len(next(iter(arrays.values()))) if arrays else 0
    labels = np.zeros(length, dtype=np.int8)
    starts: dict[str, int | None] = dict.fromkeys(PHASE_NAMES)
    starts["approach"] = 0 if length else None
    if closed is None or length == 0:
        return PhaseSegmentation(labels, starts)
    runs = [r for r in true_runs(closed) if r[1] - r[0] >= min_closed_steps]
    if not runs:
        return PhaseSegmentation(labels, starts)
    gs, rs = max(runs, key=lambda r: (r[1] - r[0], -r[0]))
    width = _finger_width(arrays)
    if "actions" not in arrays and width is not None:
        gs = _motion_start(width, gs, -1.0)
        if rs < length:
            rs = max(gs + 1, _motion_start(width, rs, +1.0))
    ts = _onset(arrays, gs + 1, rs, lift=True, command=command, rise=rise)
    rts = None
    if rs < length:
        rts = _onset(arrays, rs + 1, length, lift=False, command=command, rise=rise)
    bounds = [(GRASP, gs), (TRANSPORT, ts), (RELEASE, rs if rs < length else None),
              (RETREAT, rts)]
    for phase, start in bounds:
        if start is not None:
            labels[start:] = phase
            starts[PHASE_NAMES[phase]] = int(start)
    return PhaseSegmentation(labels, starts)


def phase_boundaries(labels: np.ndarray) -> list[tuple[int, int, int]]:
    """``(step, from_phase, to_phase)`` for every change of label.

    Examples:
        >>> phase_boundaries(np.array([0, 0, 1, 1, 2]))
        [(2, 0, 1), (4, 1, 2)]
    """
    lab = np.asarray(labels).astype(np.int64)
    steps = np.flatnonzero(lab[1:] != lab[:-1]) + 1
    return [(int(t), int(lab[t - 1]), int(lab[t])) for t in steps]


def phase_segments(labels: np.ndarray) -> list[dict[str, Any]]:
    """JSON-ready ``[{"phase": name, "start": s, "end": e}, ...]`` (``end`` exclusive).

    Examples:
        >>> phase_segments(np.array([0, 0, 1]))
        [{'phase': 'approach', 'start': 0, 'end': 2}, {'phase': 'grasp', 'start': 2, 'end': 3}]
    """
    lab = np.asarray(labels).astype(np.int64)
    out = []
    for v in np.unique(lab):
        for s, e in true_runs(lab == v):
            out.append({"phase": PHASE_NAMES[v] if 0 <= v < len(PHASE_NAMES) else str(v),
                        "start": s, "end": e})
    return sorted(out, key=lambda d: d["start"])


def boundary_agreement(
    predicted: np.ndarray, reference: np.ndarray, *, tolerance: int = 3
) -> tuple[int, int]:
    """How many of the reference's phase boundaries the prediction has within ``tolerance``.

    A reference boundary ``(t, a, b)`` counts as matched when the prediction has a
    boundary into the same phase ``b`` at a step within ``tolerance`` of ``t``.

    Returns:
        ``(matched, total)`` over the reference boundaries.

    Examples:
        >>> boundary_agreement(np.array([0, 0, 0, 1, 1, 2]), np.array([0, 0, 1, 1, 1, 2]))
        (2, 2)
    """
    pred: Sequence[tuple[int, int, int]] = phase_boundaries(predicted)
    ref = phase_boundaries(reference)
    matched = sum(
        any(pb == b and abs(pt - t) <= tolerance for pt, _, pb in pred) for t, _, b in ref
    )
    return matched, len(ref)
