"""Turn a mapping of arrays into an :class:`EncodedEpisode` with a preset (pure, picklable)."""

from __future__ import annotations

import unicodedata
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from knonik_torchrl.errors import InvalidEpisodeError, KnonikError
from knonik_torchrl.format.codecs import CodecChain
from knonik_torchrl.format.codecs.lowdim import encode_episode_columns
from knonik_torchrl.format.codecs.rank import shortlist
from knonik_torchrl.format.episode import EncodedArray, EncodedEpisode, _align, dumps_json
from knonik_torchrl.format.presets import Preset, StreamPolicy, get_preset
from knonik_torchrl.format.spec import ArraySpec, stream_kind, validate_arrays

__all__ = [
    "MAX_KEY_BYTES",
    "MAX_KEY_PART_BYTES",
    "RESERVED_KEYS",
    "check_key_layout",
    "check_metadata",
    "encode_episode",
    "key_layout_problems",
]

#: Top-level names the storage adds to every sampled TensorDict, so a stored key under
#: one of them would be overwritten: ``KnonikStorage.get`` sets ``"episode"`` and
#: ``"step"``, the window sampler's info holds ``"mask"``, and TorchRL's replay buffer
#: writes ``"index"`` (and ``"index_generation"`` when its writer tracks generations).
#: ``storages.episodes.BOOKKEEPING_KEYS`` (what ``extend()`` drops) is the same set.
RESERVED_KEYS = frozenset({"episode", "step", "index", "mask", "index_generation"})

#: Longest key, in UTF-8 bytes: file names made from a key (the decoded cache's
#: ``<key><suffix>.npy``) stay well below the usual 255-byte name limit.
MAX_KEY_BYTES = 100

#: Longest ``/``-separated component of a key, in UTF-8 bytes.
MAX_KEY_PART_BYTES = 64


def _bad_char(part: str) -> str | None:
    for ch in part:
        category = unicodedata.category(ch)
        if category == "Cc":
            return f"control character {ch!r}"
        if category == "Cs":
            return f"unpaired surrogate {ch!r}"
    return None


def key_layout_problems(keys: Iterable[object]) -> list[str]:
    """Why the storage could not return ``keys`` unchanged, one sentence per problem.

    A key is a ``/``-separated path that the storage returns as a nested TensorDict key
    and that caches turn into file names, so each key must be a non-empty string of
    non-empty components other than ``.`` and ``..``, without control characters, at
    most :data:`MAX_KEY_BYTES` long (components :data:`MAX_KEY_PART_BYTES`), outside
    :data:`RESERVED_KEYS`, and no key may also be a prefix of another (``"obs"`` and
    ``"obs/rgb"``: a nested TensorDict cannot hold both).

    Examples:
        >>> key_layout_problems(["actions", "obs/rgb"])
        []
        >>> for problem in key_layout_problems(["obs", "obs/rgb", "step"]):
        ...     print(problem)
        key 'step': 'step' is a name the storage adds to every sample (reserved: episode, index, index_generation, mask, step); rename it, e.g. to 'data/step'
        keys 'obs' and 'obs/rgb': 'obs' is an array and also a prefix of 'obs/rgb', which a nested TensorDict cannot hold; rename one, e.g. 'obs' to 'obs/value'
    """  # noqa: E501
    problems: list[str] = []
    valid: list[str] = []
    for key in keys:
        if not isinstance(key, str):
            problems.append(f"key {key!r}: expected a str, got {type(key).__name__}")
            continue
        parts = key.split("/")
        if any(part == "" for part in parts):
            problems.append(
                f"key {key!r}: empty path component (leading, trailing or doubled '/'); use a "
                "path such as 'obs/agentview_rgb'"
            )
            continue
        dots = next((part for part in parts if part in (".", "..")), None)
        if dots is not None:
            problems.append(
                f"key {key!r}: component {dots!r} is not allowed (keys become file names); "
                "rename it"
            )
            continue
        bad = next((b for b in map(_bad_char, parts) if b is not None), None)
        if bad is not None:
            problems.append(
                f"key {key!r}: {bad} cannot be stored and returned unchanged; use printable "
                "characters"
            )
            continue
        size = len(key.encode("utf-8"))
        if size > MAX_KEY_BYTES:
            problems.append(
                f"key {key[:40]!r}...: {size} bytes in UTF-8, longer than the {MAX_KEY_BYTES}-"
                "byte limit (file names are made from keys); use a shorter key"
            )
            continue
        long_part = next((p for p in parts if len(p.encode("utf-8")) > MAX_KEY_PART_BYTES), None)
        if long_part is not None:
            problems.append(
                f"key {key!r}: component {long_part[:40]!r}... is "
                f"{len(long_part.encode('utf-8'))} bytes in UTF-8, longer than the "
                f"{MAX_KEY_PART_BYTES}-byte limit; use a shorter name"
            )
            continue
        if parts[0] in RESERVED_KEYS:
            problems.append(
                f"key {key!r}: {parts[0]!r} is a name the storage adds to every sample "
                f"(reserved: {', '.join(sorted(RESERVED_KEYS))}); rename it, e.g. to "
                f"'data/{key}'"
            )
            continue
        valid.append(key)
    present = set(valid)
    for key in valid:
        parts = key.split("/")
        for n in range(1, len(parts)):
            prefix = "/".join(parts[:n])
            if prefix in present:
                problems.append(
                    f"keys {prefix!r} and {key!r}: {prefix!r} is an array and also a prefix "
                    f"of {key!r}, which a nested TensorDict cannot hold; rename one, e.g. "
                    f"{prefix!r} to '{prefix}/value'"
                )
                break
    return problems


def check_key_layout(
    keys: Iterable[object],
    *,
    where: str | None = None,
    error: type[KnonikError] = InvalidEpisodeError,
) -> None:
    """Raise ``error`` (naming ``where`` and the key) if :func:`key_layout_problems` finds any.

    Examples:
        >>> check_key_layout(["obs/rgb", "actions"])
        >>> check_key_layout(["episode"], where="/data/ds")
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.InvalidEpisodeError: /data/ds: key 'episode': 'episode' is a name the storage adds to every sample (reserved: episode, index, index_generation, mask, step); rename it, e.g. to 'data/episode'
    """  # noqa: E501
    problems = key_layout_problems(keys)
    if problems:
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        prefix = "" if where is None else f"{where}: "
        raise error(f"{prefix}{problems[0]}{more}")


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


def _encode_exact(policy: StreamPolicy, key: str, array: np.ndarray) -> tuple[CodecChain, bytes]:
    """An exact low-dim key: the policy's candidates ranked by a quick proxy
    (:func:`~knonik_torchrl.format.codecs.rank.shortlist`), only the best encoded fully."""
    if policy.searches:
        policy = StreamPolicy(shortlist(policy.candidates, array), select=policy.select)
    return policy.encode(key, array)


def encode_episode(
    arrays: Mapping[str, np.ndarray],
    *,
    preset: str | Preset = "lossless",
    metadata: Mapping[str, Any] | None = None,
) -> EncodedEpisode:
    """Validate and encode one episode; nothing is written.

    Pure and picklable in and out, so it can run in worker processes (multiprocessing,
    Ray) while a single :class:`~knonik_torchrl.format.DatasetWriter` commits the results.
    Columns of exactly stored low-dim arrays that repeat, bit for bit, a column of an
    earlier such key (or of the same key), or never change, are stored once where that
    is smaller (the ``alias`` / ``constant`` codecs, :mod:`~knonik_torchrl.format.codecs.
    lowdim`; such an episode is written as format version 2).

    Args:
        arrays: key (``"obs/agentview_rgb"``) -> array; all share the leading time dimension.

    Keyword Args:
        preset: a registered preset name or a :class:`~knonik_torchrl.format.Preset`.
        metadata: JSON-serialisable dict stored with the episode.

    Returns:
        The encoded episode (lossless chains already verified by decoding).

    Raises:
        InvalidEpisodeError: empty, ragged, unsupported dtype, bad key, a key layout the
            storage cannot return unchanged (:func:`check_key_layout`) or bad metadata.
        UnknownCodecError: unknown preset name.
        CodecError: no candidate codec could encode a stream.

    Examples:
        >>> enc = encode_episode({"actions": np.zeros((5, 7))}, preset="lossless")
        >>> enc.length, enc.raw_nbytes, enc.nbytes < enc.raw_nbytes
        (5, 280, True)
    """
    checked = validate_arrays(arrays)
    check_key_layout(checked)
    meta = check_metadata(metadata)
    chosen = get_preset(preset)
    policies = {key: chosen.policy_for(key, ArraySpec.of(a)) for key, a in checked.items()}
    # low-dim: columns repeating another (exact) key's column or constant are stored once
    exact_arrays = {
        key: a
        for key, a in checked.items()
        if stream_kind(ArraySpec.of(a)) == "array" and policies[key].lossless
    }
    columns = encode_episode_columns(
        exact_arrays, lambda key, a: _encode_exact(policies[key], key, a), blob_cost=_align
    )
    encoded: dict[str, EncodedArray] = {}
    for key, array in checked.items():
        spec = ArraySpec.of(array)
        if key in columns:
            chain, data = columns[key]
        elif key in exact_arrays:
            chain, data = _encode_exact(policies[key], key, array)
        else:
            chain, data = policies[key].encode(key, array)
        encoded[key] = EncodedArray(spec=spec, chain=chain, data=data)
    length = next(iter(checked.values())).shape[0]
    return EncodedEpisode(length=int(length), arrays=encoded, preset=chosen.name, metadata=meta)
