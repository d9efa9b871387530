"""LIBERO's observation keys, as the loaders read them and the BC policy expects them.

Torch-free: the stored paths of a LIBERO episode are ``obs/<key>`` and ``actions``
(:mod:`knonik_torchrl.format` keys); a loader batch nests them as ``("obs", <key>)``.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["IMAGE_KEYS", "DEFAULT_OBS_KEYS", "stored_keys"]

#: LIBERO's camera keys: uint8 ``[H, W, 3]`` per step, passed through as stored (never
#: cast). Loaders tell cameras by their data (uint8 frames), not by these names.
IMAGE_KEYS: tuple[str, ...] = ("agentview_rgb", "eye_in_hand_rgb")
#: LIBERO's BC config: both cameras + gripper and joint states.
DEFAULT_OBS_KEYS: tuple[str, ...] = (
    "agentview_rgb",
    "eye_in_hand_rgb",
    "gripper_states",
    "joint_states",
)


def stored_keys(obs_keys: Sequence[str] = DEFAULT_OBS_KEYS) -> list[str]:
    """The stored paths a loader reads for ``obs_keys``: each under ``obs/``, then actions.

    Examples:
        >>> stored_keys(["agentview_rgb", "joint_states"])
        ['obs/agentview_rgb', 'obs/joint_states', 'actions']
    """
    return [f"obs/{k}" for k in obs_keys] + ["actions"]
