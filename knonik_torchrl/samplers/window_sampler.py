"""KnonikWindowSampler: ``[B, T]`` windows that never cross an episode boundary.

The sampler sees only ``len(storage)``, ``storage.episode_lengths`` and
``storage.prefetch(episode_ids)`` (plus, optionally, ``storage.budget``, the storage's
residency budget, to size its active pool: :class:`~knonik_torchrl.samplers.pool.PoolBudget`).
It never reads stored data to find episode boundaries.

It is a thin composition: a :class:`~knonik_torchrl.samplers.shard.RankShard` (this
rank's episodes, windows and seeded orders, rebuilt when the storage changes), one order
over all windows chosen by the arguments (:class:`~knonik_torchrl.samplers.orders.UniformOrder`
or :class:`~knonik_torchrl.samplers.orders.EpochOrder`), the
:class:`~knonik_torchrl.samplers.pool.ActivePoolOrder` used instead while the storage
caps its decoded episodes (or a ``pool_size`` is given), a
:class:`~knonik_torchrl.samplers.warmup.WarmupSchedule`, and the ``DRAW_STREAM``
generator they share. Each part has its own ``state_dict``; the sampler's nests them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.data.replay_buffers.samplers import Sampler

from knonik_torchrl.format.spec import as_index
from knonik_torchrl.samplers.orders import EpochOrder, UniformOrder, WindowOrder
from knonik_torchrl.samplers.pool import ActivePoolOrder, Hint, pool_capacity
from knonik_torchrl.samplers.shard import RankShard
from knonik_torchrl.samplers.streams import draw_generator
from knonik_torchrl.samplers.warmup import WarmupSchedule

__all__ = ["KnonikWindowSampler", "distributed_rank"]

_STATE_FILE = "sampler_state.json"
#: Constructor options a state must have been saved with (the warm-up ones only while
#: the saved warm-up was still running).
_OPTIONS = (
    "seq_len",
    "frame_stack",
    "pad",
    "shuffle",
    "without_replacement",
    "drop_last",
    "rank",
    "world_size",
    "warmup",
    "warmup_episodes",
)
_STATE_KEYS = ("seed", *_OPTIONS, "rng", "order", "pool", "warmup_schedule", "geometry")
#: Most episodes a warm-up hint names after the first batch: the permutation's first ones,
#: decoded in the background (a hint of every episode would cost the storage more than a
#: batch on a large dataset: each batch must stay O(batch x log episodes)).
_WARMUP_HINT = 1024


def distributed_rank(rank: int | None = None, world_size: int | None = None) -> tuple[int, int]:
    """``(rank, world_size)``: each argument given, else ``torch.distributed``'s when its
    default process group is initialised (under ``torchrun``), else ``0`` / ``1``.

    Examples:
        >>> distributed_rank()  # no process group here
        (0, 1)
        >>> distributed_rank(1, 4)
        (1, 4)
    """
    if rank is None or world_size is None:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            rank = dist.get_rank() if rank is None else rank
            world_size = dist.get_world_size() if world_size is None else world_size
    return (0 if rank is None else int(rank)), (1 if world_size is None else int(world_size))


def _prefetch_hint(storage: Any, shard: RankShard) -> Hint | None:
    """``storage.prefetch`` over sub-episodes of ``shard`` (None: the storage has none)."""
    prefetch = getattr(storage, "prefetch", None)
    if prefetch is None:
        return None

    def hint(sub_episodes: Sequence[int] | np.ndarray) -> None:
        prefetch(shard.storage_ids(sub_episodes))

    return hint


def _whole(value: Any, name: str) -> int:
    """An integer argument (a float such as 2.5 was truncated; bools are refused too)."""
    try:
        return as_index(value)
    except TypeError:
        raise TypeError(
            f"KnonikWindowSampler: {name} must be an int, got {value!r} "
            f"({type(value).__name__})."
        ) from None


class KnonikWindowSampler(Sampler):
    """Samples windows of ``seq_len`` steps from whole episodes.

    The sampled index is a ``[batch_size, frame_stack - 1 + seq_len]`` int64 tensor of
    step indices; ``info["mask"]`` (bool, same shape) is False on padded steps, and
    :class:`~torchrl.data.TensorDictReplayBuffer` merges it into the sampled TensorDict.
    Padding follows robomimic's ``SequenceDataset(seq_length=seq_len,
    pad_seq_length=True, pad_frame_stack=True)``: with ``pad=True`` every step anchors a
    window and out-of-episode steps repeat the edge step.

    Three orders:

    * default: uniform over every window start of the (rank's share of the) dataset, with
      replacement: a true global shuffle;
    * ``without_replacement=True``: epoch-style, a seeded permutation of all windows per
      epoch (``shuffle=False``: in order); ``ran_out`` turns True when an epoch ends, so
      ``for batch in rb`` yields one epoch per pass, each window once. As TorchRL's
      ``SamplerWithoutReplacement``, the epoch's last batch is short (the windows left)
      unless ``drop_last=True`` skips them. The permutation is a seeded bijection
      evaluated a batch at a time, never an array of all windows;
    * an active pool, when ``pool_size`` is given or the storage has
      ``max_active_episodes=k`` (the pool then holds at most ``k - prefetch_depth``
      episodes and at most as many mean-sized episodes' steps, ``storage.budget.
      pool_limits(prefetch_depth)``, so the pool and
      the episodes decoded ahead fit in the storage's cache, which caps episodes and
      bytes; a long episode simply leaves fewer places): episodes enter in a seeded global
      permutation, windows are drawn from the pool in proportion to episode length and
      without replacement inside an episode, an episode retires once it has yielded all
      its windows (the first pool is staggered so retirements are spread out), and the
      next one, already decoded in the background, takes its place. The pool's order is
      one endless stream; with ``without_replacement=True`` (or ``shuffle=False``) it is
      cut into passes of one epoch's worth of windows (``ran_out`` after each; the last
      batch short unless ``drop_last``): a visit never repeats a window, but a pass is
      not an exact permutation (the staggered first pool, visits straddling passes).

    Warm-up (``warmup=True``, the default): uniform sampling makes the very first batch
    touch most episodes (32 windows over 50 episodes touch ~24), and a cold cache must
    decode all of them before that batch exists. So the first batches of a fresh
    sampler draw only from a growing prefix of the seeded episode permutation: batch
    ``b`` draws from the first ``warmup_episodes * 2**b`` episodes (at least enough to
    hold ``batch_size`` windows), uniformly over their windows, and the storage is asked
    to ``prefetch`` the episodes in that same order (at most the first 1024), so the
    background decoders work ahead of the prefix (the first batch asks only for its own
    episodes, so no other decode competes with them). Setup is O(episodes), once; every
    batch, the warm-up's included, O(batch x log episodes). With an active pool the same
    schedule bounds how many pool episodes are live. The warm-up ends at the first batch
    whose prefix would cover every episode (the pool): about ``log2(episodes)`` batches.
    During it the batches are **not** uniform: windows of early episodes of the permutation are
    over-represented and batches are correlated; with ``without_replacement=True`` the
    warm-up only reorders the first epoch (each window still comes exactly once).
    Afterwards the order is exactly the strict one: uniform over every window start (or
    the usual active pool). The schedule depends only on the batch index, the batch
    size and the seed, never on timing or on what the cache holds (so a restarted run
    with a warm cache repeats it); ``warmup=False`` samples strictly from batch 0.
    ``shuffle=False`` without a pool needs no warm-up (windows come in episode order)
    and has none.

    Args:
        seq_len: steps from the anchor on (robomimic's ``seq_length``).

    Keyword Args:
        seed: seeds every random choice; ``None`` draws one (kept in ``state_dict``), or,
            with ``world_size > 1``, is 0 on every rank, as ``DistributedSampler``'s default
            (the ranks must agree on the seed: their shards come from it).
        pad: robomimic padding on both ends (``pad_seq_length`` and ``pad_frame_stack``).
        shuffle: False samples windows (and pool episodes) in order.
        frame_stack: robomimic's ``frame_stack``; the window starts ``frame_stack - 1``
            steps before its anchor.
        without_replacement: epoch-style order instead of sampling with replacement.
        drop_last: epoch-style orders: end each epoch (pass) after its last full batch
            instead of drawing a short batch of the windows left (TorchRL's
            ``SamplerWithoutReplacement(drop_last=...)``).
        pool_size: active-pool size; ``None`` derives it from the storage's budget
            (``storage.budget.capacity``; no pool when the storage has no count cap).
        prefetch_depth: episodes decoded ahead of the pool; ``None`` picks 1 or 2.
        warmup: draw the first batches from a growing prefix of the episode permutation
            (see above); False samples strictly uniformly (or from the full pool) from the
            first batch on.
        warmup_episodes: episodes the first batch draws from (it doubles every batch);
            pick how many episodes decode in about a second.
        rank, world_size: this process's share of the episodes (a seeded split, the same
            on every rank): ranks never see each other's episodes. ``None`` (default):
            ``torch.distributed``'s rank and world size when its process group is
            initialised (every rank of a ``torchrun`` job), else ``0`` and ``1``
            (:func:`distributed_rank`); an explicit value always wins.

    Examples:
        >>> import numpy as np
        >>> class Lengths:  # the sampler needs nothing more from a storage
        ...     episode_lengths = np.array([3, 5])
        ...     def __len__(self): return 8
        ...     def prefetch(self, ids): pass
        >>> s = KnonikWindowSampler(4, seed=0)
        >>> index, info = s.sample(Lengths(), 2)
        >>> index.shape, info["mask"].dtype
        (torch.Size([2, 4]), torch.bool)
    """

    def __init__(
        self,
        seq_len: int = 10,
        *,
        seed: int | None = None,
        pad: bool = True,
        shuffle: bool = True,
        frame_stack: int = 1,
        without_replacement: bool = False,
        drop_last: bool = False,
        pool_size: int | None = None,
        prefetch_depth: int | None = None,
        rank: int | None = None,
        world_size: int | None = None,
        warmup: bool = True,
        warmup_episodes: int = 1,
    ) -> None:
        rank, world_size = distributed_rank(rank, world_size)
        seq_len, frame_stack = _whole(seq_len, "seq_len"), _whole(frame_stack, "frame_stack")
        pool_size = None if pool_size is None else _whole(pool_size, "pool_size")
        prefetch_depth = None if prefetch_depth is None else _whole(prefetch_depth,
                                                                    "prefetch_depth")
        warmup_episodes = _whole(warmup_episodes, "warmup_episodes")
        seed = None if seed is None else _whole(seed, "seed")
        if seed is not None and seed < 0:
            raise ValueError(
                f"KnonikWindowSampler: seed must be an int >= 0 (or None: a random one), "
                f"got {seed}."
            )
        if seq_len < 1 or frame_stack < 1:
            raise ValueError(
                f"KnonikWindowSampler: seq_len and frame_stack must be >= 1, got "
                f"seq_len={seq_len}, frame_stack={frame_stack}."
            )
        if not 0 <= rank < world_size:
            raise ValueError(
                f"KnonikWindowSampler: rank must be in [0, world_size), got rank={rank}, "
                f"world_size={world_size}."
            )
        if pool_size is not None and pool_size < 1:
            raise ValueError(f"KnonikWindowSampler: pool_size must be >= 1, got {pool_size}.")
        if prefetch_depth is not None and prefetch_depth < 0:
            raise ValueError(
                f"KnonikWindowSampler: prefetch_depth must be >= 0, got {prefetch_depth}."
            )
        if warmup_episodes < 1:
            raise ValueError(
                f"KnonikWindowSampler: warmup_episodes must be >= 1, got {warmup_episodes}; "
                "pass warmup=False to sample without a warm-up."
            )
        self.seq_len = int(seq_len)
        self.frame_stack = int(frame_stack)
        self.pad = bool(pad)
        self.shuffle = bool(shuffle)
        self.without_replacement = bool(without_replacement)
        self.drop_last = bool(drop_last)
        self.pool_size = pool_size
        self.prefetch_depth = prefetch_depth
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.warmup = bool(warmup)
        self.warmup_episodes = int(warmup_episodes)
        if seed is None:  # ranks must agree without talking: one fixed seed for them all
            seed = 0 if self.world_size > 1 else int(np.random.default_rng().integers(2**63))
        self.seed = int(seed)
        # set by load_state_dict, checked (once) when the next storage is seen
        self._expected_geometry: tuple[int, ...] | None = None
        self._reset()

    # ------------------------------------------------------------------ state
    def _reset(self) -> None:
        # not ``_rng``: TorchRL's Sampler has that attribute (the replay buffer sets it,
        # pickling clears it)
        self._np_rng = draw_generator(self.seed)
        self._order: WindowOrder = (
            EpochOrder(self.drop_last)
            if self.without_replacement or not self.shuffle
            else UniformOrder()
        )
        self._active_pool = ActivePoolOrder()
        self._schedule = WarmupSchedule(self.warmup_episodes, warming=self.warmup)
        self._shard: RankShard | None = None
        # the storage's lengths object and len() the shard was last checked against
        self._seen: tuple[Any, int] = (None, -1)
        self._last_draw = (0, False)  # the last batch size, and whether the pool drew it

    def _ensure_geometry(self, storage: Any) -> RankShard:
        """The shard of ``storage`` (rebuilt when its episodes changed).

        O(1) while the storage hands out the same lengths array and ``len(storage)``
        stays the same; otherwise the lengths are summed (O(episodes)) and compared.
        """
        raw = storage.episode_lengths
        steps = len(storage)
        if self._shard is not None and raw is self._seen[0] and steps == self._seen[1]:
            return self._shard
        lengths = np.asarray(raw, dtype=np.int64)
        sig = (int(lengths.size), int(lengths.sum()))
        if self._shard is not None and sig == self._shard.signature:
            self._seen = (raw, steps)
            return self._shard
        expected, self._expected_geometry = self._expected_geometry, None
        # a storage grown by appends since the state was saved (an online run resumed:
        # loads, collect, sample) is accepted as growth after a draw is
        grown = expected is not None and sig[0] > expected[0] and int(
            lengths[: expected[0]].sum()) == expected[1]
        if expected is not None and expected != sig and not grown:
            raise ValueError(
                f"KnonikWindowSampler: the loaded state was saved for a storage of "
                f"{expected[0]} episodes / {expected[1]} steps, but this storage has "
                f"{sig[0]} episodes / {sig[1]} steps; load it with the same storage (or "
                "one grown from it by appends)."
            )
        shard = RankShard(
            lengths, seq_len=self.seq_len, frame_stack=self.frame_stack, pad=self.pad,
            seed=self.seed, shuffle=self.shuffle, rank=self.rank, world_size=self.world_size,
        )
        if self._shard is not None or grown:  # the storage grew: start the pool over
            self._active_pool.restart()
        self._shard = shard
        if len(shard.windows) == 0:
            shown = shard.lengths[:8].tolist()
            more = "..." if shard.lengths.size > 8 else ""
            raise ValueError(
                f"KnonikWindowSampler: no window of seq_len={self.seq_len}, "
                f"frame_stack={self.frame_stack}, pad={self.pad} fits in the "
                f"{shard.episodes.size} episode(s) of rank {self.rank}/{self.world_size} "
                f"(lengths {shown}{more}): {self._no_window_fix(lengths)}."
            )
        self._seen = (raw, steps)
        return shard

    def _no_window_fix(self, lengths: np.ndarray) -> str:
        """What to change when this rank's episodes yield no window (the settings decide)."""
        assert self._shard is not None
        if int(self._shard.lengths.sum()) == 0:  # no steps at all: no setting helps
            if lengths.size == 0:
                return (
                    "the storage holds no episodes; add some, or check its episodes= and "
                    "quarantine filters"
                )
            if self._shard.episodes.size == 0:
                return (
                    f"the storage's {lengths.size} episode(s) do not reach this rank; use "
                    f"world_size <= {lengths.size} or add episodes"
                )
            return "its episodes hold no steps; add non-empty episodes"
        stack = " or a smaller frame_stack" if self.frame_stack > 1 else ""
        return f"use pad=True (every step then anchors a window) or a shorter seq_len{stack}"

    # --------------------------------------------------------------- sampling
    def _draw(self, storage: Any, batch_size: int) -> tuple[RankShard, np.ndarray, np.ndarray]:
        """The shard, and ``(sub_episode, anchor)`` of ``batch_size`` windows; hints prefetches.

        ``batch_size=0`` draws nothing and moves nothing (an empty batch, as TorchRL's
        samplers give).
        """
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or (
            batch_size < 0
        ):
            raise ValueError(
                f"KnonikWindowSampler: batch_size must be an int >= 0 (windows per batch), "
                f"got {batch_size!r}."
            )
        shard = self._ensure_geometry(storage)
        if batch_size == 0:
            empty = np.zeros(0, dtype=np.int64)
            return shard, empty, empty
        hint = _prefetch_hint(storage, shard)
        capacity = pool_capacity(
            self.pool_size, self.prefetch_depth, getattr(storage, "budget", None)
        )
        self._last_draw = (int(batch_size), capacity is not None)
        if capacity is not None:
            self._order.ran_out = False
            pool, windows = self._active_pool, shard.epoch_windows
            passes = isinstance(self._order, EpochOrder)  # an epoch's worth per pass
            count = pool.pass_batch(windows, batch_size, self.drop_last) if passes else batch_size
            sub_eps, anchors = pool.draw(shard, self._np_rng, count, capacity, self._schedule,
                                         hint)  # fmt: skip
            if passes:
                skipped = pool.end_pass(count, windows, batch_size, self.drop_last)
                if skipped:  # drop_last: the pass's remainder is drawn and dropped
                    pool.draw(shard, self._np_rng, skipped, capacity, self._schedule, hint)
            return shard, sub_eps, anchors
        self._active_pool.ran_out = False
        if self._schedule.warming and not self.shuffle:
            self._schedule.stop()  # in order, windows already come one episode after another
        prefix = None
        if self._schedule.warming:
            size = self._schedule.prefix_held(shard.warmup_held, batch_size)
            if size is not None:
                prefix = size
                if hint is not None:  # the first batch asks only for its own episodes
                    order = shard.warmup_order
                    hint(order[: size if self._schedule.first else _WARMUP_HINT])
                self._schedule.advance()
        sub_eps, anchors = self._order.draw(shard, self._np_rng, batch_size, prefix)
        return shard, sub_eps, anchors

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        shard, sub_eps, anchors = self._draw(storage, batch_size)
        index, mask = shard.index.steps(shard.episodes[sub_eps], anchors)
        return torch.from_numpy(index), {"mask": torch.from_numpy(mask)}

    def sample_windows(self, storage: Any, batch_size: int) -> np.ndarray:
        """Flat window ids (over all visible episodes) of the next ``batch_size`` windows."""
        shard, sub_eps, anchors = self._draw(storage, batch_size)
        return shard.index.window_id(shard.episodes[sub_eps], anchors)

    def sampleable_count(self, storage: Any) -> int:
        """Windows this rank draws from in ``storage`` (its share; an epoch without
        replacement draws the smallest rank's count of them on every rank).

        0 for an empty storage. What ``make_dataloader`` divides by the batch size for
        the batches of a pass.

        Raises:
            ValueError: the storage has steps but no window of this geometry fits in this
                rank's episodes; or a loaded state was saved for another storage.

        Examples:
            >>> class Lengths:
            ...     episode_lengths = np.array([3, 12])
            ...     def __len__(self): return 15
            >>> KnonikWindowSampler(10, pad=False).sampleable_count(Lengths())
            3
        """
        if len(storage) == 0:
            return 0
        return len(self._ensure_geometry(storage).windows)

    def epoch_windows(self, storage: Any) -> int:
        """Windows an epoch without replacement draws on this rank: its share, or the
        smallest rank's in a job (``RankShard.epoch_windows``); as :meth:`sampleable_count`."""
        return self._ensure_geometry(storage).epoch_windows if len(storage) else 0

    def _sampleable_count(self, storage: Any, batch_size: int) -> int:
        """TorchRL's hook (``Sampler.can_sample`` calls it): :meth:`sampleable_count`."""
        return self.sampleable_count(storage)

    @property
    def _remaining_batches(self) -> int:
        """Batches left in this epoch (pass) at the last batch size: TorchRL's prefetch
        queues no more than that, so that ``for batch in rb`` stays one epoch with
        ``prefetch``. Endless orders (uniform) have no end."""
        endless = int(torch.iinfo(torch.int64).max)
        size, pooled = self._last_draw
        shard = self._shard
        if shard is None or size <= 0 or not isinstance(self._order, EpochOrder):
            return endless
        n = shard.epoch_windows
        left = n - (self._active_pool.pass_drawn if pooled else self._order.yielded)
        if self.drop_last and n >= size:
            return max(0, left) // size
        return -(-max(0, left) // size)

    @_remaining_batches.setter
    def _remaining_batches(self, value: int) -> None:
        pass  # derived from the order's position (TorchRL's base class declares it)

    @property
    def ran_out(self) -> bool:
        """True after a draw that ended an epoch (``without_replacement`` or no shuffle).

        Settable, as TorchRL's ``SamplerWithoutReplacement.ran_out``: the flag alone (the
        epoch position stays), which ``ReplayBuffer.__iter__`` clears at the start of each
        pass; the next draw sets it again.
        """
        return self._order.ran_out or self._active_pool.ran_out

    @ran_out.setter
    def ran_out(self, value: bool) -> None:
        self._order.ran_out = self._active_pool.ran_out = bool(value)

    # ------------------------------------------------------------ persistence
    def _empty(self) -> None:
        self._reset()

    def state_dict(self) -> dict[str, Any]:
        """Where the sampler stands, as plain data: :meth:`load_state_dict` resumes it exactly.

        Keys: ``seed`` and the constructor options (checked on load), ``rng`` (the
        ``DRAW_STREAM`` generator), ``order`` (the uniform/epoch order's state), ``pool``
        (the active pool's entries and queue position), ``warmup_schedule`` and
        ``geometry`` (``[episodes, steps]`` of the storage last seen, checked on the next
        sample). Only ints, bools, strings, lists and dicts: JSON (:meth:`dumps`) and
        ``torch.load(weights_only=True)`` read it back.
        """
        return {
            "seed": self.seed,
            **{name: getattr(self, name) for name in _OPTIONS},
            "rng": self._np_rng.bit_generator.state,
            "order": self._order.state_dict(),
            "pool": self._active_pool.state_dict(),
            "warmup_schedule": self._schedule.state_dict(),
            "geometry": list(self._shard.signature) if self._shard is not None else None,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        state_dict = {"drop_last": False, **state_dict}  # saved before drop_last existed
        missing = [key for key in _STATE_KEYS if key not in state_dict]
        if missing:
            raise ValueError(
                f"KnonikWindowSampler.load_state_dict: the state lacks {missing}: it is not "
                "a state_dict() of this version of KnonikWindowSampler; resume from a "
                "checkpoint this version wrote, or start the sampler afresh."
            )
        warming = bool(state_dict["warmup_schedule"]["warming"])
        for name in _OPTIONS:
            if name.startswith("warmup") and not warming:
                continue  # the warm-up is over (or never was): its options no longer matter
            if state_dict[name] != getattr(self, name):
                raise ValueError(
                    f"KnonikWindowSampler.load_state_dict: the state was saved with "
                    f"{name}={state_dict[name]!r} but this sampler has "
                    f"{name}={getattr(self, name)!r}; build the sampler with the same "
                    "arguments before loading."
                )
        self.seed = int(state_dict["seed"])
        self._reset()
        self._np_rng.bit_generator.state = state_dict["rng"]
        self._order.load_state_dict(state_dict["order"])
        self._active_pool.load_state_dict(state_dict["pool"])
        self._schedule.load_state_dict(state_dict["warmup_schedule"])
        geometry = state_dict["geometry"]
        # The geometry is rebuilt from the storage on the next sample, and checked.
        self._expected_geometry = tuple(geometry) if geometry else None

    def dumps(self, path: str | os.PathLike) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / _STATE_FILE).write_text(json.dumps(self.state_dict()))

    def loads(self, path: str | os.PathLike) -> None:
        file = Path(path) / _STATE_FILE
        if not file.exists():
            raise FileNotFoundError(
                f"{file}: no sampler state here; pass the directory given to dumps()."
            )
        self.load_state_dict(json.loads(file.read_text()))

    def __repr__(self) -> str:
        pool = f", pool_size={self.pool_size}" if self.pool_size is not None else ""
        return (
            f"{type(self).__name__}(seq_len={self.seq_len}, seed={self.seed}, pad={self.pad}, "
            f"shuffle={self.shuffle}, without_replacement={self.without_replacement}, "
            f"drop_last={self.drop_last}{pool}, "
            f"warmup={self.warmup}, "
            f"rank={self.rank}/{self.world_size})"
        )
