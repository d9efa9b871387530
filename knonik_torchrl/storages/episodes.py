"""Between TensorDicts and the format layer: keys, episode splits, episode selection."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from knonik_torchrl.format.encode import RESERVED_KEYS

__all__ = [
    "BOOKKEEPING_KEYS",
    "path_of",
    "nested_of",
    "select_keys",
    "split_episodes",
    "trajectory_chunks",
    "episodes_where",
]

# Keys a storage adds to (or a replay buffer writes into) sampled data: never stored
# (the format layer refuses them at write time).
BOOKKEEPING_KEYS = RESERVED_KEYS
_DONE_KEYS = (("next", "done"), ("done",), ("dones",), ("next", "terminated"), ("terminated",))
# What ends a trajectory in collector output: the ``next`` flags of a step (TorchRL's
# root ``done`` is the flag of the step's own state); root flags only without them.
_NEXT_FLAGS = (("next", "done"), ("next", "terminated"), ("next", "truncated"))
_ROOT_FLAGS = (("done",), ("dones",), ("terminated",), ("truncated",))
#: Subtrees of collector output that describe the collection, not the data: not stored.
COLLECTOR_KEYS = ("collector",)


def path_of(key: str | tuple[str, ...]) -> str:
    """``("obs", "agentview_rgb")`` -> ``"obs/agentview_rgb"`` (strings pass through)."""
    return "/".join(key) if isinstance(key, tuple) else key


def nested_of(path: str) -> tuple[str, ...]:
    """``"obs/agentview_rgb"`` -> ``("obs", "agentview_rgb")``."""
    return tuple(path.split("/"))


def select_keys(
    available: Iterable[str], keys: Sequence[str | tuple[str, ...]] | None, *, where: str
) -> list[str]:
    """Stored paths selected by ``keys`` (each a path, nested tuple, or path prefix)."""
    available = list(available)
    if keys is None:
        return available
    selected: list[str] = []
    for key in keys:
        path = path_of(key)
        match = [k for k in available if k == path or k.startswith(path + "/")]
        if not match:
            raise KeyError(
                f"{where}: key {path!r} is not in the dataset; it holds {sorted(available)}."
            )
        selected.extend(k for k in match if k not in selected)
    return selected


def split_episodes(data: TensorDictBase, *, where: str) -> list[dict[str, np.ndarray]]:
    """Whole episodes of ``data`` ([N] steps) as ``{path: array}`` dicts.

    An ``"episode"`` entry groups steps (consecutive runs of one id form an episode);
    otherwise done flags (``("next", "done")``, ``"done"``, ``"dones"``, ...) end them.

    Raises:
        ValueError: the data is not 1-D, or its last steps do not end an episode.
    """
    if data.ndim != 1:
        raise ValueError(
            f"{where}: extend() takes a TensorDict of steps with batch_size [N], got "
            f"batch_size {list(data.batch_size)}; flatten whole episodes first."
        )
    n = data.shape[0]
    if "episode" in data.keys():
        ids = data.get("episode").reshape(n, -1)[:, 0].cpu().numpy()
        ends = np.flatnonzero(np.r_[ids[1:] != ids[:-1], True]) + 1
    else:
        flags = None
        for key in _DONE_KEYS:
            if key in data.keys(include_nested=True):
                flags = data.get(key).reshape(n, -1)[:, 0].cpu().numpy().astype(bool)
                break
        if flags is None:
            raise ValueError(
                f"{where}: extend() needs whole episodes: give the steps an 'episode' id "
                "or done flags (('next', 'done'), 'done' or 'dones')."
            )
        ends = np.flatnonzero(flags) + 1
        if ends.size == 0 or ends[-1] != n:
            tail = n - (int(ends[-1]) if ends.size else 0)
            raise ValueError(
                f"{where}: extend() got {tail} step(s) after the last done flag; the storage "
                "stores whole episodes only, so pass each episode with its final done step."
            )
    arrays = {
        path_of(key): _numpy(value)
        for key, value in data.items(include_nested=True, leaves_only=True)
        if path_of(key).split("/")[0] not in BOOKKEEPING_KEYS
    }
    out = []
    start = 0
    for end in ends:
        out.append({key: value[start:end] for key, value in arrays.items()})
        start = int(end)
    return out


def _numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def episodes_where(
    dataset: Any,
    predicate: Callable[[dict[str, Any]], bool] | None = None,
    **criteria: Any,
) -> list[int]:
    """Indices of the episodes whose metadata match.

    Args:
        dataset: a :class:`~knonik_torchrl.format.Dataset` or a dataset path.
        predicate: ``predicate(metadata) -> bool``, optional.
        **criteria: ``key=value`` equalities on episode metadata; a list, tuple or set
            value matches any of its items (``task_id=[0, 1]``).
    """
    if isinstance(dataset, (str, bytes)) or hasattr(dataset, "__fspath__"):
        from knonik_torchrl.format import Dataset

        dataset = Dataset(dataset)
    out = []
    for i in range(len(dataset)):
        meta = dataset.episode(i).metadata
        ok = True
        for key, want in criteria.items():
            have = meta.get(key)
            if isinstance(want, (list, tuple, set, frozenset)):
                ok = have in want
            else:
                ok = have == want
            if not ok:
                break
        if ok and (predicate is None or predicate(meta)):
            out.append(i)
    return out


def _flags(data: TensorDictBase, keys: Sequence[tuple[str, ...]], shape: tuple[int, ...]) -> Any:
    present = data.keys(include_nested=True)
    found = [k for k in keys if k in present]
    if not found:
        return None
    out = np.zeros(shape, dtype=bool)
    for key in found:
        out |= data.get(key).reshape(*shape, -1).cpu().numpy().astype(bool).any(-1)
    return out


def trajectory_chunks(
    data: TensorDictBase, *, where: str
) -> list[tuple[Any, dict[str, np.ndarray], bool]]:
    """Collector output as per-trajectory chunks ``(trajectory key, arrays, ends it)``.

    ``data`` is ``[T]`` (one stream of steps) or ``[N, T]`` (``N`` envs side by side, as
    batched envs and collectors give them). A trajectory is identified by
    ``("collector", "traj_ids")`` when present (key ``("traj", id)``), else by its row
    (``("stream", row)``, so the next batch's row continues it), and ends at a step
    whose ``("next", "done")``, ``("next", "terminated")`` or ``("next", "truncated")``
    is set (root ``done``/``dones``/``terminated``/``truncated`` without ``next``
    flags). Steps with an ``"episode"`` id (and no ``traj_ids``) are whole episodes:
    each run of one id is one, whatever the flags say. Chunks come in the order their
    last step was collected (time, then row), so episodes are committed in that order.
    Steps whose ``("collector", "mask")`` is False (the padding of ``split_trajs=True``
    output) are left out. Stored keys are every leaf but :data:`BOOKKEEPING_KEYS` and the
    ``collector`` subtree, named by their ``/`` paths (``("next", "observation")`` ->
    ``"next/observation"``).

    Raises:
        ValueError: ``data`` is not 1-D or 2-D, or has neither done flags nor ids.
    """
    if data.ndim in (1, 2) and 0 in tuple(data.batch_size):
        return []  # an empty batch stores nothing (TensorDict.numel() of [0] is 1)
    if data.ndim not in (1, 2):
        raise ValueError(
            f"{where}: extend() takes a TensorDict of steps with batch_size [T] or "
            f"[N, T] (N envs), got batch_size {list(data.batch_size)}."
        )
    shape = (1, data.shape[0]) if data.ndim == 1 else tuple(data.shape)
    ends = _flags(data, _NEXT_FLAGS, shape)
    if ends is None:
        ends = _flags(data, _ROOT_FLAGS, shape)
    present = data.keys(include_nested=True)
    if ("collector", "traj_ids") in present:
        kind, ids = "traj", data.get(("collector", "traj_ids")).reshape(shape).cpu().numpy()
    elif "episode" in present:
        kind, ids = "episode", data.get("episode").reshape(*shape, -1)[..., 0].cpu().numpy()
    else:
        kind, ids = "stream", np.broadcast_to(np.arange(shape[0])[:, None], shape)
    if kind == "episode":  # ids of whole episodes: each run is one (flags aside)
        ends = None
    if ends is None:
        if kind != "episode":
            raise ValueError(
                f"{where}: extend() cannot tell where trajectories end: give the steps done "
                "flags (('next', 'done'), ('next', 'truncated'), 'done', ...) or an "
                "'episode' id per step (then each run of one id is a whole episode)."
            )
        ends = np.zeros(shape, dtype=bool)
        ends[:, -1] = True
        ends[:, :-1] |= ids[:, 1:] != ids[:, :-1]
    arrays = {
        path_of(key): _numpy(value).reshape(*shape, *value.shape[data.ndim :])
        for key, value in data.items(include_nested=True, leaves_only=True)
        if path_of(key).split("/")[0] not in BOOKKEEPING_KEYS
        and path_of(key).split("/")[0] not in COLLECTOR_KEYS
    }
    valid = None  # split_trajs=True output pads trajectories: ("collector", "mask") False
    if ("collector", "mask") in present:
        valid = data.get(("collector", "mask")).reshape(shape).cpu().numpy().astype(bool)
    runs = []
    for row in range(shape[0]):
        steps = np.arange(shape[1]) if valid is None else np.flatnonzero(valid[row])
        if steps.size == 0:
            continue
        cut = ends[row, steps].copy()
        cut[:-1] |= ids[row, steps[1:]] != ids[row, steps[:-1]]
        start = 0
        for stop in (np.flatnonzero(cut) + 1).tolist() + [steps.size]:
            if stop > start:
                runs.append((int(steps[stop - 1]), row, steps[start:stop]))
                start = stop
    out = []
    for last, row, where_ in sorted(runs, key=lambda r: (r[0], r[1])):
        first = int(where_[0])
        key = (kind, row) if kind == "stream" else (kind, int(ids[row, first]))
        if where_.size == last - first + 1:  # contiguous: views, no copy
            chunk = {k: v[row, first : last + 1] for k, v in arrays.items()}
        else:
            chunk = {k: v[row, where_] for k, v in arrays.items()}
        out.append((key, chunk, bool(ends[row, last])))
    return out
