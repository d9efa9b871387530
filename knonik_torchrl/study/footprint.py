"""Bytes on disk of each study mode's data, per stream kind (cameras vs low-dim).

Torch-free: h5py for HDF5 files, the format layer for Knonik datasets.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from knonik_torchrl.format.manifest import MANIFEST, SEGMENTS_DIR

__all__ = ["hdf5_footprint", "knonik_footprint", "is_camera_key"]


def is_camera_key(key: str) -> bool:
    """Whether a stored path is a camera stream (``obs/*_rgb`` / ``*_image`` / ``*_depth``).

    Examples:
        >>> is_camera_key("obs/agentview_rgb"), is_camera_key("actions")
        (True, False)
    """
    leaf = key.rsplit("/", 1)[-1]
    return leaf.endswith(("_rgb", "_image", "_depth"))


def hdf5_footprint(files: Sequence[str | os.PathLike[str]]) -> dict[str, Any]:
    """Footprint of LIBERO HDF5 files: file bytes, raw array bytes, bytes per key.

    Returns:
        ``{"format": "hdf5", "files", "episodes", "steps", "bytes", "raw_bytes",
        "camera_bytes", "lowdim_bytes", "key_bytes": {key: stored bytes}}``.
    """
    import h5py

    key_bytes: dict[str, int] = {}
    raw = episodes = steps = 0
    for file in files:
        with h5py.File(file, "r") as f:
            for demo in f["data"]:
                episodes += 1
                grp = f["data"][demo]
                steps += int(grp["actions"].shape[0])

                def visit(name: str, obj: Any) -> None:
                    nonlocal raw
                    if isinstance(obj, h5py.Dataset):
                        raw += int(obj.size) * obj.dtype.itemsize
                        key_bytes[name] = key_bytes.get(name, 0) + int(obj.id.get_storage_size())

                grp.visititems(visit)
    total = int(sum(Path(f).stat().st_size for f in files))
    cam = sum(v for k, v in key_bytes.items() if is_camera_key(k))
    return {
        "format": "hdf5", "files": [str(f) for f in files], "episodes": episodes,
        "steps": steps, "bytes": total, "raw_bytes": raw, "camera_bytes": cam,
        "lowdim_bytes": sum(key_bytes.values()) - cam, "key_bytes": key_bytes,
    }


def knonik_footprint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Footprint of a Knonik dataset (episode files; the manifest index and its segments
    are counted too)."""
    from knonik_torchrl.format import Dataset

    ds = Dataset(path)
    kb = {k: int(v) for k, v in ds.key_nbytes().items()}
    cam = sum(v for k, v in kb.items() if is_camera_key(k))
    root = Path(path)
    manifest = [root / MANIFEST, *sorted((root / SEGMENTS_DIR).glob("*.jsonl"))]
    return {
        "format": ds.preset, "path": str(path), "episodes": len(ds),
        "steps": int(np.sum(ds.episode_lengths)),
        "bytes": int(ds.nbytes) + sum(f.stat().st_size for f in manifest if f.exists()),
        "raw_bytes": int(ds.raw_nbytes), "camera_bytes": cam,
        "lowdim_bytes": sum(kb.values()) - cam, "key_bytes": kb,
    }
