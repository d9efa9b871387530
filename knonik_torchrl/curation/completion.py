"""Task completion: did the episode reach its goal (reward, ``dones`` or a ``success`` tag)?"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from knonik_torchrl.curation.report import TASK_FAILED, TOO_SHORT, SubScore
from knonik_torchrl.curation.thresholds import ScoreThresholds

__all__ = ["episode_success", "completion_score"]


def episode_success(
    arrays: Mapping[str, np.ndarray], metadata: Mapping[str, Any] | None = None
) -> bool | None:
    """Whether the episode reports success; ``None`` when it carries no success signal.

    The metadata's ``success`` wins; then any positive reward; then any ``dones`` (LIBERO
    sets ``done`` only on success; a dataset whose ``dones`` only mark the last step
    should carry rewards, which are read first).

    Examples:
        >>> episode_success({"rewards": np.array([0, 0, 1])})
        True
        >>> episode_success({"rewards": np.zeros(3), "dones": np.array([0, 0, 1])})
        False
        >>> episode_success({"actions": np.zeros((3, 7))}) is None
        True
    """
    if metadata is not None and isinstance(metadata.get("success"), bool):
        return bool(metadata["success"])
    if "rewards" in arrays:
        r = np.nan_to_num(np.asarray(arrays["rewards"], dtype=np.float64), nan=0.0)
        return bool(r.size and r.max() > 0)
    if "dones" in arrays:
        return bool(np.asarray(arrays["dones"]).astype(bool).any())
    return None


def completion_score(
    arrays: Mapping[str, np.ndarray],
    metadata: Mapping[str, Any] | None = None,
    thresholds: ScoreThresholds | None = None,
) -> SubScore:
    """Sub-score ``completion``: 1 for a successful episode, 0 with ``task_failed`` otherwise.

    An episode without any success signal is not flagged (its sub-score is 1 and
    ``measures["success"]`` is -1), since nothing says it failed.
    """
    th = thresholds or ScoreThresholds()
    out = SubScore("completion")
    length = len(next(iter(arrays.values()))) if arrays else 0
    out.measure("length", length)
    out.ran("length")
    if length < th.min_length:
        out.flag(TOO_SHORT, f"{length} steps, fewer than min_length={th.min_length}")
    ok = episode_success(arrays, metadata)
    out.measure("success", -1 if ok is None else float(ok))
    if ok is not None:
        out.ran("success")
    if ok is False and th.require_success:
        src = "metadata success=False" if metadata and "success" in metadata else (
            "rewards never positive" if "rewards" in arrays else "dones never set")
        out.flag(TASK_FAILED, f"the task was not completed ({src})")
    return out
