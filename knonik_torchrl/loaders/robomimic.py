"""The ``robomimic-hdf5`` loader: robomimic's ``SequenceDataset`` as LIBERO configures it.

``seq_length=10``, ``pad_seq_length`` and ``pad_frame_stack`` on,
``hdf5_cache_mode="low_dim"``, ``load_next_obs=False``, one dataset per task file,
concatenated, through ``torch.utils.data.DataLoader`` with a ``RandomSampler``;
``get_pad_mask=True`` so the batch carries the mask. Needs ``robomimic==0.3.0``
(``pip install --no-deps robomimic==0.3.0 termcolor``: its declared torchvision
dependency would replace the CPU torch).
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Iterator, Sequence, Sized
from typing import Any

import torch
import torch.utils.data
from tensordict import TensorDict

from knonik_torchrl.format.spec import ArraySpec, stream_kind
from knonik_torchrl.loaders.base import LoaderBase, LoaderOptions, stop_dataloader_workers
from knonik_torchrl.loaders.keys import DEFAULT_OBS_KEYS, stored_keys
from knonik_torchrl.loaders.sources import Source, check_demo_keys, hdf5_files

__all__ = ["RobomimicLoader", "ResumableRandomSampler", "camera_obs_keys", "robomimic_dataset"]


def _is_frames(batch: torch.Tensor) -> bool:
    """A collated camera batch: uint8 ``[B, T, H, W, C]``."""
    return batch.dtype == torch.uint8 and batch.ndim == 5


def robomimic_dataset(
    file: str, seq_len: int = 10, obs_keys: Sequence[str] = DEFAULT_OBS_KEYS
) -> Any:
    """robomimic ``SequenceDataset`` of one LIBERO task file, as LIBERO's ``get_dataset``.

    Raises:
        ImportError: robomimic is not installed.
        KeyError: a demo of ``file`` lacks one of ``obs_keys`` or ``actions`` (names the
            file and key; robomimic's own error names neither).
    """
    import h5py

    with h5py.File(file, "r") as f:
        for demo in f["data"]:
            check_demo_keys(file, f[f"data/{demo}"], stored_keys(obs_keys))
        cameras = camera_obs_keys(f["data"], obs_keys)
    try:
        import robomimic.utils.obs_utils as ObsUtils
        from robomimic.utils.dataset import SequenceDataset
    except ImportError as e:
        raise ImportError(
            "the robomimic-hdf5 loader needs robomimic 0.3.0: pip install --no-deps "
            "robomimic==0.3.0 termcolor (without --no-deps it pulls torchvision and a CUDA torch)"
        ) from e
    modality = {
        "rgb": [k for k in obs_keys if k in cameras],
        "low_dim": [k for k in obs_keys if k not in cameras],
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


def camera_obs_keys(data: Any, obs_keys: Sequence[str]) -> set[str]:
    """The keys of ``obs_keys`` that hold RGB frames in the HDF5 ``data`` group's demos.

    Decided by the data, as the format classifies streams (uint8 ``(T, H, W, 3)``, see
    :func:`~knonik_torchrl.format.spec.stream_kind`), not by LIBERO's camera names: a
    ``frontview_image`` camera is robomimic's ``rgb`` modality (read per window, never
    cached in RAM as ``low_dim`` keys are) and stays uint8 in the batch.
    """
    demos = list(data)
    if not demos:
        return set()
    first = data[demos[0]]
    specs = {k: ArraySpec(str(first[f"obs/{k}"].dtype), first[f"obs/{k}"].shape) for k in obs_keys}
    return {k for k, spec in specs.items() if stream_kind(spec) == "rgb"}


class ResumableRandomSampler(torch.utils.data.RandomSampler):
    """``RandomSampler`` (the same permutations for a generator) whose position restores.

    It records the generator state at the start of each pass (:attr:`pass_state`), and
    :meth:`restart` makes the next pass start from a saved pass state ``skip`` indices
    in, so a loader that knows how many batches it handed out continues exactly where
    it stopped without loading the skipped samples.

    Args:
        data_source: the dataset.
        generator: the generator the permutations come from (owned by the sampler).
    """

    def __init__(self, data_source: Sized, generator: torch.Generator) -> None:
        super().__init__(data_source, generator=generator)
        self._generator = generator
        self.pass_state: torch.Tensor = generator.get_state()
        self._skip = 0

    def __iter__(self) -> Iterator[int]:
        self.pass_state = self._generator.get_state()
        skip, self._skip = self._skip, 0
        for i, index in enumerate(super().__iter__()):
            if i >= skip:
                yield index

    def generator_state(self) -> torch.Tensor:
        """The generator's state now (where the next pass starts)."""
        return self._generator.get_state()

    def restart(self, pass_state: torch.Tensor, skip: int) -> None:
        """Start the next pass from ``pass_state``, ``skip`` indices in."""
        self._generator.set_state(pass_state)
        self._skip = int(skip)


class RobomimicLoader(LoaderBase):
    """LIBERO HDF5 files through robomimic's ``SequenceDataset`` and a ``DataLoader``.

    The position is the ``RandomSampler``'s generator at the start of the pass plus the
    batches handed out in it.

    Args:
        source: LIBERO HDF5 file(s) or a folder of them (one dataset per file).

    Keyword Args:
        batch_size, seq_len, obs_keys: the batch (``seq_len`` steps per window).
        seed: the sampler's generator seed.
        num_workers: DataLoader worker processes (LIBERO uses 4 on bigger machines).
    """

    kind = "robomimic-hdf5"

    def __init__(
        self,
        source: Source,
        *,
        batch_size: int = 32,
        seq_len: int = 10,
        obs_keys: Sequence[str] = DEFAULT_OBS_KEYS,
        seed: int = 0,
        num_workers: int = 2,
    ) -> None:
        super().__init__(batch_size=batch_size, seq_len=seq_len, obs_keys=obs_keys)
        with contextlib.redirect_stdout(io.StringIO()):  # robomimic prints progress bars
            datasets = [robomimic_dataset(f, seq_len, obs_keys) for f in hdf5_files(source)]
        self.dataset: torch.utils.data.ConcatDataset = torch.utils.data.ConcatDataset(datasets)
        self.sampler = ResumableRandomSampler(
            self.dataset, torch.Generator().manual_seed(seed)
        )
        self.dataloader: torch.utils.data.DataLoader = torch.utils.data.DataLoader(
            self.dataset,
            batch_size=batch_size,
            sampler=self.sampler,
            num_workers=num_workers,
            persistent_workers=num_workers > 0,
            drop_last=True,
        )
        self._pass: Iterator[Any] | None = None  # the DataLoader pass in progress
        self._handed = 0  # batches handed out in it
        self.info = {"dataset": self.dataset, "loader": self.dataloader}

    @classmethod
    def open(cls, source: Any, options: LoaderOptions) -> RobomimicLoader:
        return cls(
            source,
            batch_size=options.batch_size,
            seq_len=options.seq_len,
            obs_keys=options.obs_keys,
            seed=options.seed,
            num_workers=2 if options.num_workers is None else options.num_workers,
        )

    @classmethod
    def to_common(
        cls, batch: Any, *, batch_size: int, seq_len: int, obs_keys: Sequence[str]
    ) -> TensorDict:
        """A collated robomimic batch (``{"obs": {...}, "actions": ...}``) as a TensorDict.

        Cameras (uint8 ``[B, T, H, W, C]``) stay as robomimic returns them, proprio and
        actions become float32, and robomimic's ``obs["pad_mask"]`` ``[B, T, 1]`` becomes
        the bool ``"mask"``.
        """
        obs = batch["obs"]
        return TensorDict(
            {
                "obs": {k: obs[k] if _is_frames(obs[k]) else obs[k].float() for k in obs_keys},
                "actions": batch["actions"].float(),
                "mask": obs["pad_mask"].reshape(obs["pad_mask"].shape[:2]).bool(),
            },
            batch_size=batch["actions"].shape[:2],
        )

    def next_batch(self) -> TensorDict:
        while True:
            if self._pass is None:
                self._pass = iter(self.dataloader)
            try:
                raw = next(self._pass)
            except StopIteration:
                self._pass, self._handed = None, 0
                continue
            self._handed += 1
            return self.to_common(
                raw, batch_size=self.batch_size, seq_len=self.seq_len, obs_keys=self.obs_keys
            )

    def _position(self) -> dict[str, Any]:
        if self._pass is None:  # between passes: the next pass starts from the generator
            return {"pass_generator": self.sampler.generator_state(), "batches": 0}
        return {"pass_generator": self.sampler.pass_state.clone(), "batches": self._handed}

    def _restore(self, state: dict[str, Any]) -> None:
        # The next iter(dataloader) starts a pass from here (persistent workers drop the
        # batches they had in flight when the DataLoader resets them).
        batches = int(state["batches"])
        self.sampler.restart(state["pass_generator"], skip=batches * self.batch_size)
        self._pass, self._handed = None, batches

    def _release(self) -> None:
        it, self._pass = self._pass, None
        # A persistent-worker DataLoader keeps its iterator (and its workers) alive after
        # we drop ours, also between passes; torch offers no public call that stops them.
        if it is None:
            it = getattr(self.dataloader, "_iterator", None)
        if it is not None:
            # Receive the batches in flight before the workers exit: stopping them
            # mid-send aborts spawn-started workers (see stop_dataloader_workers).
            stop_dataloader_workers(it)
