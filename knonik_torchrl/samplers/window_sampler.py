"""KnonikWindowSampler: ``[B, T]`` windows that never cross an episode boundary.

The sampler sees only ``len(storage)``, ``storage.episode_lengths`` and
``storage.prefetch(episode_ids)`` (plus, optionally, ``storage.max_active_episodes`` to
size its active pool). It never reads stored data to find episode boundaries.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.data.replay_buffers.samplers import Sampler

from knonik_torchrl.samplers.windows import WindowIndex

__all__ = ["KnonikWindowSampler"]

_STATE_FILE = "sampler_state.json"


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
      epoch (``shuffle=False``: in order); ``ran_out`` turns True when an epoch ends;
    * an active pool, when ``pool_size`` is given or the storage has
      ``max_active_episodes=k`` (the pool then holds ``k - prefetch_depth`` episodes, so
      the episodes decoded ahead fit in the cache too): episodes enter in a seeded global
      permutation, windows are drawn from the pool in proportion to episode length and
      without replacement inside an episode, an episode retires once it has yielded all
      its windows (the first pool is staggered so retirements are spread out), and the
      next one, already decoded in the background, takes its place. The first batches
      ramp up (batch ``i`` draws from the first ``i + 1`` pool episodes) so the first
      batch waits for one decode, not a whole pool.

    Args:
        seq_len: steps from the anchor on (robomimic's ``seq_length``).

    Keyword Args:
        seed: seeds every random choice; ``None`` draws one (kept in ``state_dict``).
        pad: robomimic padding on both ends (``pad_seq_length`` and ``pad_frame_stack``).
        shuffle: False samples windows (and pool episodes) in order.
        frame_stack: robomimic's ``frame_stack``; the window starts ``frame_stack - 1``
            steps before its anchor.
        without_replacement: epoch-style order instead of sampling with replacement.
        pool_size: active-pool size; ``None`` derives it from
            ``storage.max_active_episodes`` (no pool when that is ``None`` too).
        prefetch_depth: episodes decoded ahead of the pool; ``None`` picks 1 or 2.
        rank, world_size: this process's share of the episodes (a seeded split, the same
            on every rank): ranks never see each other's episodes.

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
        pool_size: int | None = None,
        prefetch_depth: int | None = None,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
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
        self.seq_len = int(seq_len)
        self.frame_stack = int(frame_stack)
        self.pad = bool(pad)
        self.shuffle = bool(shuffle)
        self.without_replacement = bool(without_replacement)
        self.pool_size = pool_size
        self.prefetch_depth = prefetch_depth
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.seed = int(seed) if seed is not None else int(np.random.default_rng().integers(2**63))
        self._reset()

    # ------------------------------------------------------------------ state
    def _reset(self) -> None:
        self._np_rng = np.random.Generator(np.random.PCG64([self.seed, 0]))
        self._epoch = 0
        self._cursor = 0
        self._pool: list[list[int]] = []  # [sub_episode, entry_epoch, share, position]
        self._queue_epoch = 0
        self._queue_pos = 0
        self._pool_batches = 0
        self._ran_out = False
        self._geometry_sig: tuple[int, int] | None = None
        self._index: WindowIndex | None = None
        self._sub: WindowIndex | None = None
        self._episodes = np.zeros(0, dtype=np.int64)
        self._orders: dict[tuple[int, int], np.ndarray] = {}
        self._perm: tuple[int, np.ndarray] | None = None

    def _ensure_geometry(self, storage: Any) -> None:
        lengths = np.asarray(storage.episode_lengths, dtype=np.int64)
        sig = (int(lengths.size), int(lengths.sum()))
        if sig == self._geometry_sig:
            return
        expected = self.__dict__.pop("_expected_geometry", None)
        if expected is not None and expected != sig:
            raise ValueError(
                f"KnonikWindowSampler: the loaded state was saved for a storage of "
                f"{expected[0]} episodes / {expected[1]} steps, but this storage has "
                f"{sig[0]} episodes / {sig[1]} steps; load it with the same storage."
            )
        self._index = WindowIndex(lengths, self.seq_len, frame_stack=self.frame_stack, pad=self.pad)
        order = np.random.default_rng([self.seed, 9]).permutation(lengths.size)
        if not self.shuffle:
            order = np.arange(lengths.size)
        self._episodes = np.sort(order[self.rank :: self.world_size]).astype(np.int64)
        self._sub = WindowIndex(
            lengths[self._episodes], self.seq_len, frame_stack=self.frame_stack, pad=self.pad
        )
        self._orders.clear()
        self._perm = None
        if self._geometry_sig is not None:  # the storage grew: start the pool over
            self._pool = []
        self._geometry_sig = sig
        if len(self._sub) == 0:
            raise ValueError(
                f"KnonikWindowSampler: no window of seq_len={self.seq_len}, "
                f"frame_stack={self.frame_stack}, pad={self.pad} fits in the "
                f"{self._episodes.size} episode(s) of rank {self.rank}/{self.world_size} "
                f"(lengths {lengths[self._episodes][:8].tolist()}...): use pad=True or a "
                "shorter seq_len."
            )

    def _pool_capacity(self, storage: Any) -> tuple[int | None, int]:
        depth = self.prefetch_depth
        if self.pool_size is not None:
            return self.pool_size, 2 if depth is None else depth
        k = getattr(storage, "max_active_episodes", None)
        if k is None:
            return None, 0
        if depth is None:
            depth = 0 if k == 1 else 1 if k <= 4 else 2
        return max(1, int(k) - depth), depth

    # --------------------------------------------------------------- sampling
    def _draw(self, storage: Any, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """``(sub_episode, anchor)`` of ``batch_size`` windows, and hint prefetches."""
        self._ensure_geometry(storage)
        assert self._sub is not None
        pool, depth = self._pool_capacity(storage)
        if pool is not None:
            return self._draw_pool(storage, batch_size, pool, depth)
        n = len(self._sub)
        if self.without_replacement or not self.shuffle:
            ids = np.empty(batch_size, dtype=np.int64)
            self._ran_out = False
            for i in range(batch_size):
                ids[i] = self._epoch_perm(n)[self._cursor]
                self._cursor += 1
                if self._cursor == n:
                    self._epoch, self._cursor, self._ran_out = self._epoch + 1, 0, True
        else:
            ids = self._np_rng.integers(0, n, batch_size)
        return self._sub.locate(ids)

    def _epoch_perm(self, n: int) -> np.ndarray:
        if self._perm is None or self._perm[0] != self._epoch:
            perm = (
                np.random.default_rng([self.seed, 3, self._epoch]).permutation(n)
                if self.shuffle
                else np.arange(n)
            )
            self._perm = (self._epoch, perm)
        return self._perm[1]

    def _episode_queue(self, epoch: int) -> np.ndarray:
        n = self._episodes.size
        if not self.shuffle:
            return np.arange(n)
        return np.random.default_rng([self.seed, 1, epoch]).permutation(n)

    def _next_queued(self) -> int:
        assert self._sub is not None
        while True:
            queue = self._episode_queue(self._queue_epoch)
            if self._queue_pos >= queue.size:
                self._queue_epoch, self._queue_pos = self._queue_epoch + 1, 0
                continue
            sub_ep = int(queue[self._queue_pos])
            self._queue_pos += 1
            if self._sub.counts[sub_ep] > 0:
                return sub_ep

    def _peek_queue(self, count: int) -> list[int]:
        assert self._sub is not None
        out: list[int] = []
        epoch, pos = self._queue_epoch, self._queue_pos
        for _ in range(4 * count + 4):
            if len(out) >= count:
                break
            queue = self._episode_queue(epoch)
            if pos >= queue.size:
                epoch, pos = epoch + 1, 0
                continue
            if self._sub.counts[queue[pos]] > 0:
                out.append(int(queue[pos]))
            pos += 1
        return out

    def _order(self, sub_ep: int, epoch: int) -> np.ndarray:
        key = (sub_ep, epoch)
        order = self._orders.get(key)
        if order is None:
            assert self._sub is not None
            count = int(self._sub.counts[sub_ep])
            order = (
                np.random.default_rng([self.seed, 2, epoch, sub_ep]).permutation(count)
                if self.shuffle
                else np.arange(count)
            )
            if len(self._orders) > 4096:
                self._orders.clear()
            self._orders[key] = order
        return order

    def _fill_pool(self, size: int) -> None:
        assert self._sub is not None
        first = not self._pool
        while len(self._pool) < size:
            epoch = self._queue_epoch
            sub_ep = self._next_queued()
            count = int(self._sub.counts[sub_ep])
            share = count
            if first:  # stagger the first pool so episodes retire one at a time
                share = max(1, math.ceil(count * (len(self._pool) + 1) / size))
            self._pool.append([sub_ep, epoch, share, 0])

    def _draw_pool(
        self, storage: Any, batch_size: int, size: int, depth: int
    ) -> tuple[np.ndarray, np.ndarray]:
        assert self._sub is not None
        self._fill_pool(size)
        self._prefetch(storage, depth)
        sub_eps = np.empty(batch_size, dtype=np.int64)
        windows = np.empty(batch_size, dtype=np.int64)
        # Ramp up: batch i draws from the first i + 1 pool episodes only, so the first batch
        # waits for one decode while the rest of the pool decodes in the background.
        active = min(len(self._pool), 1 + self._pool_batches)
        self._pool_batches += 1
        for i in range(batch_size):
            live = min(active, len(self._pool))
            weights = self._sub.counts[[entry[0] for entry in self._pool[:live]]].astype(np.float64)
            j = int(self._np_rng.choice(live, p=weights / weights.sum()))
            entry = self._pool[j]
            sub_eps[i] = entry[0]
            windows[i] = self._order(entry[0], entry[1])[entry[3]]
            entry[3] += 1
            if entry[3] >= entry[2]:
                self._pool.pop(j)
                self._fill_pool(size)
                self._prefetch(storage, depth)
        anchors = windows + self._sub.anchor0
        return sub_eps, anchors

    def _prefetch(self, storage: Any, depth: int) -> None:
        prefetch = getattr(storage, "prefetch", None)
        if prefetch is None:
            return
        wanted = [entry[0] for entry in self._pool] + self._peek_queue(depth)
        prefetch([int(e) for e in dict.fromkeys(int(x) for x in self._episodes[wanted])])

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        sub_eps, anchors = self._draw(storage, batch_size)
        assert self._index is not None
        index, mask = self._index.steps(self._episodes[sub_eps], anchors)
        return torch.from_numpy(index), {"mask": torch.from_numpy(mask)}

    def sample_windows(self, storage: Any, batch_size: int) -> np.ndarray:
        """Flat window ids (over all visible episodes) of the next ``batch_size`` windows."""
        sub_eps, anchors = self._draw(storage, batch_size)
        assert self._index is not None
        return self._index.window_id(self._episodes[sub_eps], anchors)

    def _sampleable_count(self, storage: Any, batch_size: int) -> int:
        if len(storage) == 0:
            return 0
        self._ensure_geometry(storage)
        assert self._sub is not None
        return len(self._sub)

    @property
    def ran_out(self) -> bool:
        return self._ran_out

    # ------------------------------------------------------------ persistence
    def _empty(self) -> None:
        self._reset()

    def state_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "seq_len": self.seq_len,
            "frame_stack": self.frame_stack,
            "pad": self.pad,
            "shuffle": self.shuffle,
            "without_replacement": self.without_replacement,
            "rank": self.rank,
            "world_size": self.world_size,
            "rng": self._np_rng.bit_generator.state,
            "epoch": self._epoch,
            "cursor": self._cursor,
            "pool": [list(map(int, entry)) for entry in self._pool],
            "queue_epoch": self._queue_epoch,
            "queue_pos": self._queue_pos,
            "pool_batches": self._pool_batches,
            "ran_out": self._ran_out,
            "geometry": list(self._geometry_sig) if self._geometry_sig else None,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        for name in (
            "seq_len",
            "frame_stack",
            "pad",
            "shuffle",
            "without_replacement",
            "rank",
            "world_size",
        ):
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
        self._epoch = int(state_dict["epoch"])
        self._cursor = int(state_dict["cursor"])
        self._pool = [list(entry) for entry in state_dict["pool"]]
        self._queue_epoch = int(state_dict["queue_epoch"])
        self._queue_pos = int(state_dict["queue_pos"])
        self._pool_batches = int(state_dict.get("pool_batches", 0))
        self._ran_out = bool(state_dict["ran_out"])
        geometry = state_dict.get("geometry")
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
            f"shuffle={self.shuffle}, without_replacement={self.without_replacement}{pool}, "
            f"rank={self.rank}/{self.world_size})"
        )
