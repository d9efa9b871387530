"""TorchRL's own storages as baselines: ``memmap`` and ``compressed``, both with ``SliceSampler``.

* ``"memmap"``: ``LazyMemmapStorage`` (uncompressed files) + ``SliceSampler``;
* ``"compressed"``: ``CompressedListStorage`` (zstd per step) + ``SliceSampler``.

Both load every episode of LIBERO HDF5 files or of a Knonik dataset up front and sample
windows inside episodes only, as ``SliceSampler(strict_length=True)`` does (so their
``"mask"`` is all True). The position is the buffer's generator.
"""

from __future__ import annotations

import os
import tempfile
from abc import abstractmethod
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from knonik_torchrl.errors import EpisodeNotFoundError
from knonik_torchrl.loaders.base import LoaderBase, LoaderOptions
from knonik_torchrl.loaders.keys import DEFAULT_OBS_KEYS
from knonik_torchrl.loaders.sources import Source, iter_source_episodes

__all__ = ["SliceLoader", "MemmapLoader", "CompressedLoader", "episode_tensordict"]


def episode_tensordict(arrays: dict[str, np.ndarray], episode: int) -> TensorDict:
    """One episode as a ``[n]`` TensorDict: nested keys (floats as float32) and ``"episode"``."""
    n = len(arrays["actions"])
    td = TensorDict({}, [n])
    for key, value in arrays.items():
        value = value.astype(np.float32) if value.dtype.kind == "f" else value
        td.set(tuple(key.split("/")), torch.from_numpy(np.ascontiguousarray(value)))
    td.set("episode", torch.full((n,), episode, dtype=torch.int64))
    return td


class SliceLoader(LoaderBase):
    """A TorchRL storage filled with every episode, sampled by ``SliceSampler``.

    A subclass makes the storage (:meth:`_make_storage`); the rest is shared.

    Args:
        source: LIBERO HDF5 file(s) / a folder of them, or a Knonik dataset directory.

    Keyword Args:
        batch_size, seq_len, obs_keys: the batch (``seq_len`` steps per window).
        seed: the buffer's generator seed.
        prefetch: replay-buffer prefetch depth (threads that sample ahead: the saved
            position is then not exact).
    """

    def __init__(
        self,
        source: Source,
        *,
        batch_size: int = 32,
        seq_len: int = 10,
        obs_keys: Sequence[str] = DEFAULT_OBS_KEYS,
        seed: int = 0,
        prefetch: int | None = None,
    ) -> None:
        from torchrl.data import TensorDictReplayBuffer
        from torchrl.data.replay_buffers.samplers import SliceSampler

        super().__init__(batch_size=batch_size, seq_len=seq_len, obs_keys=obs_keys)
        episodes = [episode_tensordict(a, i) for i, a in iter_source_episodes(source, obs_keys)]
        if not episodes:
            raise EpisodeNotFoundError(
                f"{type(self).__name__}: {source} holds no episode to load (every episode "
                "is quarantined, or the source is empty); release episodes with knonik "
                "quarantine DS --remove IDS (or Dataset(path).update_quarantine(remove=[...])), or "
                "pass another source"
            )
        self.storage: Any = self._make_storage(sum(e.shape[0] for e in episodes))
        filler = TensorDictReplayBuffer(storage=self.storage)
        for td in episodes:
            filler.extend(td)
        ids = torch.cat([e["episode"] for e in episodes])
        del episodes, filler
        # Tuned as a careful user of a static dataset would: boundaries given up front
        # (never read back from the storage), and no truncated/is_init flags (which
        # re-read the sampled rows, images included, from the storage).
        sampler = SliceSampler(
            slice_len=seq_len,
            trajectories=ids,
            strict_length=True,
            cache_values=True,
            truncated_key=None,
            init_key=None,
        )
        # The buffer samples with this generator object (``set_rng`` keeps it), so its
        # state is the loader's position.
        self._generator = torch.Generator().manual_seed(seed)
        self.buffer = TensorDictReplayBuffer(
            storage=self.storage,
            sampler=sampler,
            batch_size=batch_size * seq_len,
            prefetch=prefetch,
            generator=self._generator,
        )
        self.info = {"storage": self.storage, "buffer": self.buffer}

    @abstractmethod
    def _make_storage(self, steps: int) -> Any:
        """An empty TorchRL storage for ``steps`` steps."""

    @classmethod
    def to_common(
        cls, batch: Any, *, batch_size: int, seq_len: int, obs_keys: Sequence[str]
    ) -> TensorDict:
        """``batch_size * seq_len`` sampled steps as ``[B, T]`` windows, ``"mask"`` all True.

        Raises:
            TypeError: ``batch`` is not a TensorDict.
        """
        batch = cls._require_tensordict(batch)
        batch = batch.reshape(batch_size, seq_len)
        keys = [("obs", k) for k in obs_keys] + ["actions"]
        out = batch.select(*keys)
        out.set("mask", torch.ones(batch_size, seq_len, dtype=torch.bool))
        return out

    def next_batch(self) -> TensorDict:
        return self.to_common(
            self.buffer.sample(),
            batch_size=self.batch_size,
            seq_len=self.seq_len,
            obs_keys=self.obs_keys,
        )

    def _position(self) -> dict[str, Any]:
        return {"generator": self._generator.get_state().clone()}

    def _restore(self, state: dict[str, Any]) -> None:
        self._generator.set_state(state["generator"])

    def _release(self) -> None:
        pass


class MemmapLoader(SliceLoader):
    """TorchRL ``LazyMemmapStorage`` (uncompressed files) + ``SliceSampler``.

    Keyword Args:
        scratch_dir: where the storage writes its files (default: a temporary
            directory, removed by ``close()``).
        **kwargs: :class:`SliceLoader` arguments.
    """

    kind = "memmap"

    def __init__(
        self,
        source: Source,
        *,
        scratch_dir: str | os.PathLike[str] | None = None,
        **kwargs: Any,
    ) -> None:
        self._scratch_request = scratch_dir
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        super().__init__(source, **kwargs)
        self.info["scratch_dir"] = self.scratch_dir

    @classmethod
    def open(cls, source: Any, options: LoaderOptions) -> MemmapLoader:
        return cls(
            source,
            batch_size=options.batch_size,
            seq_len=options.seq_len,
            obs_keys=options.obs_keys,
            seed=options.seed,
            prefetch=options.prefetch,
            scratch_dir=options.scratch_dir,
        )

    def _make_storage(self, steps: int) -> Any:
        from torchrl.data import LazyMemmapStorage

        if self._scratch_request is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="knonik-memmap-")
            self.scratch_dir: str | os.PathLike[str] = self._tmp.name
        else:
            self.scratch_dir = self._scratch_request
        return LazyMemmapStorage(steps, scratch_dir=self.scratch_dir)

    def _release(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()


class CompressedLoader(SliceLoader):
    """TorchRL ``CompressedListStorage`` (zstd per step) + ``SliceSampler``.

    A benchmark baseline only: ``knonik train`` does not offer it.

    Keyword Args:
        **kwargs: :class:`SliceLoader` arguments.
    """

    kind = "compressed"
    for_training = False

    def __init__(self, source: Source, **kwargs: Any) -> None:
        super().__init__(source, **kwargs)
        self.info["scratch_dir"] = None

    @classmethod
    def open(cls, source: Any, options: LoaderOptions) -> CompressedLoader:
        return cls(
            source,
            batch_size=options.batch_size,
            seq_len=options.seq_len,
            obs_keys=options.obs_keys,
            seed=options.seed,
            prefetch=options.prefetch,
        )

    def _make_storage(self, steps: int) -> Any:
        from torchrl.data import CompressedListStorage

        return CompressedListStorage(steps)
