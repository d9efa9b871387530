"""Interchangeable window loaders: Knonik and the baselines it is measured against.

``make_loader(kind, source, ...)`` returns an endless iterable of batches in one common
format, a TensorDict ``[B, T]`` with ``("obs", "agentview_rgb")`` and
``("obs", "eye_in_hand_rgb")`` uint8 ``[B, T, H, W, 3]``, float32 proprio
``("obs", <key>)``, float32 ``"actions"`` and a bool ``"mask"`` (False on padded steps):

* ``"knonik"``: ``TensorDictReplayBuffer(KnonikStorage, KnonikWindowSampler)`` over a
  Knonik dataset directory;
* ``"robomimic-hdf5"``: robomimic's ``SequenceDataset`` on LIBERO HDF5 files as LIBERO
  configures it (``seq_length=10``, ``pad_seq_length`` and ``pad_frame_stack`` on,
  ``hdf5_cache_mode="low_dim"``, ``load_next_obs=False``, one dataset per task file,
  concatenated) through ``torch.utils.data.DataLoader`` with a ``RandomSampler``;
  ``get_pad_mask=True`` so the batch carries the mask. Needs ``robomimic==0.3.0``
  (``pip install --no-deps robomimic==0.3.0 termcolor``: its declared torchvision
  dependency would replace the CPU torch);
* ``"memmap"``: TorchRL ``LazyMemmapStorage`` + ``SliceSampler`` (uncompressed,
  windows inside episodes only, as ``SliceSampler(strict_length=True)`` samples);
* ``"compressed"``: TorchRL ``CompressedListStorage`` (zstd per step) + ``SliceSampler``.

``memmap`` and ``compressed`` are built from LIBERO HDF5 files or a Knonik dataset.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["LOADER_KINDS", "DEFAULT_OBS_KEYS", "make_loader", "to_common", "read_source_episodes"]

LOADER_KINDS = ("knonik", "robomimic-hdf5", "memmap", "compressed")
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")
# LIBERO's BC config: both cameras + gripper and joint states.
DEFAULT_OBS_KEYS = ("agentview_rgb", "eye_in_hand_rgb", "gripper_states", "joint_states")


def _hdf5_files(source: str | os.PathLike | Sequence[str | os.PathLike]) -> list[str]:
    if isinstance(source, (list, tuple)):
        return [os.fspath(s) for s in source]
    path = Path(os.fspath(source))  # type: ignore[arg-type]
    if path.is_dir():
        files = sorted(str(p) for p in path.iterdir() if p.suffix in (".hdf5", ".h5"))
        if not files:
            raise FileNotFoundError(f"{path}: no .hdf5 files here (LIBERO layout expected).")
        return files
    return [str(path)]


def _is_knonik(source: Any) -> bool:
    return not isinstance(source, (list, tuple)) and os.path.exists(
        os.path.join(source, "manifest.json")
    )


def read_source_episodes(
    source: Any, obs_keys: Sequence[str] = DEFAULT_OBS_KEYS
) -> Iterator[dict[str, np.ndarray]]:
    """Episodes (``{"obs/<k>": ..., "actions": ...}``) of HDF5 files or a Knonik dataset."""
    keys = [f"obs/{k}" for k in obs_keys] + ["actions"]
    if _is_knonik(source):
        from knonik_torchrl.format import Dataset

        ds = Dataset(source)
        for i in range(len(ds)):
            yield ds.read_episode(i, keys=keys)
        return
    import h5py

    for file in _hdf5_files(source):
        with h5py.File(file, "r") as f:
            demos = sorted(f["data"].keys(), key=lambda d: int(d.split("_")[-1]))
            for demo in demos:
                yield {k: f[f"data/{demo}/{k}"][()] for k in keys}


def _episode_td(arrays: dict[str, np.ndarray], episode: int) -> TensorDict:
    n = len(arrays["actions"])
    td = TensorDict({}, [n])
    for key, value in arrays.items():
        value = value.astype(np.float32) if value.dtype.kind == "f" else value
        td.set(tuple(key.split("/")), torch.from_numpy(np.ascontiguousarray(value)))
    td.set("episode", torch.full((n,), episode, dtype=torch.int64))
    return td


def to_common(
    batch: Any,
    kind: str,
    *,
    batch_size: int,
    seq_len: int,
    obs_keys: Sequence[str] = DEFAULT_OBS_KEYS,
) -> TensorDict:
    """Convert one batch of loader ``kind`` to the common ``[B, T]`` TensorDict."""
    if kind == "robomimic-hdf5":
        obs = batch["obs"]
        out = TensorDict(
            {
                "obs": {k: obs[k] if k in IMAGE_KEYS else obs[k].float() for k in obs_keys},
                "actions": batch["actions"].float(),
                "mask": obs["pad_mask"].reshape(obs["pad_mask"].shape[:2]).bool(),
            },
            batch_size=batch["actions"].shape[:2],
        )
        return out
    if not isinstance(batch, TensorDictBase):
        raise TypeError(
            f"to_common: a {kind!r} batch should be a TensorDict, got {type(batch).__name__}."
        )
    if kind in ("memmap", "compressed"):
        batch = batch.reshape(batch_size, seq_len)
        mask = torch.ones(batch_size, seq_len, dtype=torch.bool)
    elif kind == "knonik":
        mask = batch["mask"]
    else:
        raise ValueError(f"to_common: unknown loader kind {kind!r}; use one of {LOADER_KINDS}.")
    keys = [("obs", k) for k in obs_keys] + ["actions"]
    out = batch.select(*keys)
    out.set("mask", mask)
    return out


class _Loader:
    """An endless iterable of common-format batches (``iter`` restarts nothing).

    ``state_dict()`` / ``load_state_dict()`` save and restore the position in the
    sampling sequence, so a resumed training run sees the batches the interrupted one
    would have seen next (without replay-buffer ``prefetch``, whose threads sample ahead).
    """

    def __init__(
        self,
        kind: str,
        next_batch: Any,
        closer: Any = None,
        *,
        get_state: Any = None,
        set_state: Any = None,
        **info: Any,
    ) -> None:
        self.kind = kind
        self._next = next_batch
        self._closer = closer
        self._get_state = get_state
        self._set_state = set_state
        self.info = info

    def __iter__(self) -> Iterator[TensorDict]:
        while True:
            yield self._next()

    def state_dict(self) -> dict[str, Any]:
        """The sampling position (``{"kind": ..., ...}``)."""
        if self._get_state is None:
            raise NotImplementedError(f"the {self.kind!r} loader cannot save its position")
        return {"kind": self.kind, **self._get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from a position saved by :meth:`state_dict` of the same kind of loader."""
        if state.get("kind") != self.kind:
            raise ValueError(
                f"load_state_dict: the state was saved by a {state.get('kind')!r} loader, "
                f"this one is {self.kind!r}."
            )
        if self._set_state is None:
            raise NotImplementedError(f"the {self.kind!r} loader cannot restore a position")
        self._set_state({k: v for k, v in state.items() if k != "kind"})

    def close(self) -> None:
        if self._closer is not None:
            self._closer()
            self._closer = None


class _ResumableRandomSampler(torch.utils.data.RandomSampler):
    """``RandomSampler`` (the same permutations for a generator) whose position restores.

    It records the generator state at the start of each pass, and can start a pass
    ``skip`` indices in, so a loader that knows how many batches it handed out can
    continue exactly where it stopped without loading the skipped samples.
    """

    def __init__(self, data_source: Any, generator: torch.Generator) -> None:
        super().__init__(data_source, generator=generator)
        self.pass_state: torch.Tensor = generator.get_state()
        self.skip = 0

    def __iter__(self) -> Iterator[int]:
        assert self.generator is not None
        self.pass_state = self.generator.get_state()
        skip, self.skip = self.skip, 0
        for i, index in enumerate(super().__iter__()):
            if i >= skip:
                yield index


def make_loader(
    kind: str,
    source: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    batch_size: int = 32,
    seq_len: int = 10,
    obs_keys: Sequence[str] = DEFAULT_OBS_KEYS,
    seed: int = 0,
    num_workers: int | None = None,
    cache: str = "mmap",
    max_active_episodes: int | None = None,
    cache_dir: str | os.PathLike | None = None,
    episodes: Sequence[int] | None = None,
    scratch_dir: str | os.PathLike | None = None,
    prefetch: int | None = None,
) -> Iterable[TensorDict]:
    """One of :data:`LOADER_KINDS` as an endless iterable of common-format batches.

    Args:
        kind: ``"knonik"``, ``"robomimic-hdf5"``, ``"memmap"`` or ``"compressed"``.
        source: a Knonik dataset directory (``knonik``; ``memmap``/``compressed`` too),
            or LIBERO HDF5 file(s) / a directory of them (``robomimic-hdf5``,
            ``memmap``, ``compressed``).

    Keyword Args:
        batch_size, seq_len: windows per batch and steps per window.
        obs_keys: observation keys under ``obs/`` (default: both cameras + proprio).
        seed: sampling seed.
        num_workers: ``knonik``: decode threads; ``robomimic-hdf5``: DataLoader workers
            (default 2, LIBERO uses 4 on bigger machines).
        cache, max_active_episodes, cache_dir, episodes: ``knonik`` storage options.
        scratch_dir: where ``memmap`` writes its files (default: a temporary directory).
        prefetch: ``knonik``/``memmap``: replay-buffer prefetch depth (threads).

    Returns:
        An iterable with ``close()``; ``loader.info`` holds ``storage``/``dataset``
        objects for inspection.
    """
    if kind == "knonik":
        from torchrl.data import TensorDictReplayBuffer

        from knonik_torchrl.samplers import KnonikWindowSampler
        from knonik_torchrl.storages.knonik_storage import KnonikStorage

        if not isinstance(source, (str, os.PathLike)):
            raise TypeError("make_loader('knonik', ...) takes one Knonik dataset directory.")
        storage = KnonikStorage(
            source,
            cache=cache,
            max_active_episodes=max_active_episodes,
            cache_dir=cache_dir,
            keys=[f"obs/{k}" for k in obs_keys] + ["actions"],
            num_workers=num_workers,
            episodes=episodes,
        )
        rb = TensorDictReplayBuffer(
            storage=storage,
            sampler=KnonikWindowSampler(seq_len, seed=seed),
            batch_size=batch_size,
            prefetch=prefetch,
        )
        return _Loader(
            kind,
            lambda: to_common(
                rb.sample(), kind, batch_size=batch_size, seq_len=seq_len, obs_keys=obs_keys
            ),
            storage.close,
            get_state=lambda: {"sampler": rb.sampler.state_dict()},
            set_state=lambda state: rb.sampler.load_state_dict(state["sampler"]),
            storage=storage,
            buffer=rb,
        )
    if kind == "robomimic-hdf5":
        return _robomimic_loader(
            source, batch_size, seq_len, obs_keys, seed, 2 if num_workers is None else num_workers
        )
    if kind in ("memmap", "compressed"):
        return _torchrl_loader(
            kind, source, batch_size, seq_len, obs_keys, seed, scratch_dir, prefetch
        )
    raise ValueError(f"make_loader: unknown kind {kind!r}; use one of {LOADER_KINDS}.")


def robomimic_dataset(
    file: str, seq_len: int = 10, obs_keys: Sequence[str] = DEFAULT_OBS_KEYS
) -> Any:
    """robomimic ``SequenceDataset`` of one LIBERO task file, as LIBERO's ``get_dataset``."""
    try:
        import robomimic.utils.obs_utils as ObsUtils
        from robomimic.utils.dataset import SequenceDataset
    except ImportError as e:
        raise ImportError(
            "the robomimic-hdf5 loader needs robomimic 0.3.0: pip install --no-deps "
            "robomimic==0.3.0 termcolor (without --no-deps it pulls torchvision and a CUDA torch)"
        ) from e
    modality = {
        "rgb": [k for k in obs_keys if k in IMAGE_KEYS],
        "low_dim": [k for k in obs_keys if k not in IMAGE_KEYS],
    }
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": modality})
    return SequenceDataset(
        hdf5_path=file,
        obs_keys=list(obs_keys),
        dataset_keys=["actions"],
        load_next_obs=False,
        frame_stack=1,
        seq_length=seq_len,
        pad_frame_stack=True,
        pad_seq_length=True,
        get_pad_mask=True,
        goal_mode=None,
        hdf5_cache_mode="low_dim",
        hdf5_use_swmr=False,
        hdf5_normalize_obs=None,
        filter_by_attribute=None,
    )


def _robomimic_loader(
    source: Any, batch_size: int, seq_len: int, obs_keys: Sequence[str], seed: int, num_workers: int
) -> _Loader:
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):  # robomimic prints progress bars
        datasets = [robomimic_dataset(f, seq_len, obs_keys) for f in _hdf5_files(source)]
    dataset: torch.utils.data.ConcatDataset = torch.utils.data.ConcatDataset(datasets)
    generator = torch.Generator().manual_seed(seed)
    sampler = _ResumableRandomSampler(dataset, generator)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=num_workers,
        persistent_workers=num_workers > 0,
        drop_last=True,
    )
    state: dict[str, Any] = {"it": None, "handed": 0}

    def next_batch() -> TensorDict:
        while True:
            if state["it"] is None:
                state["it"] = iter(loader)
            try:
                raw = next(state["it"])
            except StopIteration:
                state["it"], state["handed"] = None, 0
                continue
            state["handed"] += 1
            return to_common(
                raw, "robomimic-hdf5", batch_size=batch_size, seq_len=seq_len, obs_keys=obs_keys
            )

    def get_state() -> dict[str, Any]:
        if state["it"] is None:  # between passes: the next pass starts from the generator
            return {"pass_generator": generator.get_state(), "batches": 0}
        return {"pass_generator": sampler.pass_state.clone(), "batches": state["handed"]}

    def set_state(saved: dict[str, Any]) -> None:
        # The next iter(loader) starts a pass from here (persistent workers drop the
        # batches they had in flight when the DataLoader resets them).
        generator.set_state(saved["pass_generator"])
        sampler.skip = int(saved["batches"]) * batch_size
        state["it"], state["handed"] = None, int(saved["batches"])

    def close() -> None:
        it = state.get("it")
        state["it"] = None
        if it is not None and hasattr(it, "_shutdown_workers"):
            it._shutdown_workers()

    return _Loader(
        "robomimic-hdf5", next_batch, close, get_state=get_state, set_state=set_state,
        dataset=dataset, loader=loader,
    )


def _torchrl_loader(
    kind: str,
    source: Any,
    batch_size: int,
    seq_len: int,
    obs_keys: Sequence[str],
    seed: int,
    scratch_dir: Any,
    prefetch: int | None,
) -> _Loader:
    from torchrl.data import CompressedListStorage, LazyMemmapStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers.samplers import SliceSampler

    episodes = [
        _episode_td(arrays, i) for i, arrays in enumerate(read_source_episodes(source, obs_keys))
    ]
    total = sum(e.shape[0] for e in episodes)
    tmp = None
    if kind == "memmap":
        if scratch_dir is None:
            tmp = tempfile.TemporaryDirectory(prefix="knonik-memmap-")
            scratch_dir = tmp.name
        storage: Any = LazyMemmapStorage(total, scratch_dir=scratch_dir)
    else:
        storage = CompressedListStorage(total)
    filler = TensorDictReplayBuffer(storage=storage)
    for td in episodes:
        filler.extend(td)
    ids = torch.cat([e["episode"] for e in episodes])
    del episodes, filler
    # Tuned as a careful user of a static dataset would: boundaries given up front (never
    # read back from the storage), and no truncated/is_init flags (which re-read the
    # sampled rows, images included, from the storage).
    sampler = SliceSampler(
        slice_len=seq_len,
        trajectories=ids,
        strict_length=True,
        cache_values=True,
        truncated_key=None,
        init_key=None,
    )
    rb = TensorDictReplayBuffer(
        storage=storage,
        sampler=sampler,
        batch_size=batch_size * seq_len,
        prefetch=prefetch,
        generator=torch.Generator().manual_seed(seed),
    )

    def next_batch() -> TensorDict:
        return to_common(
            rb.sample(), kind, batch_size=batch_size, seq_len=seq_len, obs_keys=obs_keys
        )

    def close() -> None:
        if tmp is not None:
            tmp.cleanup()

    def set_state(state: dict[str, Any]) -> None:
        rb._rng.set_state(state["generator"])

    return _Loader(
        kind, next_batch, close,
        get_state=lambda: {"generator": rb._rng.get_state().clone()}, set_state=set_state,
        storage=storage, buffer=rb, scratch_dir=scratch_dir,
    )
