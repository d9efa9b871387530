"""What :func:`~knonik_torchrl.envs.convert.convert` checks before it encodes anything.

* the destination (:func:`check_destination`): a dataset, an empty or new directory;
  never a file, a path under a file, or a directory holding something else;
* every source demo against the first one (or the destination's schema), from h5py's
  metadata alone (:func:`check_demo`): a demo the writer would refuse fails before the
  expensive encode, naming its file, demo and key;
* which demos are already converted (:class:`ResumeIndex`): an episode counts as the
  source demo when its ``source_file``, ``demo_id`` **and** ``source_fingerprint``
  (:func:`~knonik_torchrl.envs.hdf5.demo_fingerprint`) match; an episode written before
  fingerprints were recorded matches on ``source_file``, ``demo_id`` and its length.

Errors raised while a demo is read or encoded keep their class and gain a
``'{path}' {demo}: `` prefix (:func:`with_context`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from knonik_torchrl.envs.hdf5 import DemoScan
from knonik_torchrl.errors import (
    DatasetExistsError,
    InvalidEpisodeError,
    KnonikError,
    SchemaMismatchError,
)
from knonik_torchrl.format.encode import key_layout_problems
from knonik_torchrl.format.spec import SUPPORTED_DTYPES, ArraySpec, check_lengths

__all__ = [
    "FINGERPRINT",
    "FILTER_KEYS",
    "Reference",
    "ResumeIndex",
    "check_demo",
    "demo_key",
    "check_destination",
    "check_schema",
    "with_context",
]

#: episode metadata: what identifies the source content (see :class:`ResumeIndex`)
FINGERPRINT = "source_fingerprint"
#: episode metadata: the robomimic filter keys (``mask/<name>``) listing the demo
FILTER_KEYS = "hdf5_filter_keys"


def with_context(exc: BaseException, prefix: str) -> BaseException:
    """``exc`` as the same class with ``prefix`` before its message, or ``exc`` itself.

    Only :class:`~knonik_torchrl.errors.KnonikError` s that are not ``OSError`` s (those
    carry an errno, and name their file already) and whose message does not already
    start with ``prefix`` are rebuilt; raise the result ``from exc``.

    Examples:
        >>> str(with_context(InvalidEpisodeError("empty episode"), "'a.hdf5' demo_7: "))
        "'a.hdf5' demo_7: empty episode"
        >>> e = ValueError("x"); with_context(e, "p: ") is e
        True
    """
    text = str(exc)
    if not isinstance(exc, KnonikError) or isinstance(exc, OSError) or text.startswith(prefix):
        return exc
    try:
        return type(exc)(f"{prefix}{text}")
    except TypeError:  # a subclass with another constructor: keep it as it is
        return exc


# --- destination ---------------------------------------------------------------------
def _dataset_leftover(name: str) -> bool:
    """A name a dataset's own writer leaves behind when it crashed while creating it."""
    from knonik_torchrl.format.dataset import EPISODES_DIR, LOCK_FILE
    from knonik_torchrl.format.io import TEMP_NAME
    from knonik_torchrl.format.manifest import SEGMENTS_DIR

    return name in (LOCK_FILE, EPISODES_DIR, SEGMENTS_DIR) or TEMP_NAME.match(name) is not None


def _refuse_held(where: str, names: Sequence[str], place: str, things: str) -> None:
    """Refuse a destination holding ``names`` besides a crashed creation's leftovers."""
    from knonik_torchrl.format import MANIFEST

    held = sorted(n for n in names if not _dataset_leftover(n))
    if held:
        more = f" and {len(held) - 5} more" if len(held) > 5 else ""
        raise DatasetExistsError(
            f"{where} not a Knonik dataset (no {MANIFEST}) and is not empty: it holds "
            f"{held[:5]}{more}; convert into a new or empty {place}, or move those {things} "
            "away"
        )


def check_destination(dst: Path | str, storage_options: Mapping[str, Any] | None = None) -> None:
    """Refuse a ``dst`` that cannot become a dataset, before anything is read.

    A Knonik dataset (resume/append), a missing path and an empty directory are fine
    (so is one holding only what a crashed creation of a dataset leaves); a URL (``str``)
    is a prefix of an object store, fine when it holds no object (``storage_options``:
    its filesystem's).

    Raises:
        DatasetExistsError: ``dst`` is a file (or a link to one, or a dangling link),
            lies under a file, or is a non-empty directory or prefix that is not a
            dataset; the message names what is there.
    """
    from knonik_torchrl.format import is_dataset

    if isinstance(dst, str):
        _check_remote_destination(dst, storage_options)
        return
    if is_dataset(dst):
        return
    if dst.is_dir():
        _refuse_held(f"{str(dst)!r} is a directory that is", os.listdir(dst), "directory",
                     "files")  # fmt: skip
        return
    if os.path.lexists(dst):
        raise DatasetExistsError(
            f"{str(dst)!r} is an existing file (or link), not a dataset directory; "
            "convert writes a directory: choose another destination or remove the file"
        )
    parent = dst.parent
    while not os.path.lexists(parent) and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise DatasetExistsError(
            f"{str(dst)!r} cannot be created: {str(parent)!r} is a file, not a directory; "
            "choose a destination inside a directory"
        )


def _check_remote_destination(url: str, storage_options: Mapping[str, Any] | None) -> None:
    """:func:`check_destination` for a URL (object stores have no empty directories)."""
    from knonik_torchrl.errors import EpisodeNotFoundError
    from knonik_torchrl.format import is_dataset
    from knonik_torchrl.format.io import get_filesystem

    if is_dataset(url, storage_options=storage_options):
        return
    fs, path = get_filesystem(url, storage_options)
    try:
        names = fs.listdir(path)
    except EpisodeNotFoundError:
        return  # nothing there yet
    _refuse_held(f"{url!r} is", names, "prefix", "objects")


# --- per-demo checks from h5py metadata ----------------------------------------------
@dataclass(frozen=True)
class Reference:
    """The per-step specs every demo must have, and where they come from."""

    specs: Mapping[str, ArraySpec]  # key -> dtype and per-step shape
    where: str  # "the destination's schema" / "'a.hdf5' demo_0 (the first demo)"


def check_schema(
    specs: Mapping[str, ArraySpec], reference: Reference | None, prefix: str
) -> None:
    """Refuse per-step ``specs`` that differ from ``reference`` (keys, dtypes, shapes).

    Raises:
        SchemaMismatchError: ``prefix`` + the key, expected and actual dtype/shape.
    """
    if reference is None:
        return
    want = reference.specs
    if set(specs) != set(want):
        raise SchemaMismatchError(
            f"{prefix}keys differ from {reference.where}: missing "
            f"{sorted(set(want) - set(specs))}, unexpected {sorted(set(specs) - set(want))}; "
            "convert demos with other keys into another dataset"
        )
    for key, spec in specs.items():
        if spec != want[key]:
            raise SchemaMismatchError(
                f"{prefix}key {key!r} has dtype {spec.dtype} with step shape {spec.shape}; "
                f"{reference.where} has dtype {want[key].dtype} with step shape "
                f"{want[key].shape}; convert it into another dataset, or make it match"
            )


def check_demo(path: str, demo: DemoScan, reference: Reference | None) -> int:
    """Check one demo as the writer would, from its h5py specs; returns its length.

    Raises:
        InvalidEpisodeError: no dataset, a non-numeric or scalar dataset, datasets of
            different lengths, zero steps, or a key the storage cannot hold (reserved,
            too long, a prefix of another).
        SchemaMismatchError: keys, dtypes or step shapes differ from ``reference``.
        (every message starts with ``'{path}' {demo}: ``)
    """
    prefix = f"{path!r} {demo.name}: "
    if not demo.specs:
        raise InvalidEpisodeError(
            f"{prefix}the demo group holds no dataset; expected arrays such as 'actions'"
        )
    for key, spec in demo.specs.items():
        if spec.dtype not in SUPPORTED_DTYPES or not spec.shape:
            raise InvalidEpisodeError(
                f"{prefix}key {key!r} has dtype {spec.dtype} and shape {spec.shape}; "
                f"expected a numeric per-step array ({', '.join(SUPPORTED_DTYPES)}) with a "
                "leading time dimension: convert or delete the dataset"
            )
    length = check_lengths(
        demo.lengths, prefix, ": delete the demo group or convert the other demos"
    )
    problems = key_layout_problems(demo.specs)
    if problems:
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise InvalidEpisodeError(f"{prefix}{problems[0]}{more}")
    check_schema(step_specs(demo), reference, prefix)
    return length


def step_specs(demo: DemoScan) -> dict[str, ArraySpec]:
    """Per-step specs (the leading time dimension dropped) of a checked demo."""
    return {k: ArraySpec(s.dtype, s.shape[1:]) for k, s in demo.specs.items()}


# --- resume --------------------------------------------------------------------------
def demo_key(value: Any) -> int | str:
    """A ``demo_id`` as resume compares it: an int as it is (LIBERO's ``demo_<i>``
    index), a str as it is (``"demo_0"``, a LeRobot or user id), any other JSON value as
    its canonical JSON text (metadata is the user's: nothing here may fail on it).

    Examples:
        >>> demo_key(3), demo_key("demo_0"), demo_key([3]), demo_key(True)
        (3, 'demo_0', '[3]', 'true')
    """
    if isinstance(value, str) or (isinstance(value, int) and not isinstance(value, bool)):
        return value
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


@dataclass
class ResumeIndex:
    """The source demos a destination already holds.

    ``decide(source_file, demo_id, fingerprint, length)`` says ``"present"`` (skip it),
    ``"new"`` or ``"differs"`` (an episode has this file name and demo id but other
    content: a different file of the same name; convert it as a new episode).

    Examples:
        >>> r = ResumeIndex()
        >>> r.add({"source_file": "image.hdf5", "demo_id": 0, "source_fingerprint": "h5v1:a"}, 9)
        >>> r.add({"source_file": "old.hdf5", "demo_id": 0}, 12)  # written before fingerprints
        >>> r.decide("image.hdf5", 0, "h5v1:a", 9), r.decide("image.hdf5", 0, "h5v1:b", 9)
        ('present', 'differs')
        >>> r.decide("old.hdf5", 0, "h5v1:c", 12), r.decide("old.hdf5", 0, "h5v1:c", 11)
        ('present', 'differs')
        >>> r.decide("image.hdf5", 1, "h5v1:a", 9)
        'new'
    """

    fingerprints: dict[tuple[str, int | str], set[str]] = field(default_factory=dict)
    lengths: dict[tuple[str, int | str], set[int]] = field(default_factory=dict)  # no print

    @classmethod
    def of(cls, ds: Any) -> ResumeIndex:
        """The demos the dataset ``ds`` holds (from its manifest: no episode is read)."""
        index = cls()
        for i in range(len(ds)):
            info = ds.episode(i)
            index.add(info.metadata, int(info.length))
        return index

    def add(self, metadata: Mapping[str, Any], length: int) -> None:
        if "source_file" not in metadata or "demo_id" not in metadata:
            return
        key = (str(metadata["source_file"]), demo_key(metadata["demo_id"]))
        fingerprint = metadata.get(FINGERPRINT)
        if isinstance(fingerprint, str):
            self.fingerprints.setdefault(key, set()).add(fingerprint)
        else:
            self.lengths.setdefault(key, set()).add(length)

    def decide(
        self, source_file: str, demo_id: Any, fingerprint: str | None, length: int | None
    ) -> str:
        key = (source_file, demo_key(demo_id))
        if fingerprint is not None and fingerprint in self.fingerprints.get(key, ()):
            return "present"
        if length is not None and length in self.lengths.get(key, ()):
            return "present"  # an old dataset: same name, demo id and length
        if key in self.fingerprints or key in self.lengths:
            return "differs"
        return "new"
