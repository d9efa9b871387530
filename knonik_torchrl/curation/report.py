"""Result types of the Score Agent: one :class:`SubScore` per check, one :class:`EpisodeScore`
per episode, and the flag names every check can raise."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "selected_episodes",
    "SubScore",
    "EpisodeScore",
    "FLAGS",
    "CHECKS",
    "TASK_FAILED",
    "TOO_SHORT",
    "JERKY_ACTIONS",
    "JERKY_MOTION",
    "GRIPPER_CHATTER",
    "IDLE",
    "FROZEN_CAMERA",
    "BLACK_FRAMES",
    "FRAME_JUMP",
    "NAN_VALUES",
    "OUT_OF_RANGE",
    "SENSOR_DROPOUT",
    "TIMESTAMP_GAP",
    "EXACT_DUPLICATE",
    "NEAR_DUPLICATE",
    "summarize",
    "format_table",
    "unchecked_summary",
]

TASK_FAILED = "task_failed"
TOO_SHORT = "too_short"
JERKY_ACTIONS = "jerky_actions"
JERKY_MOTION = "jerky_motion"
GRIPPER_CHATTER = "gripper_chatter"
IDLE = "idle"
FROZEN_CAMERA = "frozen_camera"
BLACK_FRAMES = "black_frames"
FRAME_JUMP = "frame_jump"
NAN_VALUES = "nan_values"
OUT_OF_RANGE = "out_of_range"
SENSOR_DROPOUT = "sensor_dropout"
TIMESTAMP_GAP = "timestamp_gap"
EXACT_DUPLICATE = "exact_duplicate"
NEAR_DUPLICATE = "near_duplicate"

#: every flag, grouped by the sub-score that raises it
FLAGS: dict[str, tuple[str, ...]] = {
    "completion": (TASK_FAILED, TOO_SHORT),
    "smoothness": (JERKY_ACTIONS, JERKY_MOTION, GRIPPER_CHATTER, IDLE),
    "sensors": (
        FROZEN_CAMERA,
        BLACK_FRAMES,
        FRAME_JUMP,
        NAN_VALUES,
        OUT_OF_RANGE,
        SENSOR_DROPOUT,
        TIMESTAMP_GAP,
    ),
    "uniqueness": (EXACT_DUPLICATE, NEAR_DUPLICATE),
}

#: every check, with the data it needs: a check whose keys an episode lacks does not
#: run (and raises nothing); :attr:`EpisodeScore.checked` lists those that ran
CHECKS: dict[str, str] = {
    "length": "any array",
    "success": "rewards, dones or metadata['success']",
    "action_smoothness": "actions",
    "path_smoothness": "obs/ee_pos",
    "idle": "obs/ee_pos",
    "cameras": "a uint8 image key (T, H, W[, C])",
    "finite_values": "a float key",
    "value_ranges": "a key of value_ranges (the LIBERO defaults: LIBERO's per-step shape)",
    "sensor_dropout": "actions and a float obs/ key",
    "timestamps": "timestamps, timestamp, obs/timestamps or obs/timestamp",
    "exact_duplicates": "any array",
    "near_duplicates": "obs/ee_pos or actions",
}


def selected_episodes(episodes: Iterable[int] | None, count: int, where: str) -> list[int]:
    """The sorted episode ids of ``episodes`` (all ``count`` when ``None``), all in range.

    Raises:
        EpisodeNotFoundError: an id outside ``0..count-1`` (names the dataset, the ids and
            its range).

    Examples:
        >>> selected_episodes([2, 0, 2], 3, "ds"), selected_episodes(None, 2, "ds")
        ([0, 2], [0, 1])
        >>> selected_episodes([0, 5, 7], 3, "ds")
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.EpisodeNotFoundError: ds holds episodes 0..2; episodes [5, 7] are not in it: pass --episodes within 0-2
    """  # noqa: E501
    from knonik_torchrl.errors import EpisodeNotFoundError

    if episodes is None:
        return list(range(count))
    idx = sorted({int(i) for i in episodes})
    bad = [i for i in idx if not 0 <= i < count]
    if bad:
        have = f"episodes 0..{count - 1}" if count else "no episodes"
        within = f"within 0-{count - 1}" if count else "only for a dataset with episodes"
        raise EpisodeNotFoundError(
            f"{where} holds {have}; episodes {bad[:10]}{'...' if len(bad) > 10 else ''} "
            f"are not in it: pass --episodes {within}"
        )
    return idx

@dataclass
class SubScore:
    """One check's result: ``value`` in [0, 1] (1 = clean), the flags it raised with a
    human-readable reason each, and the raw measurements behind it."""

    name: str
    value: float = 1.0
    reasons: dict[str, str] = field(default_factory=dict)
    measures: dict[str, float] = field(default_factory=dict)
    checked: list[str] = field(default_factory=list)

    def flag(self, flag: str, reason: str, *, value: float = 0.0) -> None:
        """Raise ``flag`` and lower the sub-score to at most ``value`` (< 0.5); a flag
        raised again (another key, another camera) adds its reason after a ``"; "``.

        Examples:
            >>> s = SubScore("sensors")
            >>> s.flag("nan_values", "actions: 1 step"); s.flag("nan_values", "states: 2 steps")
            >>> s.reasons
            {'nan_values': 'actions: 1 step; states: 2 steps'}
        """
        old = self.reasons.get(flag)
        if old is None:
            self.reasons[flag] = reason
        elif reason not in old.split("; "):
            self.reasons[flag] = f"{old}; {reason}"
        self.value = min(self.value, value)

    def ran(self, check: str) -> None:
        """Record that the check ``check`` (a name of :data:`CHECKS`) ran."""
        if check not in self.checked:
            self.checked.append(check)

    def measure(self, name: str, value: float) -> None:
        self.measures[name] = float(value)

    def limit(self, name: str, value: float, threshold: float, flag: str, reason: str) -> None:
        """Record ``value``, score it softly against ``threshold``, flag it when over."""
        from knonik_torchrl.curation.thresholds import soft_score

        self.measure(name, value)
        self.value = min(self.value, soft_score(value, threshold))
        if value > threshold:
            self.flag(flag, reason, value=self.value)


@dataclass
class EpisodeScore:
    """The Score Agent's verdict on one episode.

    Attributes:
        episode: index in the dataset.
        score: overall quality in [0, 1]: the minimum of the sub-scores, so any flag
            (a sub-score below 0.5) pulls it below 0.5.
        flags: reason strings (see :data:`FLAGS`).
        quarantined: whether training should skip the episode.
        subscores: ``{"completion", "smoothness", "sensors", "uniqueness"} -> [0, 1]``.
        reasons: one sentence per flag saying what was measured where.
        measures: raw measurements (roughness, idle steps, distances, ...).
        duplicate_of: the earlier episode this one duplicates, if any.
        checked: the checks of :data:`CHECKS` that ran (the others lacked their keys).
    """

    episode: int
    score: float
    flags: set[str]
    quarantined: bool
    subscores: dict[str, float]
    reasons: dict[str, str] = field(default_factory=dict)
    measures: dict[str, float] = field(default_factory=dict)
    duplicate_of: int | None = None
    checked: list[str] = field(default_factory=list)

    @property
    def completion(self) -> float:
        return self.subscores.get("completion", 1.0)

    @property
    def smoothness(self) -> float:
        return self.subscores.get("smoothness", 1.0)

    @property
    def sensors(self) -> float:
        return self.subscores.get("sensors", 1.0)

    @property
    def uniqueness(self) -> float:
        return self.subscores.get("uniqueness", 1.0)

    def to_metadata(self) -> dict[str, Any]:
        """JSON-ready form, stored as ``metadata["curation"]`` by ``score_dataset(write=True)``.
        """
        return {
            "score": round(self.score, 6),
            "flags": sorted(self.flags),
            "quarantined": self.quarantined,
            "subscores": {k: round(v, 6) for k, v in self.subscores.items()},
            "reasons": dict(sorted(self.reasons.items())),
            "duplicate_of": self.duplicate_of,
            "checked": sorted(self.checked),
        }

    @classmethod
    def combine(cls, episode: int, parts: list[SubScore], *, quarantine: frozenset[str] | None,
                duplicate_of: int | None = None) -> EpisodeScore:
        reasons: dict[str, str] = {}
        measures: dict[str, float] = {}
        checked: set[str] = set()
        for p in parts:
            for flag, why in p.reasons.items():
                reasons[flag] = f"{reasons[flag]}; {why}" if flag in reasons else why
            measures.update({f"{p.name}.{k}": v for k, v in p.measures.items()})
            checked.update(p.checked)
        subscores = {p.name: float(p.value) for p in parts}
        flags = set(reasons)
        score = min(subscores.values()) if subscores else 1.0
        hits = flags if quarantine is None else flags & quarantine
        return cls(
            episode=episode,
            score=float(score),
            flags=flags,
            quarantined=bool(hits),
            subscores=subscores,
            reasons=reasons,
            measures=measures,
            duplicate_of=duplicate_of,
            checked=sorted(checked),
        )


def summarize(scores: list[EpisodeScore]) -> dict[str, Any]:
    """Counts for a report: episodes, flagged, quarantined, episodes per flag."""
    per_flag: dict[str, int] = {}
    for s in scores:
        for f in s.flags:
            per_flag[f] = per_flag.get(f, 0) + 1
    return {
        "episodes": len(scores),
        "flagged": sum(bool(s.flags) for s in scores),
        "quarantined": [s.episode for s in scores if s.quarantined],
        "per_flag": dict(sorted(per_flag.items())),
        "mean_score": float(sum(s.score for s in scores) / len(scores)) if scores else 1.0,
    }


def format_table(scores: list[EpisodeScore], *, show_all: bool = False) -> str:
    """A plain-text table (one row per flagged episode, or every one) and a summary line.

    Examples:
        >>> s = EpisodeScore(3, 0.0, {"task_failed"}, True, {"completion": 0.0},
        ...                  {"task_failed": "rewards never positive"})
        >>> print(format_table([s]))
        episode  score  quarantined  flags
              3  0.000          yes  task_failed: rewards never positive
        1 episodes, 1 flagged, 1 quarantined (task_failed: 1)
    """
    rows = ["episode  score  quarantined  flags"]
    for s in scores:
        if not (show_all or s.flags):
            continue
        why = "; ".join(f"{f}: {s.reasons.get(f, '')}".rstrip(": ") for f in sorted(s.flags))
        rows.append(f"{s.episode:7d}  {s.score:5.3f}  {'yes' if s.quarantined else 'no':>11}  "
                    f"{why or '-'}")
    summ = summarize(scores)
    per = ", ".join(f"{k}: {v}" for k, v in summ["per_flag"].items())
    rows.append(f"{summ['episodes']} episodes, {summ['flagged']} flagged, "
                f"{len(summ['quarantined'])} quarantined" + (f" ({per})" if per else ""))
    return "\n".join(rows)


def unchecked_summary(scores: list[EpisodeScore]) -> str | None:
    """One line naming the checks that did not run for lack of keys (``None`` if all ran).

    Examples:
        >>> s = EpisodeScore(0, 1.0, set(), False, {}, checked=sorted(set(CHECKS) - {"idle"}))
        >>> print(unchecked_summary([s, s]))
        checks not run for lack of keys: idle on 2/2 episodes (needs obs/ee_pos)
    """
    missing = {c: sum(c not in s.checked for s in scores) for c in CHECKS}
    parts = [f"{c} on {k}/{len(scores)} episodes (needs {CHECKS[c]})"
             for c, k in missing.items() if k]
    return f"checks not run for lack of keys: {'; '.join(parts)}" if parts else None
