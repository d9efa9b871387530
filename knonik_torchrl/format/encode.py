"""Turn a mapping of arrays into an :class:`EncodedEpisode` with a preset (pure, picklable)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from knonik_torchrl.errors import InvalidEpisodeError
from knonik_torchrl.format.episode import EncodedArray, EncodedEpisode, dumps_json
from knonik_torchrl.format.presets import Preset, get_preset
from knonik_torchrl.format.spec import ArraySpec, validate_arrays

__all__ = ["encode_episode", "check_metadata"]


def check_metadata(metadata: Mapping[str, Any] | None) -> dict[str, Any]:
    """Return ``metadata`` as a JSON-safe dict, or raise :class:`InvalidEpisodeError`."""
    if metadata is None:
        return {}
    if not isinstance(metadata, Mapping):
        raise InvalidEpisodeError(f"metadata: expected a dict, got {type(metadata).__name__}")
    out: dict[str, Any] = {}
    for key, value in metadata.items():
        try:
            import json

            out[str(key)] = json.loads(dumps_json(value))
        except (TypeError, ValueError) as exc:
            raise InvalidEpisodeError(
                f"metadata key {key!r}: value of type {type(value).__name__} is not JSON "
                f"serialisable ({exc}); store numbers, strings, lists or dicts"
            ) from None
    return out


def encode_episode(
    arrays: Mapping[str, np.ndarray],
    *,
    preset: str | Preset = "lossless",
    metadata: Mapping[str, Any] | None = None,
) -> EncodedEpisode:
    """Validate and encode one episode; nothing is written.

    Pure and picklable in and out, so it can run in worker processes (multiprocessing,
    Ray) while a single :class:`~knonik_torchrl.format.DatasetWriter` commits the results.

    Args:
        arrays: key (``"obs/agentview_rgb"``) -> array; all share the leading time dimension.

    Keyword Args:
        preset: a registered preset name or a :class:`~knonik_torchrl.format.Preset`.
        metadata: JSON-serialisable dict stored with the episode.

    Returns:
        The encoded episode (lossless chains already verified by decoding).

    Raises:
        InvalidEpisodeError: empty, ragged, unsupported dtype, bad key or metadata.
        UnknownCodecError: unknown preset name.
        CodecError: no candidate codec could encode a stream.

    Examples:
        >>> enc = encode_episode({"actions": np.zeros((5, 7))}, preset="lossless")
        >>> enc.length, enc.raw_nbytes, enc.nbytes < enc.raw_nbytes
        (5, 280, True)
    """
    checked = validate_arrays(arrays)
    meta = check_metadata(metadata)
    chosen = get_preset(preset)
    encoded: dict[str, EncodedArray] = {}
    for key, array in checked.items():
        spec = ArraySpec.of(array)
        chain, data = chosen.policy_for(key, spec).encode(key, array)
        encoded[key] = EncodedArray(spec=spec, chain=chain, data=data)
    length = next(iter(checked.values())).shape[0]
    return EncodedEpisode(length=int(length), arrays=encoded, preset=chosen.name, metadata=meta)
