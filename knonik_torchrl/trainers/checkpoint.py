"""Checkpoints: the policy config and weights, plus everything a resumed run needs."""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from knonik_torchrl.errors import EpisodeNotFoundError, KnonikError
from knonik_torchrl.policies import BCTransformerPolicy, PolicyConfig

__all__ = ["save_checkpoint", "load_checkpoint", "load_policy", "rng_state", "set_rng_state"]

FORMAT = "knonik-bc-checkpoint/1"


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
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(
    path: str | os.PathLike[str], policy: BCTransformerPolicy, **extra: Any
) -> Path:
    """Write ``policy`` (config + weights) and ``extra`` entries atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "policy_config": policy.config.to_dict(),
        "instructions": list(policy.instructions),
        "policy": policy.state_dict(),
        **extra,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        EpisodeNotFoundError: the file does not exist.
        KnonikError: the file is not a knonik BC checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise EpisodeNotFoundError(
            f"checkpoint {str(path)!r} does not exist; pass RUN_DIR/best.pt or RUN_DIR/latest.pt "
            "written by `knonik train`"
        )
    data = torch.load(path, map_location="cpu", weights_only=False)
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
