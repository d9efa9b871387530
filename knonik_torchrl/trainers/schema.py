"""What a training source holds, and the policy config checked (and completed) against it.

:func:`source_schema` reads the per-step shapes of a training source's keys without
building a loader (a Knonik dataset's manifest schema, or the first demo of the task's
LIBERO HDF5 file); :func:`fit_policy_config` checks a
:class:`~knonik_torchrl.policies.PolicyConfig` against it before the policy is built:
every camera and proprio key present, proprio dims and ``action_dim`` equal to the
data's. Proprio keys given without a dim, and ``action_dim`` when the run does not set
it, are taken from the data.
"""

from __future__ import annotations

import math
import os
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from knonik_torchrl.errors import SchemaMismatchError
from knonik_torchrl.policies import PolicyConfig

__all__ = ["SourceSchema", "source_schema", "fit_policy_config", "obs_name"]


@dataclass(frozen=True)
class SourceSchema:
    """The stored keys of a training source and their per-step shapes."""

    source: str
    shapes: Mapping[str, tuple[int, ...]]

    def obs_keys(self) -> list[str]:
        """The stored ``obs/...`` keys, sorted."""
        return sorted(k for k in self.shapes if k.startswith("obs/"))


def obs_name(key: str) -> str:
    """A policy's name for an observation key: the stored path without its ``obs/``.

    Examples:
        >>> obs_name("obs/front_rgb"), obs_name("front_rgb")
        ('front_rgb', 'front_rgb')
    """
    return key.removeprefix("obs/")


def source_schema(
    kind: str,
    path: str | os.PathLike[str],
    *,
    task: int | None,
    suite: str = "libero_object",
    storage_options: Any = None,
) -> SourceSchema | None:
    """The keys ``open_training_data(kind, path, task=task)`` would read, with their shapes.

    Returns:
        ``None`` when ``path`` does not exist or holds no HDF5 file (opening the data
        then names the problem).
    """
    import h5py

    from knonik_torchrl.format import Dataset, is_dataset
    from knonik_torchrl.format.io import is_url
    from knonik_torchrl.trainers.data import _hdf5_files, _hdf5_task_file

    if is_dataset(path, storage_options=storage_options):
        ds = Dataset(path, storage_options=storage_options)
        return SourceSchema(str(path), {k: tuple(s.shape) for k, s in ds.schema.items()})
    p = Path(path)
    if is_url(path) or kind == "knonik" or not p.exists() or not _hdf5_files(p):
        return None
    file = _hdf5_task_file(p, task, suite)
    shapes: dict[str, tuple[int, ...]] = {}
    with h5py.File(file, "r") as f:
        demos = sorted(f["data"].keys()) if "data" in f else []
        if not demos:
            return None

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset) and obj.ndim >= 1:
                shapes[name] = tuple(int(d) for d in obj.shape[1:])

        f[f"data/{demos[0]}"].visititems(visit)
    return SourceSchema(f"{file} ({demos[0]})", shapes)


def _missing(schema: SourceSchema, key: str, field: str, option: str) -> SchemaMismatchError:
    held = schema.obs_keys()
    # keys stored elsewhere (a LeRobot import keeps observation/..., action): say how to
    # store them where the loaders read
    elsewhere = "" if held else (
        f" (it holds {sorted(schema.shapes)[:8]}: the loaders read observations under obs/ "
        "and the actions as 'actions'; a LeRobot import stores them so with knonik convert "
        "--rename 'action=actions,observation.images.NAME=obs/NAME,...')"
    )
    return SchemaMismatchError(
        f"{schema.source}: the policy's {field} names 'obs/{key}', which the data does "
        f"not hold; its observation keys are {held}{elsewhere}; name the keys to read "
        f"with {option} (policy_overrides={{{field!r}: ...}})"
    )


def _proprio(pcfg: PolicyConfig, schema: SourceSchema) -> tuple[tuple[str, int], ...]:
    out = []
    for entry in pcfg.proprio_keys:
        key, dim = (entry, None) if isinstance(entry, str) else (entry[0], entry[1])
        key = obs_name(str(key))
        shape = schema.shapes.get(f"obs/{key}")
        if shape is None:
            raise _missing(schema, key, "proprio_keys", "--proprio-keys K1,K2")
        width = math.prod(shape)
        if len(shape) != 1:
            raise SchemaMismatchError(
                f"{schema.source}: proprio key 'obs/{key}' has per-step shape {shape}; a "
                "proprio key must be a vector (shape (dim,)): name only vector keys with "
                "--proprio-keys"
            )
        if dim is not None and int(dim) != width:
            raise SchemaMismatchError(
                f"{schema.source}: proprio key 'obs/{key}' has dim {width}, the policy "
                f"config says {int(dim)}; give the key without a dim to take the data's "
                f"(--proprio-keys {key}), or {key}:{width}"
            )
        out.append((key, width))
    return tuple(out)


def fit_policy_config(
    pcfg: PolicyConfig, schema: SourceSchema | None, *, given: Collection[str] = ()
) -> PolicyConfig:
    """``pcfg`` checked against ``schema``, with the dims the data decides filled in.

    Args:
        pcfg: the policy config; a proprio entry may be a bare key (or ``(key, None)``):
            its dim is the data's.
        schema: what the data holds (``None``: a custom loader; only bare proprio keys
            are refused then).

    Keyword Args:
        given: fields the run sets explicitly; ``action_dim`` outside it is the data's.

    Raises:
        SchemaMismatchError: no camera, a key the data lacks (naming the source, the key,
            the keys it holds and the option that fixes it), or a dim that differs.

    Examples:
        >>> schema = SourceSchema("ds", {"obs/cam": (8, 8, 3), "obs/pos": (3,),
        ...                              "actions": (4,)})
        >>> cfg = fit_policy_config(
        ...     PolicyConfig(image_keys=("obs/cam",), proprio_keys=("pos",)), schema)
        >>> cfg.image_keys, cfg.proprio_keys, cfg.action_dim
        (('cam',), (('pos', 3),), 4)
    """
    images = tuple(obs_name(str(k)) for k in pcfg.image_keys)
    if not images:
        held = [] if schema is None else [
            k for k in schema.obs_keys() if len(schema.shapes[k]) == 3
        ]
        raise SchemaMismatchError(
            f"{'the data' if schema is None else schema.source}: the BC-Transformer needs "
            f"at least one camera, and image_keys is empty; name the cameras with "
            f"--image-keys K1,K2 (camera-like keys here: {held})"
        )
    if schema is None:
        bare = [e for e in pcfg.proprio_keys if isinstance(e, str) or e[1] is None]
        if bare:
            raise SchemaMismatchError(
                f"proprio keys {bare} have no dim and a custom loader has no schema to "
                "take it from; give (key, dim) pairs"
            )
        return pcfg.replace(image_keys=images)
    for key in images:
        shape = schema.shapes.get(f"obs/{key}")
        if shape is None:
            raise _missing(schema, key, "image_keys", "--image-keys K1,K2")
        if len(shape) != 3 or shape[-1] != 3:
            raise SchemaMismatchError(
                f"{schema.source}: image key 'obs/{key}' has per-step shape {shape}, not a "
                "camera (H, W, 3); name only cameras with --image-keys"
            )
    actions = schema.shapes.get("actions")
    if actions is None or len(actions) != 1:
        raise SchemaMismatchError(
            f"{schema.source}: the data has no 'actions' vector (shape {actions}); a BC "
            "policy learns from an 'actions' key of per-step shape (dim,)"
        )
    action_dim = pcfg.action_dim
    if "action_dim" not in given:
        action_dim = int(actions[0])
    elif int(actions[0]) != pcfg.action_dim:
        raise SchemaMismatchError(
            f"{schema.source}: 'actions' has dim {actions[0]}, the policy config says "
            f"action_dim={pcfg.action_dim}; drop the override to take the data's, or pass "
            f"--policy-set action_dim={actions[0]}"
        )
    return pcfg.replace(
        image_keys=images, proprio_keys=_proprio(pcfg, schema), action_dim=action_dim
    )
