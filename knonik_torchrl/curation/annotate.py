"""The Processing Agent: per-episode annotations stored as episode metadata.

Each annotation holds the phase segmentation (:mod:`.phases`), the object labels,
target, destination and language instruction of the LIBERO BDDL problem when the
episode carries one (:mod:`.bddl`), success/failure tags and a free-text description
(:mod:`.vlm`: built-in template, or a local vision-language model).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from knonik_torchrl.curation._signals import sample_indices
from knonik_torchrl.curation.bddl import bddl_text_from_metadata, parse_bddl
from knonik_torchrl.curation.completion import episode_success
from knonik_torchrl.curation.phases import (
    boundary_agreement,
    has_gripper_signal,
    segment_phases,
)
from knonik_torchrl.curation.report import selected_episodes
from knonik_torchrl.curation.scores import check_writable
from knonik_torchrl.curation.sensors import camera_keys, schema_camera_keys
from knonik_torchrl.curation.vlm import Describer, TemplateDescriber

__all__ = ["ANNOTATION_KEY", "NEEDED_KEYS", "annotate_episode", "annotate_dataset"]

ANNOTATION_KEY = "annotation"
#: what the built-in annotator reads (cameras only for a vision-language describer)
NEEDED_KEYS = ("actions", "obs/ee_pos", "obs/gripper_states", "rewards", "dones")
#: the scripted collector's own per-step phase log, compared with when present
PHASE_LOG_KEY = "phase"
#: the camera a vision-language describer sees (else the episode's first camera key)
DESCRIBE_CAMERA = "obs/agentview_rgb"


def describe_camera(keys: list[str]) -> str | None:
    """:data:`DESCRIBE_CAMERA` when among the camera ``keys``, else the first of them."""
    if DESCRIBE_CAMERA in keys:
        return DESCRIBE_CAMERA
    return keys[0] if keys else None


def annotate_episode(
    arrays: Mapping[str, np.ndarray],
    metadata: Mapping[str, Any] | None = None,
    *,
    describer: Describer | None = None,
    bddl: str | None = None,
    key_frames: int = 4,
    length: int | None = None,
) -> dict[str, Any]:
    """Annotate one episode.

    Args:
        arrays: the episode (at least :data:`NEEDED_KEYS` that it has; a camera for a
            vision-language describer).
        metadata: its metadata (language instruction, BDDL text or file, success).

    Keyword Args:
        describer: writes ``description`` (default: :class:`TemplateDescriber`).
        bddl: BDDL problem text overriding whatever the metadata carries.
        key_frames: frames handed to the describer, evenly spaced.
        length: the episode's steps (default: the length of its first array); pass it
            when ``arrays`` may hold none of :data:`NEEDED_KEYS`.

    Returns:
        A JSON-ready dict: ``phases`` (``[{"phase", "start", "end"}]``), ``phase_starts``,
        ``language_instruction``, ``objects``, ``target_object``, ``destination``,
        ``success``, ``tags``, ``description``, ``describer``; and
        ``phase_log_agreement`` (``{"matched", "total", "tolerance"}`` boundaries) when
        the episode has the scripted collector's ``phase`` log. The tag ``no_grasp``
        needs a gripper signal (``actions`` or ``obs/gripper_states``): without one
        nothing says whether the gripper closed.
    """
    meta = dict(metadata or {})
    seg = segment_phases(arrays, length=length)
    text = bddl if bddl is not None else bddl_text_from_metadata(meta)
    problem = parse_bddl(text) if text else None
    success = episode_success(arrays, meta)
    language = meta.get("language_instruction") or (problem.language if problem else "")
    phases = seg.segments()
    names = [p["phase"] for p in phases]
    tags = ["success" if success else "failure"] if success is not None else []
    if "grasp" not in names:
        if has_gripper_signal(arrays):
            tags.append("no_grasp")
    elif "release" not in names:
        tags.append("not_released")
    annotation: dict[str, Any] = {
        "version": 1,
        "phases": phases,
        "phase_starts": seg.starts,
        "language_instruction": str(language),
        "objects": problem.labels if problem else [],
        "target_object": problem.target if problem else None,
        "destination": problem.destination if problem else None,
        "success": success,
        "tags": tags,
    }
    desc = describer or TemplateDescriber()
    frames: list[np.ndarray] = []
    camera = describe_camera(camera_keys(arrays))
    if not isinstance(desc, TemplateDescriber) and camera is not None:
        cam = arrays[camera]
        frames = [cam[i] for i in sample_indices(len(cam), key_frames)]
    if PHASE_LOG_KEY in arrays:
        matched, total = boundary_agreement(seg.labels, arrays[PHASE_LOG_KEY], tolerance=3)
        annotation["phase_log_agreement"] = {"matched": matched, "total": total,
                                             "tolerance": 3}
    annotation["description"] = desc.describe(frames, annotation)
    annotation["describer"] = getattr(desc, "name", type(desc).__name__)
    return annotation


def annotate_dataset(
    path: str | os.PathLike[str],
    *,
    describer: Describer | None = None,
    bddl: str | None = None,
    write: bool = True,
    episodes: Iterable[int] | None = None,
    progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
    storage_options: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Annotate the episodes of a Knonik dataset, reading only the keys it needs.

    Keyword Args:
        describer: see :func:`annotate_episode`.
        bddl: BDDL text for the episodes that carry none: an episode's own metadata
            comes first, then that of another episode converted from the same source
            file, then this.
        write: store each annotation under ``metadata["annotation"]`` (a dataset that
            cannot be written raises before anything is annotated).
        episodes: only these indices.
        progress: wraps the episode iterator, e.g. ``lambda it, n: tqdm(it, total=n)``.
        storage_options: options of the filesystem of a dataset URL (``s3://``...).

    Returns:
        One annotation per annotated episode, in index order (each with ``episode``).

    Raises:
        ReadOnlyDatasetError: ``write=True`` on a dataset that cannot be written.
    """
    from knonik_torchrl.format import Dataset

    ds = Dataset(os.fspath(path), storage_options=storage_options)
    desc = describer or TemplateDescriber()
    keys = [k for k in (*NEEDED_KEYS, PHASE_LOG_KEY) if k in ds.schema]
    camera = describe_camera(schema_camera_keys(ds.schema))
    if not isinstance(desc, TemplateDescriber) and camera is not None:
        keys.append(camera)
    idx = selected_episodes(episodes, len(ds), repr(os.fspath(path)))
    if write:
        check_writable(os.fspath(path), storage_options)
    wrap = progress or (lambda it, n: it)
    # knonik convert keeps a source file's attributes (BDDL included) on its first episode
    by_source: dict[str, str] = {}
    for i in range(len(ds)):
        meta = ds.episode(i).metadata
        text = bddl_text_from_metadata(meta)
        if text is not None and isinstance(meta.get("source_file"), str):
            by_source.setdefault(meta["source_file"], text)
    out = []
    annotations: dict[int, dict[str, Any]] = {}
    for i in wrap(idx, len(idx)):
        meta = ds.episode(i).metadata
        text = None  # the episode's own metadata first, then its source file's, then ``bddl``
        if bddl_text_from_metadata(meta) is None:
            text = by_source.get(str(meta.get("source_file"))) or bddl
        ann = annotate_episode(ds.read_episode(i, keys), meta, describer=desc, bddl=text,
                               length=ds.episode(i).length)
        annotations[i] = ann
        out.append({"episode": i, **ann})
    if write:  # one manifest rewrite for the whole run
        ds.update_metadata_many({i: {ANNOTATION_KEY: a} for i, a in annotations.items()})
    return out
