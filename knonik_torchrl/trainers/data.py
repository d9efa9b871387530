"""Training data for the trainer: one loader kind, one task, plus what metrics.json reports.

The three kinds (``knonik``, ``robomimic-hdf5``, ``memmap``) come from
:func:`knonik_torchrl.loaders.make_loader` and yield the same ``[B, T]`` TensorDict
batches (``("obs", ...)``, ``"actions"``, bool ``"mask"``) with the same sampler
settings, so only the data path differs between runs.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from knonik_torchrl.format import is_dataset
from knonik_torchrl.format.io import is_url
from knonik_torchrl.loaders import TRAINING_LOADER_KINDS, make_loader
from knonik_torchrl.policies import PolicyConfig

__all__ = [
    "InstructionWarning",
    "TrainData",
    "LOADER_KINDS",
    "open_training_data",
    "policy_keys",
    "footprint",
]


class InstructionWarning(UserWarning):
    """The data's language instruction and the task's LIBERO one differ (the data's is
    used), or the data's episodes carry several."""

#: The loader kinds a training run takes: the registry's ``TRAINING_LOADER_KINDS``
#: (every kind of :data:`knonik_torchrl.loaders.LOADER_KINDS` but the benchmark-only
#: ``compressed``).
LOADER_KINDS = TRAINING_LOADER_KINDS


def policy_keys(config: PolicyConfig) -> list[str]:
    """Observation keys (under ``obs/``) a policy reads: its cameras and proprio keys."""
    return [*config.image_keys, *(k for k, _ in config.proprio_keys)]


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

    def close(self) -> None:
        fn = getattr(self.loader, "close", None)
        if callable(fn):
            fn()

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
    if is_dataset(p):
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


def _hdf5_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    return sorted(p for p in path.iterdir() if p.suffix in (".hdf5", ".h5"))


def _task_name(task: int, suite: str) -> str | None:
    try:
        from knonik_torchrl.envs import task_info

        return str(task_info(task, suite=suite)["name"])
    except Exception:
        return None


def _hdf5_task_file(path: Path, task: int | None, suite: str) -> Path:
    """The HDF5 file of ``task`` in ``path`` (a file is taken as is)."""
    from knonik_torchrl.errors import EpisodeNotFoundError

    files = _hdf5_files(path)
    if not files:
        raise EpisodeNotFoundError(
            f"{str(path)!r} holds no .hdf5 file; pass a LIBERO HDF5 file or folder, or a Knonik "
            "dataset with --loader knonik"
        )
    if path.is_file() or task is None or len(files) == 1:
        return files[0]
    name = _task_name(task, suite)
    for f in files:
        if name is not None and f.stem in (name, f"{name}_demo"):
            return f
    raise EpisodeNotFoundError(
        f"no HDF5 file for task {task} ({name!r}) in {str(path)!r}; files: "
        f"{[f.name for f in files]}; pass the task's file with --data"
    )


def _hdf5_steps(file: Path) -> tuple[int, str | None]:
    import h5py

    steps, instruction = 0, None
    with h5py.File(file, "r") as f:
        data = f["data"]
        for demo in data:
            steps += int(data[demo]["actions"].shape[0])
        raw = data.attrs.get("problem_info")
        if raw is not None:
            try:
                info = json.loads(raw if isinstance(raw, str) else raw.decode())
                instruction = info.get("language_instruction")
            except (ValueError, AttributeError):
                instruction = None
    return steps, instruction


def _knonik_selection(
    path: Path | str, task: int | None, storage_options: Any = None
) -> tuple[list[int] | None, list[int], Any]:
    """``(task's episodes or None for all, the episodes sampled, dataset)``.

    The sampled ones leave out the dataset's quarantined episodes, as ``KnonikStorage``
    (``exclude_quarantined=True``, what every training loader builds) and the memmap
    loader's reader do.
    """
    from knonik_torchrl.errors import EpisodeNotFoundError
    from knonik_torchrl.format import Dataset

    ds = Dataset(path, storage_options=storage_options)
    metas = [ds.episode(i).metadata for i in range(len(ds))]
    ids: list[int] | None = None
    if task is not None and any("task_id" in m for m in metas):  # else a single-task dataset
        ids = [i for i, m in enumerate(metas) if "task_id" in m and int(m["task_id"]) == task]
        if not ids:
            found = sorted({int(m["task_id"]) for m in metas if "task_id" in m})
            raise EpisodeNotFoundError(
                f"dataset {str(path)!r} has no episode of task {task}; it holds tasks {found}"
            )
    quarantined = ds.quarantined
    chosen = list(range(len(ds))) if ids is None else ids
    visible = [i for i in chosen if i not in quarantined]
    if chosen and not visible:
        what = "every episode" if ids is None else f"every episode of task {task}"
        raise EpisodeNotFoundError(
            f"dataset {str(path)!r}: {what} is quarantined ({chosen[:10]}"
            f"{'...' if len(chosen) > 10 else ''}), so there is nothing to train on; clear "
            "the quarantine (knonik quarantine DS --clear or --remove IDS; "
            "Dataset.set_quarantine([]) in Python), or re-score with other --quarantine flags"
        )
    return ids, visible, ds


def _data_instruction(ds: Any, episodes: list[int], path: Any) -> str | None:
    """The ``language_instruction`` the episodes carry, when they all carry the same one.

    Episodes that disagree (or where only some carry one) give ``None`` and a warning:
    the run then falls back to the task's LIBERO instruction.
    """
    found = [ds.episode(i).metadata.get("language_instruction") or None for i in episodes]
    distinct = sorted({f for f in found if f is not None})
    if not distinct:
        return None
    if len(distinct) == 1 and None not in found:
        return str(distinct[0])
    carried = sum(f is not None for f in found)
    warnings.warn(
        f"dataset {str(path)!r}: {carried} of the {len(found)} training episodes carry a "
        f"language_instruction, with {len(distinct)} different values ({distinct[:3]}); "
        "using none of them (the task's LIBERO instruction, when it has one); give every "
        "episode of the task the same language_instruction to train on it",
        InstructionWarning,
        stacklevel=3,
    )
    return None


def open_training_data(
    kind: str,
    path: str | os.PathLike[str],
    *,
    task: int | None,
    batch_size: int,
    seq_len: int,
    seed: int,
    obs_keys: list[str],
    num_workers: int | None = None,
    suite: str = "libero_object",
    **loader_kwargs: Any,
) -> TrainData:
    """Open ``path`` with loader ``kind`` for one task.

    Args:
        kind: ``"knonik"`` (a Knonik dataset; episodes of ``task`` picked from their
            metadata), ``"robomimic-hdf5"`` or ``"memmap"`` (LIBERO HDF5: the task's file
            of a folder, or one file).
        path: the dataset.

    Keyword Args:
        task: LIBERO task id whose episodes to train on (``None``: all).
        batch_size, seq_len, seed: sampler settings (identical across kinds).
        obs_keys: observation keys under ``obs/`` the policy reads.
        num_workers: loader workers / decode threads (loader default when ``None``).
        suite: LIBERO suite (to find a task's HDF5 file by name).
        **loader_kwargs: passed to :func:`knonik_torchrl.loaders.make_loader`.

    Raises:
        ValueError: unknown kind, or a source the kind cannot read.
    """
    from knonik_torchrl.errors import KnonikError

    if kind not in LOADER_KINDS:
        raise ValueError(f"unknown loader {kind!r}; expected one of {list(LOADER_KINDS)}")
    remote = loader_kwargs.get("storage_options")  # a dataset URL's (s3://...)
    p: Any = os.fspath(path) if is_url(path) else Path(path)
    if isinstance(p, Path) and not p.exists():
        from knonik_torchrl.errors import EpisodeNotFoundError

        raise EpisodeNotFoundError(f"training data {str(p)!r} does not exist")
    common: dict[str, Any] = {
        "batch_size": batch_size, "seq_len": seq_len, "seed": seed,
        "obs_keys": tuple(obs_keys), "num_workers": num_workers, **loader_kwargs,
    }
    instruction: str | None = None
    if is_dataset(p, storage_options=remote):
        ids, sel, ds = _knonik_selection(p, task, remote)  # sel: without the quarantined
        windows = int(sum(int(ds.episode_lengths[i]) for i in sel))
        nbytes: int | None = int(sum(ds.episode(i).nbytes for i in sel))
        raw: int | None = int(sum(ds.episode(i).raw_nbytes for i in sel))
        instruction = _data_instruction(ds, sel, p)
        if kind == "knonik":
            loader = make_loader("knonik", p, episodes=ids, **common)
        elif ids is None or len(ids) == len(ds):
            loader = make_loader(kind, p, **common)
        else:
            raise KnonikError(
                f"loader {kind!r} reads whole sources, but {str(p)!r} mixes tasks; pass the "
                f"task's LIBERO HDF5 file with --data (or use --loader knonik)"
            )
    else:
        if kind == "knonik":
            raise KnonikError(
                f"--loader knonik needs a Knonik dataset, but {str(p)!r} is not one (no "
                "manifest.json); convert it first: knonik convert SRC DST --preset lossless"
            )
        if not isinstance(p, Path):
            raise KnonikError(f"{p!r}: only Knonik datasets are read from URLs (no manifest.json)")
        file = _hdf5_task_file(p, task, suite)
        windows, instruction = _hdf5_steps(file)
        nbytes, raw = footprint(file)
        p = file
        loader = make_loader(kind, str(file), **common)
    return TrainData(
        loader=loader, kind=kind, path=str(p), windows=windows, dataset_bytes=nbytes,
        raw_bytes=raw, instruction=instruction,
    )
