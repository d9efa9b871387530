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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from knonik_torchrl.errors import CodecError, UnknownCodecError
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
from knonik_torchrl.format.spec import ArraySpec, stream_kind

__all__ = [
    "StreamPolicy",
    "Preset",
    "register_preset",
    "get_preset",
    "registered_presets",
    "ARRAY_CANDIDATES",
]

_KINDS = ("rgb", "gray", "depth", "array")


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


@dataclass(frozen=True)
class Preset:
    """Codec policies per stream kind (``rgb``/``gray``/``depth``/``array``) and per key."""

    name: str
    rgb: StreamPolicy = field(default_factory=lambda: StreamPolicy(ARRAY_CANDIDATES))
    gray: StreamPolicy = field(default_factory=lambda: StreamPolicy(ARRAY_CANDIDATES))
    depth: StreamPolicy = field(default_factory=lambda: StreamPolicy(ARRAY_CANDIDATES))
    array: StreamPolicy = field(default_factory=lambda: StreamPolicy(ARRAY_CANDIDATES))
    keys: Mapping[str, StreamPolicy] = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        for kind in ("gray", "depth", "array"):
            if not getattr(self, kind).lossless:
                raise CodecError(
                    f"preset {self.name!r}: the {kind!r} policy holds a lossy codec chain; "
                    "non-image arrays must stay bit-exact, use lossy codecs for 'rgb' only"
                )

    def policy_for(self, key: str, spec: ArraySpec) -> StreamPolicy:
        """The policy for ``key`` (a per-key override, else by :func:`stream_kind`)."""
        if key in self.keys:
            return self.keys[key]
        policy: StreamPolicy = getattr(self, stream_kind(spec))
        return policy

    @property
    def lossless(self) -> bool:
        return all(getattr(self, k).lossless for k in _KINDS) and all(
            p.lossless for p in self.keys.values()
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            **{kind: getattr(self, kind).to_json() for kind in _KINDS},
            "keys": {k: p.to_json() for k, p in self.keys.items()},
        }

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> Preset:
        return cls(
            name=obj["name"],
            description=obj.get("description", ""),
            keys={k: StreamPolicy.from_json(v) for k, v in obj.get("keys", {}).items()},
            **{kind: StreamPolicy.from_json(obj[kind]) for kind in _KINDS if kind in obj},
        )


_PRESETS: dict[str, Preset] = {}


def register_preset(preset: Preset) -> Preset:
    """Make ``preset`` available by name to :class:`DatasetWriter` and ``encode_episode``."""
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
# 4:4:4 beats 4:2:0 at equal size for this content, and tune=psnr gains ~0.7 dB.
register_preset(
    Preset(
        "lossy",
        rgb=StreamPolicy(
            ((X264(crf=23.0, pix_fmt_name="yuv444p", preset="veryslow", tune="psnr"),),),
            select="first",
        ),
        gray=StreamPolicy(_LOSSLESS_PLANE),
        depth=StreamPolicy(_LOSSLESS_PLANE),
        description="4:4:4 H.264, about 39 dB PSNR, for cameras; other arrays bit-exact",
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
