"""Read and write LIBERO's published HDF5 layout (robomimic style).

One file per task::

    data/                      attrs: env_name, env_args (JSON), problem_info (JSON),
                               bddl_file_name, bddl_file_content, language_instruction,
                               macros_image_convention, num_demos, total
      demo_<i>/                attrs: num_samples, init_state, (model_file), ...
        actions                (T, 7) float64
        obs/agentview_rgb      (T, H, W, 3) uint8 ... and the other obs/* arrays
        rewards, dones         (T,) uint8
        states                 (T, D) float64 flattened MuJoCo states
        robot_states           (T, 9) float64
        phase                  (T,) int8 (our collector only)

robomimic files may add a top-level ``mask/`` group of filter keys: ``mask/<name>`` is a
1-D array of demo group names (``mask/train``, ``mask/valid``); :func:`scan_file` reads
them and :func:`write_demos` writes them (``masks=``).

Arrays are addressed by flat ``/``-separated keys relative to the demo group
(``"obs/agentview_rgb"``), the key convention of the Knonik format layer.
Writes go to a temporary file renamed into place, so a reader never sees half a file.
A file that h5py cannot open (empty, truncated, not HDF5) is a
:class:`~knonik_torchrl.errors.CorruptEpisodeError` naming it and h5py's reason.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from knonik_torchrl.errors import (
    CorruptEpisodeError,
    DatasetExistsError,
    EpisodeNotFoundError,
    InvalidEpisodeError,
)
from knonik_torchrl.format.spec import SUPPORTED_DTYPES, ArraySpec

__all__ = [
    "DemoScan",
    "FileScan",
    "open_file",
    "scan_file",
    "demo_fingerprint",
    "list_demos",
    "read_demo",
    "read_demo_attrs",
    "read_file_attrs",
    "iter_hdf5_files",
    "write_demos",
    "is_hdf5",
]

_DEMO_RE = re.compile(r"^demo_(\d+)$")
_MASK = "mask"  # robomimic's top-level group of filter keys

#: version tag of :func:`demo_fingerprint` (a change of the recipe changes the tag)
FINGERPRINT_VERSION = "h5v1"
#: datasets of at most this many bytes are hashed whole by :func:`demo_fingerprint`
FINGERPRINT_WHOLE_BYTES = 64 << 10
#: ``actions`` is hashed whole up to this size (it always is in LIBERO/robomimic files)
FINGERPRINT_ACTIONS_BYTES = 64 << 20


def is_hdf5(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` is a file starting with the HDF5 signature."""
    try:
        with open(path, "rb") as f:
            return f.read(8) == b"\x89HDF\r\n\x1a\n"
    except OSError:
        return False


def iter_hdf5_files(src: str | os.PathLike[str]) -> list[Path]:
    """The HDF5 files of ``src`` (one file, or every ``*.hdf5``/``*.h5`` of a directory).

    Raises:
        EpisodeNotFoundError: ``src`` does not exist or holds no HDF5 file.
    """
    p = Path(src)
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise EpisodeNotFoundError(
            f"{str(p)!r} does not exist; expected an HDF5 file or a directory"
        )
    files = sorted(f for f in p.iterdir() if f.suffix in (".hdf5", ".h5") and f.is_file())
    if not files:
        raise EpisodeNotFoundError(
            f"{str(p)!r} holds no *.hdf5 or *.h5 file; expected LIBERO/robomimic files"
        )
    return files


@contextlib.contextmanager
def open_file(path: str | os.PathLike[str]) -> Iterator[h5py.File]:
    """Open ``path`` read-only, as ``h5py.File(path, "r")``; an unreadable file is named.

    Raises:
        EpisodeNotFoundError: ``path`` does not exist.
        CorruptEpisodeError: h5py cannot open it (empty, truncated, not HDF5): the
            message names the file, its size and h5py's reason.

    Examples:
        >>> import tempfile
        >>> empty = os.path.join(tempfile.mkdtemp(), "image.hdf5")
        >>> open(empty, "wb").close()
        >>> with open_file(empty) as f:
        ...     pass  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        knonik_torchrl.errors.CorruptEpisodeError: '...image.hdf5': cannot be opened as HDF5 (0 bytes; h5py: Unable to synchronously open file (file signature not found)); ...
    """  # noqa: E501
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError as exc:
        raise EpisodeNotFoundError(f"{str(path)!r} does not exist; expected an HDF5 file") from exc
    except PermissionError:
        raise
    except OSError as exc:
        try:
            size = f"{os.path.getsize(path)} bytes"
        except OSError:
            size = "size unknown"
        raise CorruptEpisodeError(
            f"{str(path)!r}: cannot be opened as HDF5 ({size}; h5py: {exc}); the file is "
            "empty, truncated or not HDF5: copy it again from its source, or move it out "
            "of the directory being converted"
        ) from exc
    with f:
        yield f


def _open_data(f: h5py.File, path: str | os.PathLike[str]) -> h5py.Group:
    if "data" not in f:
        raise CorruptEpisodeError(
            f"{str(path)!r} has no 'data' group; expected LIBERO/robomimic layout "
            f"data/demo_<i>/..., found top-level keys {sorted(f.keys())}"
        )
    return f["data"]


def list_demos(path: str | os.PathLike[str]) -> list[str]:
    """Demo group names of a file, sorted by their index (``demo_2`` before ``demo_10``)."""
    with open_file(path) as f:
        return _demo_names(_open_data(f, path))


def _demo_names(data: h5py.Group) -> list[str]:
    demos = [n for n in data.keys() if _DEMO_RE.match(n)]
    return sorted(demos, key=lambda n: int(n.split("_")[1]))


def _attr_value(value: Any) -> Any:
    """An attribute as read: byte strings of UTF-8 text as ``str``, other bytes as they are."""
    if isinstance(value, bytes):
        with contextlib.suppress(UnicodeDecodeError):
            return value.decode("utf-8")
    return value


def read_file_attrs(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Attributes of the ``data`` group (strings decoded, arrays as numpy)."""
    with open_file(path) as f:
        return {k: _attr_value(v) for k, v in _open_data(f, path).attrs.items()}


def read_demo_attrs(path: str | os.PathLike[str], demo: str) -> dict[str, Any]:
    """Attributes of ``data/<demo>``."""
    with open_file(path) as f:
        data = _open_data(f, path)
        if demo not in data:
            raise EpisodeNotFoundError(f"{str(path)!r} has no group data/{demo}")
        return {k: _attr_value(v) for k, v in data[demo].attrs.items()}


def _walk(group: h5py.Group, prefix: str = "") -> Iterator[tuple[str, h5py.Dataset]]:
    for name, item in group.items():
        key = f"{prefix}{name}"
        if isinstance(item, h5py.Dataset):
            yield key, item
        elif isinstance(item, h5py.Group):
            yield from _walk(item, key + "/")


def read_demo(
    path: str | os.PathLike[str], demo: str, keys: list[str] | None = None
) -> dict[str, np.ndarray]:
    """All arrays of ``data/<demo>`` as ``{"obs/agentview_rgb": array, ...}``.

    Args:
        path: the HDF5 file.
        demo: group name, e.g. ``"demo_0"``.
        keys: only these flat keys (default all).

    Raises:
        EpisodeNotFoundError: the demo or a requested key is missing.
    """
    with open_file(path) as f:
        data = _open_data(f, path)
        if demo not in data:
            raise EpisodeNotFoundError(
                f"{str(path)!r} has no group data/{demo}; it holds {_demo_names(data)[:5]}..."
            )
        arrays = {k: _read(ds, path, f"{demo}: key {k!r}") for k, ds in _walk(data[demo])}
    if keys is not None:
        missing = [k for k in keys if k not in arrays]
        if missing:
            raise EpisodeNotFoundError(
                f"{str(path)!r} data/{demo} lacks keys {missing}; it has {sorted(arrays)}"
            )
        arrays = {k: arrays[k] for k in keys}
    return arrays


def _read(ds: h5py.Dataset, path: str | os.PathLike[str], name: str) -> Any:
    """``ds[()]``; bytes h5py cannot read (a truncated file) name the file and dataset."""
    try:
        return ds[()]
    except OSError as exc:
        raise CorruptEpisodeError(
            f"{str(path)!r} {name} cannot be read (h5py: {exc}); the file is damaged or "
            "truncated: copy it again from its source"
        ) from exc


@dataclass(frozen=True)
class DemoScan:
    """What h5py's metadata says about one demo group (no frame is read)."""

    name: str  # "demo_3"
    specs: Mapping[str, ArraySpec]  # flat key -> dtype name and whole shape (T, *step)
    fingerprint: str  # demo_fingerprint(): identifies the demo's content
    filter_keys: tuple[str, ...] = ()  # the mask/<name> filter keys listing this demo

    @property
    def lengths(self) -> dict[str, int]:
        """Leading dimension of each key (0-d datasets count as 0)."""
        return {k: (s.shape[0] if s.shape else 0) for k, s in self.specs.items()}


@dataclass(frozen=True)
class FileScan:
    """One HDF5 source file: ``data`` attributes, its demos and filter keys."""

    path: str
    attrs: Mapping[str, Any]
    groups: tuple[str, ...]  # every name directly under data/ (demo groups or not)
    demos: tuple[DemoScan, ...]  # the demo_<digits> groups, by index
    filter_keys: Mapping[str, tuple[str, ...]]  # mask/<name> -> demo names, as stored


def _spec(ds: h5py.Dataset) -> ArraySpec:
    """dtype name (byte order dropped; numpy's ``str`` of one Knonik cannot store)."""
    name = ds.dtype.name if ds.dtype.name in SUPPORTED_DTYPES else str(ds.dtype)
    return ArraySpec(name, tuple(int(n) for n in ds.shape))


def demo_fingerprint(group: h5py.Group, path: str | os.PathLike[str] = "") -> str:
    """A digest of a demo group's content that reads no camera frame.

    SHA-256 over every dataset's key, dtype (with byte order) and shape, and the bytes
    of ``actions`` and of every dataset of at most :data:`FINGERPRINT_WHOLE_BYTES`
    (rewards, dones, low-dim observations of short demos). Two demos with the same
    fingerprint have the same keys, dtypes, shapes and actions: the key
    :func:`~knonik_torchrl.envs.convert.convert` resumes on, with the file name and
    the demo id.

    Examples:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "x.hdf5")
        >>> _ = write_demos(p, {"demo_0": ({"actions": np.zeros((3, 7))}, {}),
        ...                     "demo_1": ({"actions": np.ones((3, 7))}, {})})
        >>> with open_file(p) as f:
        ...     a, b = (demo_fingerprint(f[f"data/demo_{i}"]) for i in (0, 1))
        >>> a.startswith("h5v1:"), len(a), a == b
        (True, 37, False)
    """
    digest = hashlib.sha256()
    for key, ds in sorted(_walk(group)):
        digest.update(json.dumps([key, ds.dtype.str, list(ds.shape)]).encode("utf-8"))
        limit = FINGERPRINT_ACTIONS_BYTES if key == "actions" else FINGERPRINT_WHOLE_BYTES
        if ds.nbytes <= limit:
            value = np.asarray(_read(ds, path, f"{group.name.lstrip('/')}: key {key!r}"))
            digest.update(np.ascontiguousarray(value).tobytes() if value.dtype != object
                          else repr(value.tolist()).encode("utf-8"))
    return f"{FINGERPRINT_VERSION}:{digest.hexdigest()[:32]}"


def _filter_keys(f: h5py.File, path: str | os.PathLike[str]) -> dict[str, tuple[str, ...]]:
    """robomimic's ``mask/<name>`` datasets (1-D arrays of demo names) as names."""
    group = f.get(_MASK)
    if not isinstance(group, h5py.Group):
        return {}
    out = {}
    for name, ds in group.items():
        value = np.asarray(_read(ds, path, f"filter key {_MASK}/{name}")) if isinstance(
            ds, h5py.Dataset) else None
        if value is None or value.ndim != 1 or value.dtype.kind not in "SUO":
            got = "a group" if value is None else f"dtype {value.dtype}, shape {value.shape}"
            raise CorruptEpisodeError(
                f"{str(path)!r} {_MASK}/{name}: expected a robomimic filter key, a 1-D "
                f"array of demo group names, got {got}; fix or delete it (h5py: "
                f"del f['{_MASK}/{name}'])"
            )
        out[name] = tuple(_attr_value(v) if isinstance(v, bytes) else str(v) for v in value)
    return out


def scan_file(path: str | os.PathLike[str]) -> FileScan:
    """Attributes, demos (specs and fingerprints from h5py metadata) and filter keys.

    Raises:
        CorruptEpisodeError: the file cannot be opened, has no ``data`` group, or a
            ``mask/<name>`` is not a 1-D array of names.
    """
    with open_file(path) as f:
        data = _open_data(f, path)
        masks = _filter_keys(f, path)
        demos = []
        for name in _demo_names(data):
            group = data[name]
            specs = {k: _spec(ds) for k, ds in _walk(group)}
            member = tuple(k for k, names in masks.items() if name in names)
            demos.append(DemoScan(name, specs, demo_fingerprint(group, path), member))
        attrs = {k: _attr_value(v) for k, v in data.attrs.items()}
        return FileScan(str(path), attrs, tuple(data.keys()), tuple(demos), masks)


def _write_attrs(obj: h5py.HLObject, attrs: Mapping[str, Any]) -> None:
    for k, v in attrs.items():
        obj.attrs[k] = v


def _check_name(path: Path, name: object, *, what: str, nested: bool) -> None:
    """Check that ``name`` is an HDF5 path that stays inside the group it is created in.

    HDF5 reads a leading ``/`` as the file's root and ``.`` as the group itself, and
    collapses ``//``; a demo name with a ``/`` nests one demo inside another.
    """
    parts = name.split("/") if isinstance(name, str) else [""]
    if any(p in ("", ".") for p in parts) or (not nested and len(parts) > 1):
        expected = (
            "a '/'-separated path relative to the demo group such as 'obs/agentview_rgb' "
            "(no leading, trailing or doubled '/', no '.' component)"
            if nested
            else "a single group name such as 'demo_0' (no '/', not '' or '.')"
        )
        raise InvalidEpisodeError(
            f"{str(path)!r}: {what} {name!r} is not valid; expected {expected}"
        )


def _publish(tmp: Path, path: Path, *, overwrite: bool) -> None:
    """Move the finished ``tmp`` to ``path``; without ``overwrite`` never replace a file."""
    if overwrite:
        os.replace(tmp, path)
        return
    exists = DatasetExistsError(
        f"{str(path)!r} already exists; not replacing it: pass overwrite=True to replace it "
        "or write to another path"
    )
    try:
        os.link(tmp, path)  # atomic and fails if anything (a link too) holds the name
    except FileExistsError:
        raise exists from None
    except OSError:  # no hard links on this file system (FAT, some network mounts)
        if os.path.lexists(path):
            raise exists from None
        os.replace(tmp, path)


def write_demos(
    path: str | os.PathLike[str],
    demos: Mapping[str, tuple[Mapping[str, np.ndarray], Mapping[str, Any]]],
    *,
    file_attrs: Mapping[str, Any] | None = None,
    compression: str | None = None,
    overwrite: bool = True,
    masks: Mapping[str, Sequence[str]] | None = None,
) -> Path:
    """Write a LIBERO-layout file atomically (temporary file, then rename).

    The temporary file sits next to ``path`` and is created exclusively (a file or a
    link already at its name is removed first, never written through).

    Args:
        path: destination file.
        demos: ``{"demo_0": (arrays, attrs), ...}``: flat-keyed arrays of one demo
            (sharing the leading time dimension) and its group attributes. Demo names
            are single group names and keys paths relative to the demo group, so
            nothing is created outside ``data/<demo>``.

    Keyword Args:
        file_attrs: attributes of the ``data`` group. ``num_demos`` and ``total``
            (sum of the demos' lengths) are filled in unless given.
        compression: h5py compression for the arrays (``None``: as LIBERO, none).
        overwrite: replace an existing ``path`` (default). With ``False`` an existing
            file (or link) at ``path`` is left alone and the write fails.
        masks: robomimic filter keys, ``{"train": ["demo_0", ...], ...}``, written as
            ``mask/<name>`` (an ``S`` array of the demo names); every name must be a
            demo of ``demos``.

    Returns:
        The written path.

    Raises:
        InvalidEpisodeError: a demo is empty, its arrays have different lengths, a
            demo name or key would leave its group, or a filter key names another demo.
        DatasetExistsError: ``overwrite=False`` and ``path`` exists.
    """
    path = Path(path)
    for name, (arrays, _) in demos.items():
        _check_name(path, name, what="demo name", nested=False)
        for key in arrays:
            _check_name(path, key, what=f"data/{name} key", nested=True)
    for name, members in (masks or {}).items():
        _check_name(path, name, what="filter key", nested=False)
        unknown = sorted(set(members) - set(demos))
        if unknown:
            raise InvalidEpisodeError(
                f"{str(path)!r}: filter key mask/{name} lists {unknown[:5]}, which are not "
                f"demos of the file (it writes {sorted(demos)[:5]}...); list only its demos"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if os.path.lexists(tmp):  # a leftover of a crashed run of this pid, or a planted link
        tmp.unlink()
    total = 0
    try:
        with h5py.File(tmp, "x") as f:  # O_EXCL: never follows a link at the name
            data = f.create_group("data")
            for name, (arrays, attrs) in demos.items():
                lengths = {k: len(v) for k, v in arrays.items()}
                if not lengths or len(set(lengths.values())) != 1:
                    raise InvalidEpisodeError(
                        f"{str(path)!r} data/{name}: every array must share the leading "
                        f"time dimension; got lengths {lengths}"
                    )
                total += next(iter(lengths.values()))
                grp = data.create_group(name)
                for key, value in arrays.items():
                    grp.create_dataset(key, data=value, compression=compression)
                _write_attrs(grp, attrs)
            attrs = dict(file_attrs or {})
            attrs.setdefault("num_demos", len(demos))
            attrs.setdefault("total", total)
            _write_attrs(data, attrs)
            for name, members in (masks or {}).items():
                names = [m.encode("utf-8") for m in members]
                f.create_dataset(f"{_MASK}/{name}", data=np.array(names, dtype="S"))
        _publish(tmp, path, overwrite=overwrite)
    finally:
        if os.path.lexists(tmp):
            tmp.unlink()
    return path
