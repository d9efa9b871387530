"""Configurable thresholds of the Score Agent, as one frozen dataclass.

Every check compares one measured quantity with one threshold here; a value at the
threshold gives a sub-score of 0.5 and raises the check's flag, so "flagged" and
"sub-score below 0.5" always mean the same thing.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

__all__ = ["ScoreThresholds", "ScoreThresholdWarning", "LIBERO_RANGES", "FLAG_THRESHOLDS",
           "soft_score"]

#: the default value ranges, in LIBERO's units: each applies only to a key of LIBERO's
#: per-step shape (7-d delta actions in [-1, 1], 2 finger joints, a 3-d position in metres)
LIBERO_RANGES: dict[str, tuple[tuple[int, ...], tuple[float, float]]] = {
    "actions": ((7,), (-1.0, 1.0)),
    "obs/gripper_states": ((2,), (-0.2, 0.2)),
    "obs/ee_pos": ((3,), (-5.0, 5.0)),
}

#: the thresholds that decide each flag (what to adjust when a flag hits every episode)
FLAG_THRESHOLDS: dict[str, tuple[str, ...]] = {
    "task_failed": ("require_success",),
    "too_short": ("min_length",),
    "jerky_actions": ("max_action_roughness",),
    "jerky_motion": ("max_path_jerk",),
    "gripper_chatter": ("max_gripper_switches",),
    "idle": ("max_idle_steps", "idle_speed"),
    "frozen_camera": ("frozen_min_steps", "frozen_max_changed", "frozen_min_motion"),
    "black_frames": ("black_max_mean", "black_min_steps"),
    "frame_jump": ("jump_factor", "jump_min_delta"),
    "nan_values": (),
    "out_of_range": ("value_ranges",),
    "sensor_dropout": ("stuck_min_steps",),
    "timestamp_gap": ("max_timestamp_gap",),
    "exact_duplicate": (),
    "near_duplicate": ("near_duplicate_path", "near_duplicate_action", "near_duplicate_frame"),
}


class ScoreThresholdWarning(UserWarning):
    """One flag hit every scored episode (of at least three): the thresholds most likely
    do not fit the dataset (other units, robot or task) rather than every episode being
    bad. The message names the flag, the count and the threshold to adjust."""


@dataclass(frozen=True)
class ScoreThresholds:
    """Thresholds of every check (units: steps, metres per step, action units, grey levels).

    Keyword Args:
        require_success: flag ``task_failed`` when the episode never reports success
            (reward > 0, ``dones`` set, or ``success`` in its metadata).
        max_action_roughness: median over steps of the mean absolute second difference of
            the arm action dimensions (all but the last, the gripper). Scripted and
            teleoperated streams are far below (the scripted LIBERO-Object demos: 0.0015);
            white noise of std s gives about 1.9 s.
        max_path_jerk: median absolute third difference of the end-effector path, metres.
        max_gripper_switches: open/close switches of the gripper command before
            ``gripper_chatter``.
        max_idle_steps: longest stretch with neither arm nor gripper motion.
        idle_speed: end-effector displacement per step below which the arm is idle.
        frozen_min_steps: consecutive unchanged camera frames that count as frozen ...
        frozen_max_changed: ... "unchanged" meaning at most this fraction of the 64 x 64 grey
            thumbnail's pixels changed by more than 10 grey levels,
        frozen_min_motion: ... while the end effector travels at least this far (metres);
            a camera unchanged for ``frozen_always_steps`` is frozen whatever the arm does.
        frozen_always_steps: see above.
        black_max_mean: a frame whose mean grey level is below this is black ...
        black_min_steps: ... and this many black frames flag ``black_frames``.
        jump_factor: a frame-to-frame change above ``jump_factor`` times the episode's 95th
            percentile change, and above ``jump_min_delta`` grey levels, is a ``frame_jump``.
        jump_min_delta: see above.
        stuck_min_steps: a float sensor repeating the exact same vector (or all zeros) this
            many steps while the arm is commanded to move is a ``sensor_dropout``.
        value_ranges: inclusive ``(low, high)`` per key, whatever its shape; values outside
            flag ``out_of_range``. ``None`` (the default): :data:`LIBERO_RANGES`, each only
            on a key of LIBERO's per-step shape, so a dataset in other units (or of
            another robot) is not flagged by ranges meant for LIBERO.
        max_timestamp_gap: a step of a ``timestamps`` key longer than this many median steps
            flags ``timestamp_gap``.
        min_length: episodes shorter than this are ``too_short``.
        duplicate_shift: steps two episodes may be offset by and still be near duplicates.
        near_duplicate_path: RMS end-effector distance (metres) of aligned episodes ...
        near_duplicate_action: ... RMS action distance ...
        near_duplicate_frame: ... and mean perceptual-hash distance (fraction of bits) of their
            frames below which (all three) they are near duplicates; the later one is flagged.
            The collector's random placements vary by millimetres only: distinct scripted
            LIBERO-Object demos of one task came as close as 1.4 mm, 0.008 and 0.039 (so
            the path decides); a re-recorded copy with 0.1 mm sensor noise measured 0.17 mm,
            0.005 and 0.034.
        quarantine: flag names that quarantine an episode (default: every flag).
    """

    require_success: bool = True
    max_action_roughness: float = 0.02
    max_path_jerk: float = 0.004
    max_gripper_switches: int = 8
    max_idle_steps: int = 60
    idle_speed: float = 5e-4
    frozen_min_steps: int = 6
    frozen_max_changed: float = 0.0005
    frozen_min_motion: float = 0.02
    frozen_always_steps: int = 60
    black_max_mean: float = 4.0
    black_min_steps: int = 2
    jump_factor: float = 6.0
    jump_min_delta: float = 40.0
    stuck_min_steps: int = 5
    value_ranges: dict[str, tuple[float, float]] | None = None
    max_timestamp_gap: float = 2.5
    min_length: int = 10
    duplicate_shift: int = 6
    near_duplicate_path: float = 0.0005
    near_duplicate_action: float = 0.015
    near_duplicate_frame: float = 0.06
    quarantine: frozenset[str] | None = None

    def __post_init__(self) -> None:
        """Refuse thresholds no check could use: negative, NaN or infinite numbers, bad ranges.

        Raises:
            TypeError: a numeric threshold that is not a number (names the field).
            InvalidArgumentError: a negative or non-finite one, or a range that is not
                ``(low, high)`` with ``low <= high`` (names the field and the value).
        """
        from knonik_torchrl.errors import InvalidArgumentError

        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type not in ("int", "float"):
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"ScoreThresholds.{f.name}={value!r}: expected {f.type}, got "
                                f"{type(value).__name__}")
            if not math.isfinite(value) or value < 0:
                raise InvalidArgumentError(
                    f"ScoreThresholds.{f.name}={value!r}: expected a finite number >= 0; every "
                    "threshold is a count, a distance or a factor: pass a value >= 0"
                )
        for key, bounds in (self.value_ranges or {}).items():
            ok = isinstance(bounds, tuple | list) and len(bounds) == 2 and all(
                isinstance(b, numbers.Real) and not isinstance(b, bool) for b in bounds)
            if not ok or not bounds[0] <= bounds[1]:  # also refuses NaN
                raise InvalidArgumentError(
                    f"ScoreThresholds.value_ranges[{key!r}]={bounds!r}: expected (low, high) "
                    "with low <= high (numbers; -inf/inf for an open side)"
                )

    def range_for(self, key: str, step_shape: tuple[int, ...]) -> tuple[float, float] | None:
        """The ``(low, high)`` range checked on ``key`` of per-step shape ``step_shape``.

        Examples:
            >>> th = ScoreThresholds()
            >>> th.range_for("actions", (7,)), th.range_for("actions", (4,))
            ((-1.0, 1.0), None)
            >>> ScoreThresholds(value_ranges={"actions": (-3, 3)}).range_for("actions", (4,))
            (-3, 3)
        """
        if self.value_ranges is not None:
            return self.value_ranges.get(key)
        shape, bounds = LIBERO_RANGES.get(key, ((), None))
        return bounds if bounds is not None and tuple(step_shape) == shape else None

    def replace(self, **changes: Any) -> ScoreThresholds:
        """A copy with some fields changed (``None`` values are ignored)."""
        kept = {k: v for k, v in changes.items() if v is not None}
        unknown = set(kept) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise TypeError(
                f"unknown threshold(s) {sorted(unknown)}; expected some of "
                f"{[f.name for f in dataclasses.fields(self)]}"
            )
        return dataclasses.replace(self, **kept)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (stored next to the scores so a report says how it was made)."""
        out = dataclasses.asdict(self)
        out["value_ranges"] = None if self.value_ranges is None else {
            k: list(v) for k, v in self.value_ranges.items()}
        out["quarantine"] = None if self.quarantine is None else sorted(self.quarantine)
        return out


def soft_score(value: float, threshold: float) -> float:
    """Map ``value`` (higher is worse) to (0, 1]: 1 at 0, 0.5 at ``threshold``, -> 0 beyond.

    Examples:
        >>> soft_score(0.0, 2.0), soft_score(2.0, 2.0), round(soft_score(4.0, 2.0), 3)
        (1.0, 0.5, 0.059)
    """
    if threshold <= 0:
        return 0.0 if value > 0 else 1.0
    r = max(0.0, float(value)) / threshold
    return float(1.0 / (1.0 + r**4))
