"""Data curation: the Score Agent (rate, flag and quarantine episodes) and the
Processing Agent (phase, object and language annotations).

Torch-free: works on ``dict[str, np.ndarray]`` episodes and Knonik datasets.

Examples:
    >>> import numpy as np
    >>> from knonik_torchrl.curation import score_episodes
    >>> ok = {"actions": np.zeros((20, 7)), "rewards": np.r_[np.zeros(19), 1]}
    >>> failed = {"actions": np.full((20, 7), 0.5), "rewards": np.zeros(20)}
    >>> [sorted(s.flags) for s in score_episodes([ok, failed])]
    [[], ['task_failed']]
"""

from __future__ import annotations

from knonik_torchrl.curation.annotate import annotate_dataset, annotate_episode
from knonik_torchrl.curation.bddl import BddlProblem, parse_bddl
from knonik_torchrl.curation.duplicates import Fingerprint, dhash, find_duplicates, fingerprint
from knonik_torchrl.curation.phases import (
    PHASE_NAMES,
    boundary_agreement,
    phase_boundaries,
    segment_phases,
)
from knonik_torchrl.curation.report import CHECKS, FLAGS, EpisodeScore, SubScore
from knonik_torchrl.curation.scores import (
    analyze_episode,
    check_writable,
    read_scores,
    score_dataset,
    score_episodes,
    update_quarantine_by_hand,
    write_scores,
)
from knonik_torchrl.curation.thresholds import ScoreThresholds, ScoreThresholdWarning
from knonik_torchrl.curation.vlm import Describer, TemplateDescriber, load_describer

__all__ = [
    "EpisodeScore",
    "SubScore",
    "FLAGS",
    "CHECKS",
    "ScoreThresholds",
    "ScoreThresholdWarning",
    "analyze_episode",
    "score_episodes",
    "score_dataset",
    "update_quarantine_by_hand",
    "write_scores",
    "read_scores",
    "check_writable",
    "dhash",
    "Fingerprint",
    "fingerprint",
    "find_duplicates",
    "PHASE_NAMES",
    "segment_phases",
    "phase_boundaries",
    "boundary_agreement",
    "BddlProblem",
    "parse_bddl",
    "annotate_episode",
    "annotate_dataset",
    "Describer",
    "TemplateDescriber",
    "load_describer",
]
