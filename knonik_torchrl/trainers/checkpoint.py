"""Checkpoints: the policy config and weights, plus everything a resumed run needs.

A checkpoint holds tensors and plain data only (dicts, lists, tuples, strings, numbers,
booleans, ``None``), so it is read with ``torch.load(..., weights_only=True)``: loading
one never runs code, whatever its pickle holds. numpy arrays and scalars are stored as
tensors and Python numbers (:func:`to_plain`).
"""

from __future__ import annotations

import os
import pickle
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from knonik_torchrl.errors import EpisodeNotFoundError, KnonikError
from knonik_torchrl.format.io import open_atomic
from knonik_torchrl.policies import BCTransformerPolicy, PolicyConfig

__all__ = ["save_checkpoint", "load_checkpoint", "load_policy", "rng_state", "set_rng_state",
           "to_plain"]

FORMAT = "knonik-bc-checkpoint/2"
_PLAIN = (str, int, float, bool, type(None))


def to_plain(obj: Any, where: str = "checkpoint") -> Any:
    """``obj`` with numpy arrays as tensors and numpy scalars as Python numbers.

    Raises:
        TypeError: ``obj`` holds something ``torch.load(weights_only=True)`` refuses
            (a class instance, a function, ...), named by its path in ``obj``.

    Examples:
        >>> to_plain({"a": (np.int64(3), [np.float32(0.5)])})
        {'a': (3, [0.5])}
        >>> to_plain({"x": np.arange(3)})["x"]
        tensor([0, 1, 2])
    """
    if isinstance(obj, (torch.Tensor, *_PLAIN)):
        return obj
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.array(obj, copy=True))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: to_plain(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        items = [to_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return items if isinstance(obj, list) else tuple(items)
    raise TypeError(
        f"{where} is a {type(obj).__module__}.{type(obj).__qualname__}: a checkpoint holds "
        "only tensors, numpy arrays and plain data (dict, list, tuple, str, int, float, "
        "bool, None); convert it (e.g. to_dict()) before saving"
    )


def rng_state() -> dict[str, Any]:
    """Python, numpy and torch RNG states (CUDA too when present)."""
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    if isinstance(np_state, (tuple, list)) and isinstance(np_state[1], torch.Tensor):
        np_state = (np_state[0], np_state[1].numpy(), *np_state[2:])
    np.random.set_state(np_state)
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(
    path: str | os.PathLike[str], policy: BCTransformerPolicy, **extra: Any
) -> Path:
    """Write ``policy`` (config + weights) and ``extra`` entries atomically to ``path``.

    ``extra`` values may hold tensors, numpy arrays and plain data (:func:`to_plain`).
    """
    path = Path(path)
    payload = {
        "format": FORMAT,
        "policy_config": policy.config.to_dict(),
        "instructions": list(policy.instructions),
        "policy": policy.state_dict(),
        **to_plain(extra, "checkpoint"),
    }
    with open_atomic(path) as f:  # temporary file, fsync, rename: never half-written
        torch.save(payload, f)
    return path


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    The file is read with ``weights_only=True``: a pickle that would build any object
    other than tensors and plain data is refused, never executed.

    Raises:
        EpisodeNotFoundError: the file does not exist.
        KnonikError: the file is not a knonik BC checkpoint, is corrupt or not a checkpoint
            at all (any file torch cannot decode: text, random bytes, an empty or truncated
            file), or holds objects other than tensors and plain data. ``MemoryError`` and
            ``KeyboardInterrupt`` pass through unchanged.
    """
    path = Path(path)
    if not path.is_file():
        raise EpisodeNotFoundError(
            f"checkpoint {str(path)!r} does not exist; pass RUN_DIR/best.pt or RUN_DIR/latest.pt "
            "written by `knonik train`"
        )
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch wraps the refusal: the text after "WeightsUnpickler error:" says what it was.
        text = str(exc)
        detail = text.split("WeightsUnpickler error:", 1)[-1].split("Check the documentation")[0]
        reason = " ".join(detail.split()) or type(exc).__name__
        if "global" not in reason.lower():
            raise KnonikError(
                f"{str(path)!r} is not a readable checkpoint ({reason}); pass "
                "RUN_DIR/best.pt or RUN_DIR/latest.pt written by `knonik train`"
            ) from None
        raise KnonikError(
            f"{str(path)!r} was not loaded: it holds Python objects other than tensors and "
            f"plain data ({reason}), and unpickling them could run code. knonik checkpoints "
            f"({FORMAT}) hold only tensors and plain data; re-create this one with `knonik "
            "train` if it came from an older knonik-torchrl"
        ) from None
    except MemoryError:
        raise
    except Exception as exc:  # any decoding failure: not a checkpoint
        # A file that is not a torch zip archive reaches the legacy pickle reader, which
        # fails with whatever its garbage decodes to (KeyError, IndexError, TypeError,
        # AttributeError, UnicodeDecodeError, RuntimeError, EOFError, OSError, ...).
        raise KnonikError(
            f"{str(path)!r} is not a readable checkpoint ({type(exc).__name__}: {exc}); "
            "pass RUN_DIR/best.pt or RUN_DIR/latest.pt written by `knonik train`"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise KnonikError(
            f"{str(path)!r} is not a knonik BC checkpoint: expected format {FORMAT!r}, "
            f"found {found!r}"
        )
    return data


def load_policy(
    path: str | os.PathLike[str] | dict[str, Any], *, device: str | torch.device = "cpu"
) -> tuple[BCTransformerPolicy, dict[str, Any]]:
    """Rebuild the policy of a checkpoint (in eval mode) and return it with the checkpoint."""
    ckpt = path if isinstance(path, dict) else load_checkpoint(path)
    cfg = PolicyConfig.from_dict(ckpt["policy_config"])
    # The MiniLM table is a buffer in the state dict: never re-embed on load.
    policy = BCTransformerPolicy(cfg, instructions=None)
    policy.instructions = list(ckpt.get("instructions", []))
    policy.load_state_dict(ckpt["policy"])
    policy.to(device).eval()
    return policy, ckpt
