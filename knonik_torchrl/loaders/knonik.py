"""The ``knonik`` loader: ``TensorDictReplayBuffer(KnonikStorage, KnonikWindowSampler)``."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from tensordict import TensorDict

from knonik_torchrl.loaders.base import LoaderBase, LoaderOptions
from knonik_torchrl.loaders.keys import DEFAULT_OBS_KEYS, stored_keys

if TYPE_CHECKING:
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

__all__ = ["KnonikLoader"]


class KnonikLoader(LoaderBase):
    """Windows of a Knonik dataset through TorchRL's replay buffer.

    Args:
        source: a Knonik dataset directory.

    Keyword Args:
        batch_size, seq_len, obs_keys: the batch (``seq_len`` steps per window).
        seed: the :class:`~knonik_torchrl.samplers.KnonikWindowSampler` seed.
        num_workers, cache, max_active_episodes, cache_dir, episodes: the
            :class:`~knonik_torchrl.storages.KnonikStorage` (decode threads, cache mode,
            cap, cache folder, visible episodes).
        prefetch: replay-buffer prefetch depth (threads that sample ahead: the saved
            position is then not exact).
        storage_options: options of a dataset URL's filesystem (``s3://``...).
        cache_limit, tier_limit: the mmap cache's disk budget, the ram cache's
            compressed tier (bytes or ``"20GB"``).
        without_replacement: draw each window once per pass over the dataset, in a
            seeded order (as robomimic's ``RandomSampler`` does), instead of uniformly
            with replacement (default). Batches stay full: the fewer than
            ``batch_size`` windows an epoch has left after its last full batch are
            skipped (``drop_last``; the next epoch's order differs).

    Raises:
        TypeError: ``source`` is not one path.
    """

    kind = "knonik"

    def __init__(
        self,
        source: str | os.PathLike[str],
        *,
        batch_size: int = 32,
        seq_len: int = 10,
        obs_keys: Sequence[str] = DEFAULT_OBS_KEYS,
        seed: int = 0,
        num_workers: int | None = None,
        cache: str = "mmap",
        max_active_episodes: int | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        episodes: Sequence[int] | None = None,
        prefetch: int | None = None,
        storage_options: Mapping[str, Any] | None = None,
        cache_limit: int | str | None = None,
        tier_limit: int | str | None = None,
        without_replacement: bool = False,
    ) -> None:
        from torchrl.data import TensorDictReplayBuffer

        from knonik_torchrl.samplers import KnonikWindowSampler
        from knonik_torchrl.storages import KnonikStorage

        if not isinstance(source, (str, os.PathLike)):
            raise TypeError(
                f"make_loader('knonik', ...) takes one Knonik dataset directory, got a "
                f"{type(source).__name__}; pass a single path."
            )
        super().__init__(batch_size=batch_size, seq_len=seq_len, obs_keys=obs_keys)
        self.storage: KnonikStorage = KnonikStorage(
            source,
            cache=cache,
            max_active_episodes=max_active_episodes,
            cache_dir=cache_dir,
            keys=stored_keys(obs_keys),
            num_workers=num_workers,
            episodes=episodes,
            storage_options=None if storage_options is None else dict(storage_options),
            cache_limit=cache_limit,
            tier_limit=tier_limit,
        )
        self._prefetch = prefetch
        self.sampler: KnonikWindowSampler = KnonikWindowSampler(
            # drop_last: full batches for the trainers, an epoch's remainder skipped
            seq_len, seed=seed, without_replacement=without_replacement, drop_last=True
        )
        if self.sampler.world_size > 1 and len(self.storage):
            from knonik_torchrl.loaders.dataloader import rank_window_counts

            try:  # on every rank, before training: a rank without windows would fail alone
                rank_window_counts(self.sampler, self.storage.episode_lengths,
                                   where="make_loader('knonik')")  # fmt: skip
            except ValueError:
                self.storage.close()
                raise
        self.buffer: TensorDictReplayBuffer = TensorDictReplayBuffer(
            storage=self.storage, sampler=self.sampler, batch_size=batch_size, prefetch=prefetch
        )
        self.info = {"storage": self.storage, "buffer": self.buffer}

    @classmethod
    def open(cls, source: Any, options: LoaderOptions) -> KnonikLoader:
        return cls(
            source,
            batch_size=options.batch_size,
            seq_len=options.seq_len,
            obs_keys=options.obs_keys,
            seed=options.seed,
            num_workers=options.num_workers,
            cache=options.cache,
            max_active_episodes=options.max_active_episodes,
            cache_dir=options.cache_dir,
            episodes=options.episodes,
            prefetch=options.prefetch,
            storage_options=options.storage_options,
            cache_limit=options.cache_limit,
            tier_limit=options.tier_limit,
            without_replacement=options.without_replacement,
        )

    @classmethod
    def to_common(
        cls, batch: Any, *, batch_size: int, seq_len: int, obs_keys: Sequence[str]
    ) -> TensorDict:
        """A sampled ``[B, T]`` batch, cut to the common keys (its ``"mask"`` kept).

        Raises:
            TypeError: ``batch`` is not a TensorDict.
        """
        batch = cls._require_tensordict(batch)
        keys = [("obs", k) for k in obs_keys]
        return batch.select(*keys, "actions", "mask")  # one selection, nothing revalidated

    def next_batch(self) -> TensorDict:
        if self._prefetch:  # the buffer's threads sample (and copy) ahead
            return self._sample()
        # The replay buffer's own work (merging the sampler's info) and the selection run
        # before the copies, so that nothing but the return runs after them, cold:
        # KnonikStorage.defer_copies.
        copies = self.storage.defer_copies()
        try:
            batch = self._sample()
        finally:
            self.storage.end_deferred_copies()
        for copy in copies:
            copy()
        return batch

    def _sample(self) -> TensorDict:
        return self.to_common(
            self.buffer.sample(),
            batch_size=self.batch_size,
            seq_len=self.seq_len,
            obs_keys=self.obs_keys,
        )

    @property
    def epoch_batches(self) -> int | None:
        """Full batches in one epoch without replacement, ``None`` with replacement.

        The smallest rank's windows // ``batch_size`` (one rank: the dataset's), as
        :func:`~knonik_torchrl.loaders.make_dataloader`'s pass: a trainer epoch of this
        many batches stays within one sampler epoch on every rank, so no window is drawn
        twice in it. At least 1: fewer windows than one batch give one short batch of
        them all. With replacement an epoch is a nominal length the trainer chooses.
        """
        if not self.sampler.without_replacement:
            return None
        return max(1, self.sampler.epoch_windows(self.storage) // self.batch_size)

    def _position(self) -> dict[str, Any]:
        return {"sampler": self.sampler.state_dict()}

    def _restore(self, state: dict[str, Any]) -> None:
        self.sampler.load_state_dict(state["sampler"])

    def _release(self) -> None:
        self.storage.close()
