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
      ``max_active_episodes=k`` (the pool then holds at most ``k - prefetch_depth``
      episodes and at most ``(k - prefetch_depth) * mean length`` steps, so the pool and
      the episodes decoded ahead fit in the storage's cache, which caps episodes and
      bytes; a long episode simply leaves fewer places): episodes enter in a seeded global
      permutation, windows are drawn from the pool in proportion to episode length and
      without replacement inside an episode, an episode retires once it has yielded all
      its windows (the first pool is staggered so retirements are spread out), and the
      next one, already decoded in the background, takes its place.

    Warm-up (``warmup=True``, the default): uniform sampling makes the very first batch
    touch most episodes (32 windows over 50 episodes touch ~24), and a cold cache must
    decode all of them before that batch exists. So the first batches of a fresh
    sampler draw only from a growing prefix of the seeded episode permutation: batch
    ``b`` draws from the first ``warmup_episodes * 2**b`` episodes (at least enough to
    hold ``batch_size`` windows), uniformly over their windows, and the storage is asked
    to ``prefetch`` the episodes in that same order, so the background decoders work
    ahead of the prefix (the first batch asks only for its own episodes, so no other
    decode competes with them). With an active pool the same schedule bounds how many
    pool episodes are live. The warm-up ends at the first batch whose prefix would cover
    every episode (the pool): about ``log2(episodes)`` batches. During it the batches
    are **not** uniform: windows of early episodes of the permutation are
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
        seed: seeds every random choice; ``None`` draws one (kept in ``state_dict``).
        pad: robomimic padding on both ends (``pad_seq_length`` and ``pad_frame_stack``).
        shuffle: False samples windows (and pool episodes) in order.
        frame_stack: robomimic's ``frame_stack``; the window starts ``frame_stack - 1``
            steps before its anchor.
        without_replacement: epoch-style order instead of sampling with replacement.
        pool_size: active-pool size; ``None`` derives it from
            ``storage.max_active_episodes`` (no pool when that is ``None`` too).
        prefetch_depth: episodes decoded ahead of the pool; ``None`` picks 1 or 2.
        warmup: draw the first batches from a growing prefix of the episode permutation
            (see above); False samples strictly uniformly (or from the full pool) from the
            first batch on.
        warmup_episodes: episodes the first batch draws from (it doubles every batch);
            pick how many episodes decode in about a second.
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
        warmup: bool = True,
        warmup_episodes: int = 1,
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
        self.pool_size = pool_size
        self.prefetch_depth = prefetch_depth
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.warmup = bool(warmup)
        self.warmup_episodes = int(warmup_episodes)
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
        self._warming = self.warmup
        self._batches = 0  # warm-up batches drawn
        self._taken: set[int] = set()  # epoch positions drawn ahead of the cursor (warm-up)
        self._ran_out = False
        self._geometry_sig: tuple[int, int] | None = None
        self._index: WindowIndex | None = None
        self._sub: WindowIndex | None = None
        self._episodes = np.zeros(0, dtype=np.int64)
        self._sub_lengths = np.zeros(0, dtype=np.int64)
        self._mean_length = 0.0  # over the storage's episodes (its byte cap's unit)
        self._orders: dict[tuple[int, int], np.ndarray] = {}
        self._queues: dict[int, np.ndarray] = {}
        self._perm: tuple[int, np.ndarray] | None = None
        self._warm_order: np.ndarray | None = None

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
        self._sub_lengths = lengths[self._episodes]
        self._mean_length = float(lengths.mean()) if lengths.size else 0.0
        self._sub = WindowIndex(
            self._sub_lengths, self.seq_len, frame_stack=self.frame_stack, pad=self.pad
        )
        self._orders.clear()
        self._queues.clear()
        self._perm = None
        self._warm_order = None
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

    def _pool_capacity(self, storage: Any) -> tuple[int | None, int, float | None]:
        """``(most episodes, prefetch depth, most steps)`` of the active pool."""
        depth = self.prefetch_depth
        if self.pool_size is not None:
            return self.pool_size, 2 if depth is None else depth, None
        k = getattr(storage, "max_active_episodes", None)
        if k is None:
            return None, 0, None
        if depth is None:
            depth = 0 if k == 1 else 1 if k <= 4 else 2
        size = max(1, int(k) - depth)
        # the storage caps bytes at k mean-sized episodes: the pool leaves room for depth
        return size, depth, size * self._mean_length

    # --------------------------------------------------------------- sampling
    def _draw(self, storage: Any, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """``(sub_episode, anchor)`` of ``batch_size`` windows, and hint prefetches."""
        self._ensure_geometry(storage)
        assert self._sub is not None
        pool, depth, steps = self._pool_capacity(storage)
        if pool is not None:
            return self._draw_pool(storage, batch_size, pool, depth, steps)
        n = len(self._sub)
        prefix = self._warmup_prefix(batch_size)
        if prefix is not None:
            self._hint(storage, prefix if self._batches == 0 else self._warmup_order())
            self._batches += 1
        if self.without_replacement or not self.shuffle:
            return self._sub.locate(self._draw_epoch(n, batch_size, prefix))
        if prefix is not None:
            return self._draw_prefix(prefix, batch_size)
        return self._sub.locate(self._np_rng.integers(0, n, batch_size))

    # ---------------------------------------------------------------- warm-up
    def _warmup_order(self) -> np.ndarray:
        """Sub-episodes with windows, in the seeded permutation the warm-up grows along."""
        if self._warm_order is None:
            assert self._sub is not None
            queue = self._episode_queue(0)
            self._warm_order = queue[self._sub.counts[queue] > 0]
        return self._warm_order

    def _warmup_prefix(self, batch_size: int) -> np.ndarray | None:
        """Sub-episodes this (uncapped) batch may draw from; None once the warm-up is over."""
        if not self._warming:
            return None
        if not self.shuffle:  # in order, windows already come one episode after another
            self._warming = False
            return None
        assert self._sub is not None
        order = self._warmup_order()
        size = self.warmup_episodes << min(self._batches, 62)
        if size < order.size:  # at least a batch of distinct windows
            held = np.cumsum(self._sub.counts[order])
            size = max(size, int(np.searchsorted(held, batch_size)) + 1)
        if size >= order.size:
            self._warming = False
            return None
        return order[:size]

    def _draw_prefix(self, prefix: np.ndarray, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Uniform over the windows of the ``prefix`` episodes (with replacement)."""
        assert self._sub is not None
        counts = self._sub.counts[prefix]
        held = np.cumsum(counts)
        flat = self._np_rng.integers(0, int(held[-1]), batch_size)
        k = np.searchsorted(held, flat, side="right")
        anchors = flat - (held[k] - counts[k]) + self._sub.anchor0
        return prefix[k].astype(np.int64), anchors.astype(np.int64)

    def _draw_epoch(self, n: int, batch_size: int, prefix: np.ndarray | None) -> np.ndarray:
        """Next ``batch_size`` window ids of the epoch order (warm-up: prefix ones first)."""
        assert self._sub is not None
        ids = np.empty(batch_size, dtype=np.int64)
        self._ran_out = False
        perm = self._epoch_perm(n)
        if prefix is not None and batch_size < n - self._cursor - len(self._taken):
            # Take the batch from the rest of this epoch, prefix episodes first, and mark
            # those positions so the cursor skips them later: each window still comes once.
            positions = np.arange(self._cursor, n)
            free = ~np.isin(positions, np.fromiter(self._taken, np.int64, len(self._taken)))
            inside = np.isin(self._sub.locate(perm[positions])[0], prefix)
            chosen = positions[free & inside][:batch_size]
            if chosen.size < batch_size:
                chosen = np.concatenate(
                    [chosen, positions[free & ~inside][: batch_size - chosen.size]]
                )
            ids[:] = perm[chosen]
            self._taken.update(int(p) for p in chosen)
            self._skip_taken()
            return ids
        for i in range(batch_size):
            perm = self._epoch_perm(n)
            ids[i] = perm[self._cursor]
            self._cursor += 1
            self._skip_taken()
            if self._cursor == n:
                self._epoch, self._cursor, self._ran_out = self._epoch + 1, 0, True
                self._taken.clear()
        return ids

    def _skip_taken(self) -> None:
        while self._cursor in self._taken:
            self._taken.discard(self._cursor)
            self._cursor += 1

    def _hint(self, storage: Any, sub_eps: Any) -> None:
        prefetch = getattr(storage, "prefetch", None)
        if prefetch is not None:
            prefetch([int(e) for e in dict.fromkeys(int(x) for x in self._episodes[sub_eps])])

    def _epoch_perm(self, n: int) -> np.ndarray:
        if self._perm is None or self._perm[0] != self._epoch:
            perm = (
                np.random.default_rng([self.seed, 3, self._epoch]).permutation(n)
                if self.shuffle
                else np.arange(n)
            )
            self._perm = (self._epoch, perm)
        return self._perm[1]

    def _seeded_order(
        self, memo: dict, key: Any, stream: tuple[int, ...], n: int, limit: int
    ) -> np.ndarray:
        """``arange(n)`` in the seeded order of ``stream`` (in order without shuffle), memoised."""
        order = memo.get(key)
        if order is None:
            order = (
                np.random.default_rng([self.seed, *stream]).permutation(n)
                if self.shuffle
                else np.arange(n)
            )
            if len(memo) > limit:
                memo.clear()
            memo[key] = order
        return order

    def _episode_queue(self, epoch: int) -> np.ndarray:
        # asked for several times a batch (the pool's next episodes): memoised
        return self._seeded_order(self._queues, epoch, (1, epoch), self._episodes.size, 4)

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
        assert self._sub is not None
        count = int(self._sub.counts[sub_ep])
        return self._seeded_order(self._orders, (sub_ep, epoch), (2, epoch, sub_ep), count, 4096)

    def _fill_pool(self, size: int, budget: float | None) -> None:
        """Top the pool up to ``size`` episodes within ``budget`` steps (one at least)."""
        assert self._sub is not None
        # the very first pool (nothing taken from the queue yet) is staggered; a pool
        # emptied later (one long episode at a time) refills with whole shares
        first = not self._pool and self._queue_epoch == 0 and self._queue_pos == 0
        held = sum(int(self._sub_lengths[entry[0]]) for entry in self._pool)
        while len(self._pool) < size:
            if budget is not None and self._pool:
                upcoming = self._peek_queue(1)
                if upcoming and held + int(self._sub_lengths[upcoming[0]]) > budget:
                    break  # wait for a retirement to make room
            epoch = self._queue_epoch
            sub_ep = self._next_queued()
            count = int(self._sub.counts[sub_ep])
            share = count
            if first:  # stagger the first pool so episodes retire one at a time
                # (with the warm-up, the first entries enter first, so they keep the most)
                rank = size - len(self._pool) if self._warming else len(self._pool) + 1
                share = max(1, math.ceil(count * rank / size))
            self._pool.append([sub_ep, epoch, share, 0])
            held += int(self._sub_lengths[sub_ep])

    def _draw_pool(
        self, storage: Any, batch_size: int, size: int, depth: int, steps: float | None
    ) -> tuple[np.ndarray, np.ndarray]:
        assert self._sub is not None
        self._fill_pool(size, steps)
        active = len(self._pool)
        if self._warming:  # batch b draws from the first warmup_episodes * 2**b entries
            active = min(active, self.warmup_episodes << min(self._batches, 62))
            self._warming = active < len(self._pool)
        # The first batch asks only for the episodes it draws from, so that no other
        # decode competes with theirs; later batches hint the pool and the next episodes.
        first = self._warming and self._batches == 0
        if first:
            self._hint(storage, [entry[0] for entry in self._pool[:active]])
        else:
            self._prefetch(storage, depth)
        if self._warming:
            self._batches += 1
        sub_eps = np.empty(batch_size, dtype=np.int64)
        windows = np.empty(batch_size, dtype=np.int64)
        # Episodes that retire during this batch are still read by this batch's
        # ``storage.get``: the hints below keep them first, so the cache does not evict
        # them for the next decode (and then decode them again, synchronously, in get).
        # Episodes joining the pool during a batch go live with the next batch (unless
        # every live one retired): a batch reads only the pool it started with, which
        # fits the storage's cache, while the newcomers decode in the background.
        # Between two retirements the live set, and so the categorical over it (weights:
        # episode lengths), is fixed: its draws are made in one vectorised call, and those
        # left after a retirement are drawn again over the new live set.
        retired: list[int] = []
        live = min(active, len(self._pool))
        i = 0
        while i < batch_size:
            if live == 0:
                live = min(active, len(self._pool))
            ids = [entry[0] for entry in self._pool[:live]]
            cum = np.cumsum(self._sub.counts[ids].astype(np.float64))
            picks = np.searchsorted(cum, self._np_rng.random(batch_size - i) * cum[-1], "right")
            for j in picks.tolist():
                entry = self._pool[j]
                sub_eps[i] = entry[0]
                windows[i] = self._order(entry[0], entry[1])[entry[3]]
                entry[3] += 1
                i += 1
                if entry[3] < entry[2]:
                    continue
                self._pool.pop(j)
                live -= 1  # the live entries lead the pool; newcomers join at its end
                retired.append(entry[0])
                self._fill_pool(size, steps)
                if not first:
                    self._prefetch(storage, depth, retired)
                else:  # the first batch draws from its successor now
                    ahead = retired[::-1] + [e[0] for e in self._pool[:active]]
                    self._hint(storage, list(dict.fromkeys(ahead))[: active + depth])
                break  # the live set changed
        anchors = windows + self._sub.anchor0
        return sub_eps, anchors

    def _prefetch(self, storage: Any, depth: int, retired: list[int] | None = None) -> None:
        """Hint ``retired`` (still read by the batch being drawn), the pool, the next ones."""
        prefetch = getattr(storage, "prefetch", None)
        if prefetch is None:
            return
        pool = [entry[0] for entry in self._pool]
        wanted = list(dict.fromkeys((retired or [])[::-1] + pool + self._peek_queue(depth)))
        # at most pool + depth episodes (what the cache holds): a retiree delays the
        # decode of the farthest next episode by a batch
        wanted = wanted[: len(pool) + depth]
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
            "warmup": self.warmup,
            "warmup_episodes": self.warmup_episodes,
            "warming": self._warming,
            "batches": self._batches,
            "taken": sorted(self._taken),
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
            "warmup",
            "warmup_episodes",
        ):
            if name.startswith("warmup") and not state_dict.get("warming"):
                continue  # the warm-up is over (or never was): its options no longer matter
            if name in state_dict and state_dict[name] != getattr(self, name):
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
        # States saved before the warm-up existed resume without one.
        self._warming = bool(state_dict.get("warming", False))
        self._batches = int(state_dict.get("batches", 0))
        self._taken = {int(p) for p in state_dict.get("taken", ())}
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
            f"warmup={self.warmup}, "
            f"rank={self.rank}/{self.world_size})"
        )
