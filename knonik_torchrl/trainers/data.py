"""Training data for the trainer: one loader kind, one task, plus what metrics.json reports.

The three kinds (``knonik``, ``robomimic-hdf5``, ``memmap``) come from
:func:`knonik_torchrl.storages.make_loader` and yield the same ``[B, T]`` TensorDict
batches (``("obs", ...)``, ``"actions"``, bool ``"mask"``) with the same sampler
settings, so only the data path differs between runs.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from knonik_torchrl.policies import PolicyConfig

__all__ = ["TrainData", "LOADER_KINDS", "open_training_data", "policy_keys", "footprint"]

LOADER_KINDS = ("knonik", "robomimic-hdf5", "memmap")


def policy_keys(config: PolicyConfig) -> list[str]:
    """Stored paths a policy reads: its cameras, proprio keys and ``actions``."""
    return [
        *(f"obs/{k}" for k in config.image_keys),
        *(f"obs/{k}" for k, _ in config.proprio_keys),
        "actions",
    ]


@dataclass
class TrainData:
    """A loader and what is known about the data behind it."""

    loader: Iterable[Any]
    kind: str = "custom"
    path: str | None = None
    windows: int | None = None
    dataset_bytes: int | None = None
    raw_bytes: int | None = None
    instruction: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def compression_ratio(self) -> float | None:
        if not self.dataset_bytes or not self.raw_bytes:
            return None
        return self.raw_bytes / self.dataset_bytes

    def state_dict(self) -> dict[str, Any] | None:
        """Sampler state of the loader, when it has one (for exact resumption)."""
        for obj in (self.loader, getattr(self.loader, "batch_sampler", None),
                    getattr(self.loader, "sampler", None)):
            fn = getattr(obj, "state_dict", None)
            if callable(fn):
                try:
                    return dict(fn())
                except Exception:
                    return None
        return None

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        if not state:
            return
        for obj in (self.loader, getattr(self.loader, "batch_sampler", None),
                    getattr(self.loader, "sampler", None)):
            fn = getattr(obj, "load_state_dict", None)
            if callable(fn):
                fn(state)
                return


def _dir_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def footprint(path: str | os.PathLike[str]) -> tuple[int | None, int | None]:
    """``(bytes on disk, raw array bytes)`` of a Knonik dataset, an HDF5 file or a folder."""
    p = Path(path)
    if not p.exists():
        return None, None
    if (p / "manifest.json").is_file():
        try:
            from knonik_torchrl.format import Dataset

            ds = Dataset(p)
            return int(ds.nbytes), int(ds.raw_nbytes)
        except Exception:
            return _dir_bytes(p), None
    files = [p] if p.is_file() else sorted(p.rglob("*.hdf5")) + sorted(p.rglob("*.h5"))
    if files:
        import h5py

        raw = 0

        def visit(_: str, obj: Any) -> None:
            nonlocal raw
            if isinstance(obj, h5py.Dataset):
                raw += int(obj.size) * obj.dtype.itemsize

        for f in files:
            with h5py.File(f, "r") as h:
                h.visititems(visit)
        return sum(f.stat().st_size for f in files), raw
    return _dir_bytes(p), None


def _instruction(path: Path, task: int) -> str | None:
    try:
        from knonik_torchrl.envs import task_info

        return str(task_info(task)["language_instruction"])
    except Exception:
        pass
    if (path / "manifest.json").is_file():
        try:
            from knonik_torchrl.format import Dataset

            ds = Dataset(path)
            for i in range(len(ds)):
                md = ds.episode(i).metadata
                if int(md.get("task_id", task)) == task and md.get("language_instruction"):
                    return str(md["language_instruction"])
        except Exception:
            return None
    return None


def _knonik_episodes(path: Path, task: int | None) -> list[int] | None:
    if task is None:
        return None
    from knonik_torchrl.format import Dataset

    ds = Dataset(path)
    ids = [i for i in range(len(ds)) if "task_id" in ds.episode(i).metadata]
    if not ids:
        return None  # no task metadata: a single-task dataset
    return [i for i in ids if int(ds.episode(i).metadata["task_id"]) == task]


def open_training_data(
    kind: str,
    path: str | os.PathLike[str],
    *,
    task: int | None,
    batch_size: int,
    seq_len: int,
    seed: int,
    keys: list[str],
    num_workers: int = 0,
    **loader_kwargs: Any,
) -> TrainData:
    """Open ``path`` with loader ``kind`` for one task.

    Args:
        kind: ``"knonik"``, ``"robomimic-hdf5"`` or ``"memmap"``.
        path: a Knonik dataset (``knonik``), a LIBERO/robomimic HDF5 file or folder.

    Keyword Args:
        task: LIBERO task id whose episodes to train on (``None``: all).
        batch_size, seq_len, seed: sampler settings (identical across kinds).
        keys: stored paths to load (:func:`policy_keys`).
        num_workers: loader worker processes.
        **loader_kwargs: passed through to the loader (cache mode, cap, ...).

    Raises:
        ValueError: unknown kind.
    """
    if kind not in LOADER_KINDS:
        raise ValueError(f"unknown loader {kind!r}; expected one of {list(LOADER_KINDS)}")
    p = Path(path)
    try:
        from knonik_torchrl.storages import make_loader  # type: ignore[attr-defined]
    except ImportError:
        make_loader = None
    if make_loader is not None:
        wanted: dict[str, Any] = {
            "task": task,
            "batch_size": batch_size,
            "seq_len": seq_len,
            "seed": seed,
            "keys": keys,
            "num_workers": num_workers,
            **loader_kwargs,
        }
        params = inspect.signature(make_loader).parameters
        if not any(v.kind is inspect.Parameter.VAR_KEYWORD for v in params.values()):
            wanted = {k: v for k, v in wanted.items() if k in params}
        loader = make_loader(kind, p, **wanted)
    elif kind == "knonik":
        from knonik_torchrl.storages import make_dataloader

        loader = make_dataloader(
            p, batch_size=batch_size, seq_len=seq_len, seed=seed, keys=keys,
            episodes=_knonik_episodes(p, task), num_workers=num_workers, **loader_kwargs,
        )
    else:
        raise NotImplementedError(
            f"loader {kind!r} needs knonik_torchrl.storages.make_loader, which this "
            "installation lacks; use --loader knonik"
        )
    windows = None
    dataset = getattr(loader, "dataset", None)
    if dataset is not None and hasattr(dataset, "__len__"):
        try:
            windows = len(dataset)
        except TypeError:
            windows = None
    nbytes, raw = footprint(p)
    return TrainData(
        loader=loader, kind=kind, path=str(p), windows=windows, dataset_bytes=nbytes,
        raw_bytes=raw, instruction=_instruction(p, task if task is not None else 0),
    )
