"""Window samplers for TorchRL replay buffers over Knonik storages."""

from __future__ import annotations

from knonik_torchrl.samplers.window_sampler import KnonikWindowSampler
from knonik_torchrl.samplers.windows import WindowIndex, window_counts, window_steps

__all__ = ["KnonikWindowSampler", "WindowIndex", "window_counts", "window_steps"]
