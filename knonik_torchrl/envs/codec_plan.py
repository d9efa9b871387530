"""The codec plan of a conversion: which chain each camera stream is encoded with.

A ``select="smallest"`` preset (``lossless``) encodes every camera stream with every
candidate codec and keeps the smallest: four video encodes per stream, most of a
conversion's time. :func:`plan_conversion` makes that choice once per dataset instead
(``codec_plan="auto"``):

1. the plan already recorded in the destination's manifest (``preset_config.codec_plan``),
   when the conversion resumes or appends;
2. else, when the destination already holds episodes, the chains its episodes chose
   (the search winner most of them share, read from the manifest: no encode);
3. else a full search on ``plan_episodes`` sample episodes spread over the source (in
   parallel, each committed as searched), then the winner of most of them per key
   (:func:`~knonik_torchrl.format.presets.choose_plan`).

Every other episode is then encoded once per stream with the planned chain (verified bit
for bit when lossless; a chain that cannot take a stream falls back to the preset's other
candidates, in order). ``codec_plan="search"`` keeps the per-episode search;
a mapping ``{key: chain}`` (or a :class:`~knonik_torchrl.format.presets.CodecPlan`) is
used as given. A new dataset records the plan it was written with in its manifest; a
resumed conversion searches the sample episodes it has not committed yet, as the first
run would have, so an interrupted and resumed conversion writes the same bytes.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from knonik_torchrl.envs.engines import run_in_order
from knonik_torchrl.format.presets import CodecPlan, Preset, choose_plan
from knonik_torchrl.format.spec import ArraySpec

__all__ = [
    "CODEC_PLAN_MODES",
    "PlannedRun",
    "parse_codec_plan",
    "plan_conversion",
    "plan_from_dataset",
    "sample_indices",
]

#: The named ``codec_plan`` modes, the default first.
CODEC_PLAN_MODES = ("auto", "search")

Job = tuple[Any, ...]  # (source, metadata, with_attrs, preset): convert's encode job


def parse_codec_plan(text: str) -> str | dict[str, Any]:
    """``--codec-plan``'s value: ``auto``, ``search``, a JSON object or a JSON file.

    Raises:
        ValueError: not a mode, not valid JSON, or a file that cannot be read.

    Examples:
        >>> parse_codec_plan("search")
        'search'
        >>> parse_codec_plan('{"obs/agentview_rgb": ["ycocg_x264"]}')
        {'obs/agentview_rgb': ['ycocg_x264']}
    """
    if text in CODEC_PLAN_MODES:
        return text
    where = "--codec-plan"
    if not text.lstrip().startswith("{"):
        if not os.path.isfile(text):
            raise ValueError(
                f"--codec-plan {text!r}: expected {' or '.join(CODEC_PLAN_MODES)}, a JSON "
                'object such as \'{"obs/agentview_rgb": ["ycocg_x264"]}\' or a JSON file'
            )
        where = f"--codec-plan file {text!r}"
        text = Path(text).read_text(encoding="utf-8")
    try:
        obj = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise ValueError(
            f"{where}: expected a JSON object mapping keys to codec chains, got "
            f"{type(obj).__name__}"
        )
    return obj


def sample_indices(n: int, k: int) -> list[int]:
    """``min(n, k)`` distinct indices spread over ``range(n)`` (the middle of k equal parts).

    Examples:
        >>> sample_indices(60, 3), sample_indices(2, 3), sample_indices(5, 0)
        ([10, 30, 50], [0, 1], [])
    """
    k = max(0, min(n, k))
    return [(2 * i + 1) * n // (2 * k) for i in range(k)]


def plan_from_dataset(ds: Any, preset: Preset) -> CodecPlan:
    """The plan most of ``ds``'s episodes already follow (read from its manifest).

    An episode's chain counts for a key when its codec names match exactly one
    candidate of ``preset``'s policy for that key.
    """
    episodes: list[dict[str, tuple[ArraySpec, tuple[Any, ...]]]] = []
    specs = {k: ArraySpec(s.dtype, (1, *s.shape)) for k, s in ds.schema.items()}
    for i in range(len(ds)):
        chosen = {}
        for key, names in ds.episode(i).codecs.items():
            if key not in specs:
                continue
            policy = preset.base_policy(key, specs[key])
            match = [c for c in policy.candidates if [x.name for x in c] == list(names)]
            if len(match) == 1:
                chosen[key] = (specs[key], match[0])
        episodes.append(chosen)
    return choose_plan(
        preset, episodes, source="dataset", sample=[f"episodes 0-{len(ds) - 1} of {ds.path}"]
    )


@dataclass
class PlannedRun:
    """The preset a conversion encodes with, its plan, and the results it already has."""

    preset: Preset  # for every job not in ``done`` nor ``searched``
    plan: CodecPlan | None  # None: every episode searches (or nothing to plan)
    done: dict[int, Any] = field(default_factory=dict)  # job index -> result (sample)
    # jobs of the plan's sample that a resumed conversion still has to encode: searched
    # with ``base``, as the first run would have, so a resumed dataset is the same bytes
    searched: frozenset[int] = frozenset()
    base: Preset | None = None

    def results(
        self,
        fn: Callable[[Job], Any],
        jobs: Sequence[Job],
        *,
        engine: str = "local",
        workers: int = 1,
        ray_address: str | None = None,
    ) -> Generator[Any, None, None]:
        """``fn(job)`` for every job in order: the sample's results as they are, the
        others encoded with :attr:`preset` (:attr:`base` for :attr:`searched`) on
        ``engine``."""
        rest = [i for i in range(len(jobs)) if i not in self.done]
        todo = [
            (*jobs[i][:3], self.base if i in self.searched and self.base else self.preset)
            for i in rest
        ]
        it = run_in_order(fn, todo, engine=engine, workers=workers, ray_address=ray_address)
        try:
            for i in range(len(jobs)):
                yield self.done.pop(i) if i in self.done else next(it)
        finally:
            it.close()


def _given_plan(codec_plan: Any) -> CodecPlan | None:
    if isinstance(codec_plan, CodecPlan):
        return codec_plan
    if isinstance(codec_plan, Mapping):
        return CodecPlan.from_chains(codec_plan)
    if codec_plan == "search":
        return None
    raise ValueError(
        f"codec_plan={codec_plan!r}: expected 'auto', 'search', a mapping key -> codec "
        "chain or a CodecPlan"
    )


def plan_conversion(
    fn: Callable[[Job], Any],
    jobs: Sequence[Job],
    preset: Preset,
    codec_plan: str | Mapping[str, Any] | CodecPlan = "auto",
    *,
    existing: Any = None,
    recorded: Preset | None = None,
    plan_episodes: int = 3,
    label: Callable[[Job], str] = str,
    engine: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
) -> PlannedRun:
    """Resolve ``codec_plan`` for a conversion of ``jobs`` (see the module docstring).

    Args:
        fn: the encode job (``fn((source, metadata, with_attrs, preset))`` returns
            ``(EncodedEpisode, seconds)``).
        jobs: the conversion's jobs, in commit order.
        preset: the preset asked for (a registered one, without a plan).
        codec_plan: ``"auto"``, ``"search"``, ``{key: chain}`` or a ``CodecPlan``.

    Keyword Args:
        existing: the destination ``Dataset`` when it exists (``"auto"`` follows its
            episodes when it records no plan).
        recorded: the destination's recorded preset (with its plan, if any).
        plan_episodes: sample episodes an ``"auto"`` plan is chosen on (``0``: none, so
            a new dataset searches every episode).
        label: names a job in the plan's record.
        engine, workers, ray_address: where the sample is encoded (as the rest).

    Raises:
        ValueError: ``codec_plan`` is none of the accepted forms.
        CodecError: a given plan is invalid for ``preset`` (e.g. lossy for lossless).
        UnknownCodecError: a given plan names an unregistered codec.
    """
    if codec_plan != "auto":
        plan = _given_plan(codec_plan)
        return PlannedRun(preset if plan is None else preset.with_plan(plan), plan)
    if recorded is not None and recorded.plan is not None:
        names = set(recorded.plan.sample) if recorded.plan.source == "sample" else set()
        searched = frozenset(i for i, job in enumerate(jobs) if label(job) in names)
        return PlannedRun(
            preset.with_plan(recorded.plan), recorded.plan, searched=searched, base=preset
        )
    if not preset.searches:
        return PlannedRun(preset, None)
    if existing is not None and len(existing):
        plan = plan_from_dataset(existing, preset)
        return PlannedRun(preset.with_plan(plan) if plan.chains else preset, plan)
    picks = sample_indices(len(jobs), plan_episodes)
    if not picks:
        return PlannedRun(preset, None)
    sample = [(*jobs[i][:3], preset) for i in picks]
    results = list(
        run_in_order(fn, sample, engine=engine, workers=workers, ray_address=ray_address)
    )
    won = [{k: (a.spec, a.chain) for k, a in enc.arrays.items()} for enc, _ in results]
    plan = choose_plan(preset, won, source="sample", sample=[label(j) for j in sample])
    done = dict(zip(picks, results, strict=True))
    if not plan.chains:  # no image stream to plan: every episode searches its own
        return PlannedRun(preset, None, done)
    return PlannedRun(preset.with_plan(plan), plan, done)
