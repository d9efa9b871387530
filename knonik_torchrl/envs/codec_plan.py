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
candidates, in order).

A lossy preset with a ``psnr_target`` (``lossy``) has one chain per camera, so nothing to
vote on; its ``"auto"`` plan allocates rates instead (:mod:`~knonik_torchrl.format.rates`):
the sample episodes are read once (cameras stored raw, every other key encoded as the
preset does), each camera key is encoded at a few crfs over the sample (the encodes run
in parallel on ``engine``, a round at a time), and the plan gives each key the crf of the
fewest total bytes whose mean camera PSNR over the sample reaches the target. The sample
episodes are committed with the plan's chains (their camera blobs are the measured ones),
so a resumed conversion re-encodes them to the same bytes.

``codec_plan="search"`` keeps the per-episode search; a mapping ``{key: chain}`` (or a
:class:`~knonik_torchrl.format.presets.CodecPlan`) is used as given. A new dataset records
the plan it was written with in its manifest; a resumed conversion searches the sample
episodes it has not committed yet, as the first run would have, so an interrupted and
resumed conversion writes the same bytes.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.envs.engines import run_in_order
from knonik_torchrl.format.codecs import Bytes, CodecChain, decode_chain
from knonik_torchrl.format.episode import EncodedArray
from knonik_torchrl.format.presets import (
    PLANNED_KINDS,
    CodecPlan,
    Preset,
    StreamPolicy,
    choose_plan,
)
from knonik_torchrl.format.rates import (
    RatePoint,
    crf_bounds,
    crf_of,
    crf_step,
    measure_point,
    search_rates,
    with_crf,
)
from knonik_torchrl.format.spec import ArraySpec, stream_kind

__all__ = [
    "CODEC_PLAN_MODES",
    "PlannedRun",
    "parse_codec_plan",
    "plan_conversion",
    "plan_from_dataset",
    "plan_rates",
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


def _measure_job(job: tuple[CodecChain, np.ndarray]) -> tuple[bytes, float]:
    """One camera stream at one crf: ``(encoded bytes, stream PSNR)``."""
    return measure_point(*job)


Blobs = dict[tuple[str, float, int], bytes]  # (key, crf, sample episode) -> encoded stream


def _rate_search(
    preset: Preset,
    frames: Sequence[Mapping[str, np.ndarray]],
    sample: Sequence[str],
    where: Mapping[str, Any],
) -> tuple[CodecPlan | None, Blobs]:
    """The rate plan of ``preset`` on the sample episodes' camera ``frames`` and the
    streams it encoded; ``(None, {})`` when no key of every sample episode is tunable."""
    chains: dict[str, CodecChain] = {}
    for key in frames[0] if frames and preset.psnr_target is not None else ():
        chain = preset.rate_chain(key, ArraySpec.of(frames[0][key]))
        if chain is not None and all(key in f for f in frames):
            chains[key] = chain
    if not chains or preset.psnr_target is None:
        return None, {}
    blobs: Blobs = {}

    def measure(todo: Mapping[str, Sequence[float]]) -> dict[str, list[RatePoint]]:
        jobs = [(k, c, e) for k, crfs in todo.items() for c in crfs for e in range(len(frames))]
        work = [(with_crf(chains[k], c), frames[e][k]) for k, c, e in jobs]
        sums: dict[tuple[str, float], tuple[int, float]] = {}
        for (k, c, e), (data, psnr) in zip(
            jobs, run_in_order(_measure_job, work, **where), strict=True
        ):
            blobs[k, c, e] = data
            nbytes, total = sums.get((k, c), (0, 0.0))
            sums[k, c] = (nbytes + len(data), total + psnr)
        out: dict[str, list[RatePoint]] = {}
        for (k, c), (nbytes, total) in sums.items():
            out.setdefault(k, []).append(RatePoint(c, nbytes, total, len(frames)))
        return out

    search = search_rates(
        measure,
        {k: crf_of(c) for k, c in chains.items()},
        preset.psnr_target,
        step={k: crf_step(c) for k, c in chains.items()},
        bounds={k: crf_bounds(c) for k, c in chains.items()},
        floor=preset.psnr_floor,
    )
    planned = {k: with_crf(c, search.chosen[k].crf) for k, c in chains.items()}
    plan = CodecPlan(planned, source="sample", sample=tuple(sample), rates=search.to_json())
    return plan, blobs


def plan_rates(
    preset: Preset,
    episodes: Sequence[Mapping[str, np.ndarray]],
    *,
    sample: Sequence[str] = (),
    engine: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
) -> CodecPlan | None:
    """The rate plan an ``"auto"`` conversion gives ``preset`` on sample ``episodes``
    (``{key: array}``; only the camera keys :meth:`Preset.rate_chain` tunes are read), or
    ``None`` when the preset has no ``psnr_target`` or the episodes no such camera.

    Each key's crf is searched on the streams of all ``episodes`` (the encodes on
    ``engine``); the plan records the measurements (``plan.rates``).
    """
    where: dict[str, Any] = {"engine": engine, "workers": workers, "ray_address": ray_address}
    return _rate_search(preset, episodes, sample, where)[0]


_RAW = StreamPolicy(((Bytes(),),), select="first")


def _probe_preset(preset: Preset) -> Preset:
    """``preset`` with every lossy policy storing its stream raw: a sample episode's
    frames come back for the rate search, every other key encoded as ``preset`` does."""
    keys = {k: p if p.lossless else _RAW for k, p in preset.keys.items()}
    rgb = preset.rgb if preset.rgb.lossless else _RAW
    return dataclasses.replace(preset, rgb=rgb, keys=keys, plan=None)


def _sample_rate_plan(
    fn: Callable[[Job], Any],
    jobs: Sequence[Job],
    picks: Sequence[int],
    preset: Preset,
    label: Callable[[Job], str],
    where: Mapping[str, Any],
) -> tuple[CodecPlan | None, dict[int, Any], bool]:
    """The rate plan on the sample jobs ``picks``; per sample job whose every lossy
    stream the plan covers, its result as encoding it with the plan would give; and
    whether some image key of the sample searches (so a vote on it is still due)."""
    probe = _probe_preset(preset)
    probed = list(run_in_order(fn, [(*jobs[i][:3], probe) for i in picks], **where))
    votes = any(
        stream_kind(a.spec) in PLANNED_KINDS and preset.base_policy(k, a.spec).searches
        for enc, _ in probed
        for k, a in enc.arrays.items()
    )
    raw = [
        {k for k, a in enc.arrays.items() if not preset.base_policy(k, a.spec).lossless}
        for enc, _ in probed
    ]
    frames = [
        {k: decode_chain(_RAW.candidates[0], enc.arrays[k].data, enc.arrays[k].spec) for k in r}
        for (enc, _), r in zip(probed, raw, strict=True)
    ]
    plan, blobs = _rate_search(preset, frames, [label(jobs[i]) for i in picks], where)
    chains = {} if plan is None else plan.chains
    done: dict[int, Any] = {}
    for e, (i, (enc, seconds)) in enumerate(zip(picks, probed, strict=True)):
        if not raw[e] <= set(chains):
            continue  # another lossy stream: the episode is encoded with the plan later
        arrays = {
            k: EncodedArray(a.spec, chains[k], blobs[k, crf_of(chains[k]), e]) if k in chains else a
            for k, a in enc.arrays.items()
        }
        done[i] = (dataclasses.replace(enc, arrays=arrays), seconds)
    return plan, done, votes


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
        return _recorded_run(preset, recorded.plan, jobs, label)
    if not (preset.searches or preset.allocates):
        return PlannedRun(preset, None)
    if existing is not None and len(existing):  # no recorded plan: follow its episodes
        plan = plan_from_dataset(existing, preset)
        if not plan.chains and not preset.searches:
            return PlannedRun(preset, None)  # e.g. lossy written without a plan: its crf
        return PlannedRun(preset.with_plan(plan) if plan.chains else preset, plan)
    picks = sample_indices(len(jobs), plan_episodes)
    if not picks:
        return PlannedRun(preset, None)
    where: dict[str, Any] = {"engine": engine, "workers": workers, "ray_address": ray_address}
    rates: CodecPlan | None = None
    done: dict[int, Any] = {}
    votes = preset.searches
    if preset.allocates:
        rates, done, votes = _sample_rate_plan(fn, jobs, picks, preset, label, where)
    if not votes:
        return PlannedRun(preset if rates is None else preset.with_plan(rates), rates, done)
    base = preset if rates is None else preset.with_plan(rates)
    sample = [(*jobs[i][:3], base) for i in picks]
    results = list(run_in_order(fn, sample, **where))
    won = [{k: (a.spec, a.chain) for k, a in enc.arrays.items()} for enc, _ in results]
    plan = choose_plan(preset, won, source="sample", sample=[label(j) for j in sample])
    if rates is not None:  # the sample: searched, its allocated keys at their crf
        plan = dataclasses.replace(plan, chains={**rates.chains, **plan.chains}, rates=rates.rates)
    done = dict(zip(picks, results, strict=True))
    if not plan.chains:  # no image stream to plan: every episode searches its own
        return PlannedRun(preset, None, done)
    return PlannedRun(preset.with_plan(plan), plan, done)


def _recorded_run(
    preset: Preset, plan: CodecPlan, jobs: Sequence[Job], label: Callable[[Job], str]
) -> PlannedRun:
    """Resume with the plan the destination records: sample episodes still to encode
    are searched as the first run searched them (with the allocated crfs of a rate plan,
    which a rate-only plan's sample was simply encoded with)."""
    names = set(plan.sample) if plan.source == "sample" and plan.votes else set()
    searched = frozenset(i for i, job in enumerate(jobs) if label(job) in names)
    base = preset.with_plan(plan.rate_part()) if plan.rate_keys else preset
    return PlannedRun(preset.with_plan(plan), plan, searched=searched, base=base)
