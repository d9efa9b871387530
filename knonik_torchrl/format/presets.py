"""Presets as data: which codec chains to try for each kind of stream.

A :class:`Preset` maps each stream kind (``rgb``, ``gray``, ``depth``, ``array``; see
:func:`~knonik_torchrl.format.spec.stream_kind`) and optionally individual keys to a
:class:`StreamPolicy`: a list of candidate codec chains and how to pick among them.
``select="smallest"`` encodes every candidate that accepts the stream and keeps the
smallest; ``select="first"`` keeps the first that accepts it. A lossless candidate is
always decoded and compared bit for bit before it is kept, so a codec that is not
exact on some input (an encoder bug, an odd frame size) falls through to the next one.

Non-image arrays are bit-exact in every preset: a preset whose ``array``, ``gray`` or
``depth`` policy holds a lossy chain is rejected.

A :class:`CodecPlan` fixes the chain of each image key for a whole dataset, so that a
``select="smallest"`` search runs on a few sample episodes (:func:`choose_plan`) instead
of on every one: :meth:`Preset.with_plan` encodes each planned key with its chain first
and falls back to the key's own candidates, in order, only when the planned chain cannot
take the stream or (lossless) does not decode bit for bit. The plan is part of the
preset's JSON, so a dataset's manifest records it.

A lossy preset with a ``psnr_target`` plans rates too: each camera key whose policy is one
chain with a ``crf`` (:func:`~knonik_torchrl.format.rates.rate_codec`) gets its own crf,
chosen on sample episodes so that the mean camera PSNR reaches the target with the fewest
bytes (:mod:`~knonik_torchrl.format.rates`; ``knonik convert``'s ``codec_plan="auto"``).
Without a plan (``DatasetWriter``, online writers) every camera keeps the preset's crf.

Examples:
    >>> from knonik_torchrl.format.codecs import Shuffle, Zstd
    >>> p = Preset("tiny", array=StreamPolicy(((Shuffle(), Zstd(level=3)),)))
    >>> p.policy_for("actions", ArraySpec("float64", (10, 7))).select
    'smallest'
    >>> register_preset(p) is p
    True
    >>> get_preset("tiny").name
    'tiny'
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from knonik_torchrl.errors import CodecError, InvalidArgumentError, UnknownCodecError
from knonik_torchrl.format.codecs import (
    FFV1,
    SVTAV1,
    X264,
    X264RGB,
    YCOCGX264,
    Bytes,
    Codec,
    CodecChain,
    Delta,
    Shuffle,
    Zstd,
    chain_from_json,
    chain_is_lossless,
    chain_to_json,
    check_chain,
    decode_chain,
    encode_chain,
)
from knonik_torchrl.format.codecs.array import Lzma, ZigZag
from knonik_torchrl.format.rates import rate_codec
from knonik_torchrl.format.spec import ArraySpec, stream_kind

__all__ = [
    "StreamPolicy",
    "CodecPlan",
    "PLANNED_KINDS",
    "choose_plan",
    "Preset",
    "register_preset",
    "get_preset",
    "registered_presets",
    "ARRAY_CANDIDATES",
    "LOWDIM_CANDIDATES",
]

_KINDS = ("rgb", "gray", "depth", "array")

#: Stream kinds a :class:`CodecPlan` covers: image streams, whose candidates are video
#: codecs that cost seconds per episode each. Low-dimensional arrays keep their
#: per-episode choice (cheap, and data-dependent).
PLANNED_KINDS = ("rgb", "gray", "depth")


@dataclass(frozen=True)
class StreamPolicy:
    """Candidate codec chains for one kind of stream and how to choose among them."""

    candidates: tuple[CodecChain, ...]
    select: str = "smallest"

    def __post_init__(self) -> None:
        if self.select not in ("smallest", "first"):
            raise CodecError(
                f"StreamPolicy.select must be 'smallest' or 'first', got {self.select!r}"
            )
        if not self.candidates:
            raise CodecError("StreamPolicy needs at least one candidate codec chain")
        object.__setattr__(self, "candidates", tuple(tuple(c) for c in self.candidates))
        for chain in self.candidates:
            check_chain(chain)

    @property
    def lossless(self) -> bool:
        return all(chain_is_lossless(c) for c in self.candidates)

    def to_json(self) -> dict[str, Any]:
        return {"select": self.select, "candidates": [chain_to_json(c) for c in self.candidates]}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> StreamPolicy:
        return cls(
            tuple(chain_from_json(c) for c in obj["candidates"]), obj.get("select", "smallest")
        )

    @property
    def searches(self) -> bool:
        """Whether :meth:`encode` tries several candidates (what a codec plan saves)."""
        return self.select == "smallest" and len(self.candidates) > 1

    def planned(self, key: str, chain: Sequence[Codec], *, camera: bool = True) -> StreamPolicy:
        """``chain`` first, then this policy's other candidates in order (``select="first"``).

        ``camera``: the key is an RGB camera stream, which a lossy preset may code lossy
        (the refusal then suggests one); other streams are bit-exact in every preset.

        Raises:
            CodecError: ``chain`` is lossy and this policy is lossless (a plan cannot
                make a bit-exact stream lossy).
        """
        chain = tuple(chain)
        if self.lossless and not chain_is_lossless(chain):
            fix = " or use a lossy preset" if camera else "; every preset stores it bit-exact"
            raise CodecError(
                f"key {key!r}: the codec plan's chain {_name(chain)} is lossy, but the preset "
                "stores this key bit-exact; plan a lossless chain for it (e.g. "
                f"{_name(self.candidates[0])}){fix}"
            )
        rest = tuple(c for c in self.candidates if c != chain)
        return StreamPolicy((chain, *rest), select="first")

    def encode(self, key: str, array: np.ndarray) -> tuple[CodecChain, bytes]:
        """Encode ``array`` with the chosen candidate; returns ``(chain, data)``.

        Raises:
            CodecError: no candidate accepts the array or round-trips it exactly.
        """
        spec = ArraySpec.of(array)
        best: tuple[CodecChain, bytes] | None = None
        reasons: list[str] = []
        for chain in self.candidates:
            reason = next((r for c in chain if (r := c.accepts(spec)) is not None), None)
            if reason is not None:
                reasons.append(f"{_name(chain)}: {reason}")
                continue
            try:
                data = encode_chain(chain, array)
                if chain_is_lossless(chain):
                    back = decode_chain(chain, data, spec)
                    if back.tobytes() != array.tobytes():
                        raise CodecError("decoded array differs from the input")
            except CodecError as exc:
                reasons.append(f"{_name(chain)}: {exc}")
                continue
            if best is None or len(data) < len(best[1]):
                best = (chain, data)
            if self.select == "first":
                break
        if best is None:
            raise CodecError(
                f"key {key!r}: no candidate codec chain can encode {spec}: {'; '.join(reasons)}"
            )
        return best


def _name(chain: Sequence[Codec]) -> str:
    return "+".join(str(c) for c in chain)


_PLAN_SOURCES = ("user", "sample", "dataset")


@dataclass(frozen=True)
class CodecPlan:
    """The codec chain of each planned key, chosen once for a dataset.

    Attributes:
        chains: key -> the chain its episodes are encoded with.
        source: ``"sample"`` (:func:`choose_plan` on sample episodes), ``"dataset"``
            (the chains a dataset's episodes already use) or ``"user"`` (given).
        sample: what the plan was chosen on (episode names), for the record.
        votes: key -> chain (``str`` of it) -> sample episodes whose search it won.
        rates: for keys whose crf was allocated on the sample (a rate plan), the
            search's record (:meth:`~knonik_torchrl.format.rates.RateSearch.to_json`:
            the target, per key the chosen crf and every ``[crf, bytes, mean PSNR]``
            measured); ``{}`` otherwise. The sample episodes of a rate plan are
            written with the plan (not searched).

    Examples:
        >>> plan = CodecPlan.from_chains({"obs/rgb": ["ffv1"]})
        >>> plan.chains["obs/rgb"]
        (FFV1(level=3, gop=0, slices=1, coder='range_tab'),)
        >>> CodecPlan.from_json(plan.to_json()) == plan
        True
    """

    chains: Mapping[str, CodecChain]
    source: str = "user"
    sample: tuple[str, ...] = ()
    votes: Mapping[str, Mapping[str, int]] = field(default_factory=dict)
    rates: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.source not in _PLAN_SOURCES:
            raise CodecError(
                f"CodecPlan.source must be one of {list(_PLAN_SOURCES)}, got {self.source!r}"
            )
        object.__setattr__(self, "chains", {str(k): tuple(c) for k, c in self.chains.items()})
        object.__setattr__(self, "sample", tuple(str(s) for s in self.sample))
        for chain in self.chains.values():
            check_chain(chain)

    @classmethod
    def from_chains(cls, chains: Mapping[str, Any], *, source: str = "user") -> CodecPlan:
        """A plan from ``{key: chain}``, each chain a list of codec names or
        ``{"name", "configuration"}`` objects (what ``--codec-plan JSON`` takes).

        Raises:
            CodecError: not a mapping of keys to codec chains, or a chain is invalid.
            UnknownCodecError: a codec name is not registered.
        """
        if not isinstance(chains, Mapping):
            raise CodecError(
                f"codec plan: expected an object mapping keys to codec chains, e.g. "
                f'{{"obs/agentview_rgb": ["ycocg_x264"]}}, got {type(chains).__name__}'
            )
        parsed: dict[str, CodecChain] = {}
        for key, chain in chains.items():
            if isinstance(chain, (str, Mapping)):
                chain = [chain]
            if not isinstance(chain, Sequence) or not chain:
                raise CodecError(
                    f"codec plan: key {key!r}: expected a list of codecs (names or "
                    f'{{"name", "configuration"}} objects), got {chain!r}'
                )
            parsed[str(key)] = chain_from_json(chain)
        return cls(parsed, source=source)

    def to_json(self) -> dict[str, Any]:
        rates = {"rates": dict(self.rates)} if self.rates else {}
        return {
            "chains": {k: chain_to_json(c) for k, c in self.chains.items()},
            "source": self.source,
            "sample": list(self.sample),
            "votes": {k: dict(v) for k, v in self.votes.items()},
            **rates,
        }

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> CodecPlan:
        plan = cls.from_chains(obj["chains"], source=obj.get("source", "user"))
        votes = {
            str(k): {str(c): int(n) for c, n in v.items()} for k, v in obj.get("votes", {}).items()
        }
        return dataclasses.replace(
            plan, sample=tuple(obj.get("sample", ())), votes=votes, rates=obj.get("rates", {})
        )

    @property
    def rate_keys(self) -> tuple[str, ...]:
        """The keys whose crf the plan allocated (:attr:`rates`)."""
        return tuple(k for k in self.chains if k in self.rates.get("keys", {}))

    def rate_part(self) -> CodecPlan:
        """This plan restricted to its :attr:`rate_keys` (what its sample was encoded with)."""
        chains = {k: self.chains[k] for k in self.rate_keys}
        return dataclasses.replace(self, chains=chains, votes={})

    def describe(self) -> str:
        """One line per key: its chain and, for a chosen plan, the votes it had.

        Examples:
            >>> print(CodecPlan.from_chains({"obs/rgb": ["ffv1"]}).describe())
            obs/rgb: ffv1(level=3)
        """
        lines = []
        keys = self.rates.get("keys", {})
        for key, chain in self.chains.items():
            votes = self.votes.get(key, {})
            won = votes.get(_name(chain))
            note = f" (won {won} of {sum(votes.values())} sample episodes)" if votes else ""
            if key in keys:
                rate = keys[key]
                psnr = next(p for c, _, p in rate["measured"] if c == rate["crf"])
                note = f" (allocated: {psnr:.2f} dB on {rate['streams']} sample episodes)"
            lines.append(f"{key}: {_name(chain)}{note}")
        if keys:
            mean, target = self.rates["mean_psnr_db"], self.rates["target_psnr_db"]
            short = "" if mean >= target - 1e-9 else ", not reached at the lowest crfs searched"
            lines.append(
                f"mean camera PSNR {mean:.2f} dB on the sample (target {target:.2f} dB{short})"
            )
        return "\n".join(lines)


def choose_plan(
    preset: Preset,
    episodes: Sequence[Mapping[str, tuple[ArraySpec, CodecChain]]],
    *,
    source: str = "sample",
    sample: Sequence[str] = (),
) -> CodecPlan:
    """The plan a full search would pick most often: per image key whose policy searches
    (:attr:`StreamPolicy.searches`), the chain that won the most of ``episodes``; a tie
    goes to the candidate listed first.

    Args:
        preset: the preset whose policies were searched.
        episodes: per episode, ``{key: (spec of the array, chain the search kept)}``
            (e.g. from :func:`~knonik_torchrl.format.encode_episode` with ``preset``).

    Keyword Args:
        source: recorded in the plan (``"sample"`` or ``"dataset"``).
        sample: names of the episodes, recorded in the plan.

    Examples:
        >>> spec = ArraySpec("uint8", (8, 16, 16, 3))
        >>> won = [{"cam": (spec, (FFV1(),))}, {"cam": (spec, (Bytes(), Zstd(19)))},
        ...        {"cam": (spec, (FFV1(),))}]
        >>> choose_plan(get_preset("lossless"), won).chains["cam"]
        (FFV1(level=3, gop=0, slices=1, coder='range_tab'),)
    """
    votes: dict[str, Counter[CodecChain]] = {}
    order: dict[str, list[CodecChain]] = {}
    for episode in episodes:
        for key, (spec, chain) in episode.items():
            if stream_kind(spec) not in PLANNED_KINDS:
                continue
            policy = preset.base_policy(key, spec)
            if not policy.searches:
                continue
            votes.setdefault(key, Counter())[tuple(chain)] += 1
            order[key] = list(policy.candidates)
    chains: dict[str, CodecChain] = {}
    for key, counts in votes.items():
        rank = {c: i for i, c in enumerate(order[key])}
        chains[key] = min(counts, key=lambda c: (-counts[c], rank.get(c, len(rank))))
    return CodecPlan(
        chains,
        source=source,
        sample=tuple(sample),
        votes={k: {_name(c): n for c, n in v.items()} for k, v in votes.items()},
    )


# Exactly invertible chains for low-dimensional arrays; trying all is cheap.
ARRAY_CANDIDATES: tuple[CodecChain, ...] = (
    (Bytes(), Zstd(19)),
    (Shuffle(), Zstd(19)),
    (Shuffle(order="F"), Zstd(19)),
    (Delta(), Shuffle(), Zstd(19)),
    (Delta(), Shuffle(order="F"), Zstd(19)),
    (Delta(op="xor"), Shuffle(order="F"), Zstd(19)),
    (Delta(), Bytes(order="F"), Zstd(19)),
)

# The ``array`` kind (low-dim keys): those, plus delta of delta, zigzag and planes from
# the most significant byte, with zstd 19 and with LZMA (0.7% smaller on LIBERO
# ``states``, ~50x slower to decode). encode_episode ranks them at zstd 3 and encodes
# only the best (format/codecs/rank.py); LIBERO-Object low-dim 2.01x (bench_lowdim.py).
_MSB = Shuffle(order="F", msb_first=True)
LOWDIM_CANDIDATES: tuple[CodecChain, ...] = (
    *ARRAY_CANDIDATES,
    (_MSB, Zstd(19)),
    (_MSB, Lzma()),
    (Bytes(), Lzma()),
    (Bytes(order="F"), Lzma()),
    (Delta(), ZigZag(), _MSB, Zstd(19)),
    (Delta(), ZigZag(), _MSB, Lzma()),
    (Delta(), Delta(), ZigZag(), Shuffle(order="F"), Zstd(19)),
    (Delta(), Delta(), ZigZag(), Shuffle(order="F"), Lzma()),
    (Delta(), Delta(), ZigZag(), _MSB, Zstd(19)),
    (Delta(), Delta(), ZigZag(), _MSB, Lzma()),
)


@dataclass(frozen=True)
class Preset:
    """Codec policies per stream kind (``rgb``/``gray``/``depth``/``array``) and per key.

    ``psnr_target`` (dB), for a lossy preset: the mean camera PSNR an ``"auto"`` codec
    plan allocates each camera's crf for (:attr:`allocates`; the plan's sample is held
    to it, so choose it a little above the quality promised on other episodes);
    ``psnr_floor`` (dB): no camera key's mean PSNR on the sample below it. ``None``:
    no rate plan, every camera keeps its chain's crf.
    """

    name: str
    rgb: StreamPolicy = field(default_factory=lambda: StreamPolicy(ARRAY_CANDIDATES))
    gray: StreamPolicy = field(default_factory=lambda: StreamPolicy(ARRAY_CANDIDATES))
    depth: StreamPolicy = field(default_factory=lambda: StreamPolicy(ARRAY_CANDIDATES))
    array: StreamPolicy = field(default_factory=lambda: StreamPolicy(LOWDIM_CANDIDATES))
    keys: Mapping[str, StreamPolicy] = field(default_factory=dict)
    description: str = ""
    plan: CodecPlan | None = None
    psnr_target: float | None = None
    psnr_floor: float | None = None

    def __post_init__(self) -> None:
        for field_name in ("psnr_target", "psnr_floor"):
            value = getattr(self, field_name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if value is not None and not (ok and math.isfinite(value) and value > 0):
                raise CodecError(
                    f"preset {self.name!r}: {field_name} must be a positive number of dB "
                    f"(e.g. 39.25) or None, got {value!r}"
                )
        for kind in ("gray", "depth", "array"):
            if not getattr(self, kind).lossless:
                raise CodecError(
                    f"preset {self.name!r}: the {kind!r} policy holds a lossy codec chain; "
                    "non-image arrays must stay bit-exact, use lossy codecs for 'rgb' only"
                )
        chains = {} if self.plan is None or not self.lossless else self.plan.chains
        lossy = [(k, c) for k, c in chains.items() if not chain_is_lossless(c)]
        if lossy:
            raise CodecError(
                f"preset {self.name!r}: the codec plan gives key {lossy[0][0]!r} the lossy "
                f"chain {_name(lossy[0][1])}, but the preset is lossless; plan a lossless "
                "chain for it or use a lossy preset"
            )

    def base_policy(self, key: str, spec: ArraySpec) -> StreamPolicy:
        """The policy for ``key`` without the plan (a per-key override, else by kind)."""
        if key in self.keys:
            return self.keys[key]
        policy: StreamPolicy = getattr(self, stream_kind(spec))
        return policy

    def policy_for(self, key: str, spec: ArraySpec) -> StreamPolicy:
        """The policy for ``key``: :meth:`base_policy`, led by the plan's chain if planned."""
        policy = self.base_policy(key, spec)
        if self.plan is not None and key in self.plan.chains:
            camera = key not in self.keys and stream_kind(spec) == "rgb"
            return policy.planned(key, self.plan.chains[key], camera=camera)
        return policy

    def with_plan(self, plan: CodecPlan | None) -> Preset:
        """This preset with ``plan`` (``None``: without one); same name."""
        return dataclasses.replace(self, plan=plan)

    def rate_chain(self, key: str, spec: ArraySpec) -> CodecChain | None:
        """The chain whose crf a rate plan allocates for ``key``: with a ``psnr_target``,
        a camera (``rgb``) key whose policy is one chain with a single lossy crf codec
        (:func:`~knonik_torchrl.format.rates.rate_codec`); else ``None``.

        Examples:
            >>> cam = ArraySpec("uint8", (8, 128, 128, 3))
            >>> get_preset("lossy").rate_chain("obs/agentview_rgb", cam)[0].crf
            23.5
            >>> get_preset("lossy-fast").rate_chain("obs/agentview_rgb", cam) is None
            True
        """
        if self.psnr_target is None or stream_kind(spec) != "rgb":
            return None
        policy = self.base_policy(key, spec)
        if len(policy.candidates) != 1 or rate_codec(policy.candidates[0]) is None:
            return None
        return policy.candidates[0]

    @property
    def allocates(self) -> bool:
        """Whether an ``"auto"`` codec plan allocates camera crfs (:meth:`rate_chain`)."""
        policies = [self.rgb, *self.keys.values()]
        return self.psnr_target is not None and any(
            len(p.candidates) == 1 and rate_codec(p.candidates[0]) is not None for p in policies
        )

    @property
    def searches(self) -> bool:
        """Whether some image policy tries several candidates, so a plan would save work."""
        kinds = [getattr(self, k) for k in PLANNED_KINDS]
        return any(p.searches for p in [*kinds, *self.keys.values()])

    @property
    def lossless(self) -> bool:
        return all(getattr(self, k).lossless for k in _KINDS) and all(
            p.lossless for p in self.keys.values()
        )

    def to_json(self) -> dict[str, Any]:
        plan = {} if self.plan is None else {"codec_plan": self.plan.to_json()}
        rates = {f: getattr(self, f) for f in ("psnr_target", "psnr_floor") if getattr(self, f)}
        return {
            "name": self.name,
            "description": self.description,
            **{kind: getattr(self, kind).to_json() for kind in _KINDS},
            "keys": {k: p.to_json() for k, p in self.keys.items()},
            **rates,
            **plan,
        }

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> Preset:
        plan = obj.get("codec_plan")
        return cls(
            name=obj["name"],
            description=obj.get("description", ""),
            keys={k: StreamPolicy.from_json(v) for k, v in obj.get("keys", {}).items()},
            plan=None if plan is None else CodecPlan.from_json(plan),
            psnr_target=obj.get("psnr_target"),
            psnr_floor=obj.get("psnr_floor"),
            **{kind: StreamPolicy.from_json(obj[kind]) for kind in _KINDS if kind in obj},
        )


_PRESETS: dict[str, Preset] = {}


_BUILTIN: frozenset[str] = frozenset()  # set after the built-ins are registered


def register_preset(preset: Preset, *, replace: bool = False) -> Preset:
    """Make ``preset`` available by name to :class:`DatasetWriter` and ``encode_episode``.

    Registering the same preset again is a no-op.

    Raises:
        InvalidArgumentError: the name is a built-in preset's (``lossless`` and the others:
            a dataset of that name would hold other codecs than another process writes
            with), or another preset's of this process unless ``replace=True``.
    """
    known = _PRESETS.get(preset.name)
    if known is not None and known != preset:
        if preset.name in _BUILTIN:
            raise InvalidArgumentError(
                f"register_preset: {preset.name!r} is a built-in preset; give yours another "
                "name (dataclasses.replace(preset, name=...)), so that datasets written "
                "with the built-in keep meaning the same codecs")
        if not replace:
            raise InvalidArgumentError(
                f"register_preset: a preset named {preset.name!r} with another configuration "
                "is registered already; pass replace=True to replace it")
    _PRESETS[preset.name] = preset
    return preset


def registered_presets() -> list[str]:
    return sorted(_PRESETS)


def get_preset(preset: str | Preset) -> Preset:
    """The preset named ``preset`` (or ``preset`` itself).

    Raises:
        UnknownCodecError: no preset has that name.
    """
    if isinstance(preset, Preset):
        return preset
    try:
        return _PRESETS[preset]
    except KeyError:
        raise UnknownCodecError(
            f"unknown preset {preset!r}: expected one of {', '.join(registered_presets())}, "
            "or register your own with register_preset(Preset(...))"
        ) from None


_LOSSLESS_IMAGE = (
    (YCOCGX264(preset="veryslow"),),
    (X264RGB(preset="veryslow"),),
    (FFV1(),),
    (Bytes(), Zstd(19)),
)
_LOSSLESS_PLANE = ((FFV1(),), (Bytes(), Zstd(19)), (Delta(), Bytes(), Zstd(19)))

register_preset(
    Preset(
        "lossless",
        rgb=StreamPolicy(_LOSSLESS_IMAGE),
        gray=StreamPolicy(_LOSSLESS_PLANE),
        depth=StreamPolicy(_LOSSLESS_PLANE),
        description="every key bit-exact; per stream the smallest verified candidate",
    )
)
# Lossy settings measured on LIBERO-Object 128x128 frames (benchmarks/bench_codecs.py):
# 4:4:4 beats 4:2:0 at equal size for this content, and tune=psnr gains ~0.7 dB. At equal
# PSNR per camera, 10-bit coding saves 3-6% and a stronger macroblock tree (qcomp 0.5:
# the static background coded once, well) plus finer chroma (offset -2) another 2-5%;
# x265 4:4:4 (slow, tune=psnr) needs 3-10% more bytes, SVT-AV1 (4:2:0) 11-15% more.
# crf 23.5 keeps the mean camera PSNR of the earlier 8-bit crf 23 (+0.1 dB) with ~8%
# fewer camera bytes. Datasets written before keep their recorded 8-bit chains.
# Rate plan (knonik convert): one crf per camera for a mean camera PSNR of 39.2 dB on the
# plan's sample, no camera below 35 dB there. At one crf the eye-in-hand camera costs
# twice agentview's bytes for less PSNR per byte (LIBERO-Object demo_10 x 3, crf 19-28:
# agentview ~0.8 dB and -8% bytes per crf step, eye-in-hand ~0.74 dB and -10.7%), so the
# plan lowers agentview's crf and raises eye-in-hand's (there: 20.75 and 26.25). On 6
# held-out episodes (demo_0/1 of each task) 10.6% fewer camera bytes: 62.2x overall at a
# mean 39.22 dB (agentview 43.2, eye-in-hand 35.2) against 57.9x at 39.16 dB (41.1 /
# 37.2) with one crf; without the floor ~14% at eye-in-hand ~34 dB. 23.5 stays the crf
# of every camera without a plan (DatasetWriter, online writers).
_LOSSY_X264 = X264(
    crf=23.5,
    pix_fmt_name="yuv444p10le",
    preset="veryslow",
    tune="psnr",
    params="qcomp=0.5:chroma-qp-offset=-2",
)
register_preset(
    Preset(
        "lossy",
        rgb=StreamPolicy(((_LOSSY_X264,),), select="first"),
        gray=StreamPolicy(_LOSSLESS_PLANE),
        depth=StreamPolicy(_LOSSLESS_PLANE),
        description="4:4:4 10-bit H.264, about 39 dB PSNR, for cameras; other arrays bit-exact",
        psnr_target=39.2,
        psnr_floor=35.0,
    )
)
register_preset(
    Preset(
        "ultra",
        rgb=StreamPolicy(
            (
                (SVTAV1(crf=45, preset=2),),
                (X264(crf=28.0, pix_fmt_name="yuv420p", preset="veryslow", tune="psnr"),),
            ),
            select="first",
        ),
        gray=StreamPolicy(_LOSSLESS_PLANE),
        depth=StreamPolicy(_LOSSLESS_PLANE),
        description="maximum ratio for cameras (AV1, about 34 dB PSNR); other arrays bit-exact",
    )
)
# For online writers (KnonikStorage(writable=True) fed by a collector), where the encode
# must keep up with collection: one candidate per stream, x264's "veryfast" settings.
# On 500x500 Pendulum frames (one core, a loaded machine): lossless 51 frames/s against
# ~6 for "lossless" (four veryslow candidates), lossy 83 against 25 for "lossy".
register_preset(
    Preset(
        "lossless-fast",
        rgb=StreamPolicy(((X264RGB(preset="veryfast"),),), select="first"),
        gray=StreamPolicy(((FFV1(),),), select="first"),
        depth=StreamPolicy(((FFV1(),),), select="first"),
        description="every key bit-exact; one fast candidate per camera (online writers)",
    )
)
register_preset(
    Preset(
        "lossy-fast",
        rgb=StreamPolicy(
            ((X264(crf=23.0, pix_fmt_name="yuv444p", preset="veryfast", tune="psnr"),),),
            select="first",
        ),
        gray=StreamPolicy(((FFV1(),),), select="first"),
        depth=StreamPolicy(((FFV1(),),), select="first"),
        description="4:4:4 H.264 crf 23 at x264's veryfast settings (online writers)",
    )
)

#: names :func:`register_preset` keeps for the presets above
_BUILTIN = frozenset(_PRESETS)
