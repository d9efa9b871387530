"""Motion smoothness: jerk of the action stream and the end-effector path, gripper
chatter, and idle stretches."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from knonik_torchrl.curation._signals import flat2d, longest_run, step_speed
from knonik_torchrl.curation.report import (
    GRIPPER_CHATTER,
    IDLE,
    JERKY_ACTIONS,
    JERKY_MOTION,
    SubScore,
)
from knonik_torchrl.curation.thresholds import ScoreThresholds

__all__ = ["action_roughness", "path_jerk", "gripper_switches", "idle_mask", "smoothness_score"]


def _finite(x: np.ndarray) -> np.ndarray:
    return np.nan_to_num(np.asarray(x, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)


def action_roughness(actions: np.ndarray) -> float:
    """Median over steps of the mean absolute second difference of the arm dimensions.

    The last dimension (the gripper command, a step signal) is left out. Smooth
    controllers give values near 0 with rare spikes at phase changes (which the median
    ignores); white noise of standard deviation ``s`` gives about ``1.9 * s``.

    Examples:
        >>> t = np.linspace(0, 1, 50)[:, None]
        >>> round(action_roughness(np.hstack([np.sin(t * 3)] * 7)), 4)
        0.0028
    """
    a = flat2d(_finite(actions))
    arm = a[:, :-1] if a.shape[1] > 1 else a
    if arm.shape[0] < 3:
        return 0.0
    return float(np.median(np.abs(np.diff(arm, n=2, axis=0)).mean(axis=1)))


def path_jerk(pos: np.ndarray) -> float:
    """Median norm of the third difference of a (T, 3) end-effector path, metres."""
    p = flat2d(_finite(pos))
    if p.shape[0] < 4:
        return 0.0
    return float(np.median(np.linalg.norm(np.diff(p, n=3, axis=0), axis=1)))


def gripper_switches(actions: np.ndarray) -> int:
    """How often the gripper command (last action dimension) changes sign.

    Examples:
        >>> gripper_switches(np.array([[-1.0], [-1], [1], [1], [-1]]))
        2
    """
    a = flat2d(_finite(actions))
    if a.shape[1] == 0:
        return 0
    g = np.sign(a[:, -1])
    g = g[g != 0]
    return int(np.count_nonzero(g[1:] != g[:-1])) if g.size > 1 else 0


def idle_mask(arrays: Mapping[str, np.ndarray], *, idle_speed: float) -> np.ndarray | None:
    """Per-step (T - 1,) mask of steps with neither end-effector nor gripper motion."""
    if "obs/ee_pos" not in arrays:
        return None
    idle = step_speed(arrays["obs/ee_pos"]) < idle_speed
    if "obs/gripper_states" in arrays:
        idle &= step_speed(arrays["obs/gripper_states"]) < idle_speed * 0.2
    return idle


def smoothness_score(
    arrays: Mapping[str, np.ndarray], thresholds: ScoreThresholds | None = None
) -> SubScore:
    """Sub-score ``smoothness``: the worst of action jerk, path jerk, chatter and idling."""
    th = thresholds or ScoreThresholds()
    out = SubScore("smoothness")
    if "actions" in arrays:
        out.ran("action_smoothness")
        rough = action_roughness(arrays["actions"])
        out.limit("action_roughness", rough, th.max_action_roughness, JERKY_ACTIONS,
                  f"actions: median second difference {rough:.4f} > "
                  f"max_action_roughness={th.max_action_roughness}")
        switches = gripper_switches(arrays["actions"])
        out.measure("gripper_switches", switches)
        if switches > th.max_gripper_switches:
            out.flag(GRIPPER_CHATTER, f"actions: the gripper command switched {switches} times "
                     f"> max_gripper_switches={th.max_gripper_switches}")
    if "obs/ee_pos" in arrays:
        out.ran("path_smoothness")
        jerk = path_jerk(arrays["obs/ee_pos"])
        out.limit("path_jerk", jerk, th.max_path_jerk, JERKY_MOTION,
                  f"obs/ee_pos: median third difference {jerk:.5f} m > "
                  f"max_path_jerk={th.max_path_jerk}")
    idle = idle_mask(arrays, idle_speed=th.idle_speed)
    if idle is not None:
        out.ran("idle")
        s, e = longest_run(idle)
        out.limit("idle_steps", e - s, th.max_idle_steps, IDLE,
                  f"obs/ee_pos: idle for {e - s} steps ({s}-{e}) > "
                  f"max_idle_steps={th.max_idle_steps}")
    return out
