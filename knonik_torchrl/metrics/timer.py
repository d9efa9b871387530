"""Where the wall time of a training loop goes: batch fetch, step, and the gap between steps.

For step ``i`` the timer records

* ``fetch``: time inside ``next(loader)`` for the batch of step ``i``;
* ``step``: forward + backward + optimizer step, synchronised with the device;
* ``gap``: from the end of step ``i - 1`` to the start of step ``i`` -- the time the
  compute device sat idle (fetch, host-to-device copy, bookkeeping). The time of an
  evaluation or checkpoint is left out of the gap that spans it
  (:meth:`StepTimer.exclude_until_now`); the next batch's fetch still counts.

``utilisation = sum(step) / (sum(step) + sum(gap))`` is the computed device
utilisation of the study; on CPU it is computed the same way for the CPU.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from knonik_torchrl.metrics.stats import count_stalls, distribution, utilisation

__all__ = ["StepTimer"]


class StepTimer:
    """Collects per-step fetch / step / gap times.

    Args:
        sync: called before reading the clock around a step (e.g.
            ``torch.cuda.synchronize``) so asynchronous devices are timed honestly.
        clock: seconds counter (default ``time.perf_counter``).

    Examples:
        >>> timer = StepTimer()
        >>> timer.start()
        >>> for _ in range(3):
        ...     with timer.fetch():
        ...         pass
        ...     with timer.step():
        ...         pass
        >>> len(timer.step_times), len(timer.gaps)
        (3, 2)
    """

    def __init__(
        self, sync: Callable[[], Any] | None = None, *, clock: Callable[[], float] | None = None
    ) -> None:
        self.sync = sync
        self.clock = clock or time.perf_counter
        self.fetch_times: list[float] = []
        self.step_times: list[float] = []
        self.gaps: list[float] = []
        self.step_ends: list[float] = []
        self.t0: float | None = None
        self.first_batch_at: float | None = None
        self._last_end: float | None = None

    def start(self) -> None:
        """Mark the start of training (time to first batch counts from here)."""
        self.t0 = self.clock()

    def exclude_until_now(self) -> None:
        """Leave the idle time until now (evaluation, checkpointing) out of the next gap,
        which then counts from here: the next batch's fetch (a new epoch's first, which a
        loader may be slow to start) is still data wait. Dropping the whole gap hid it."""
        if self._last_end is not None:
            self._last_end = self.clock()

    @contextmanager
    def fetch(self) -> Iterator[None]:
        t = self.clock()
        yield
        now = self.clock()
        self.fetch_times.append(now - t)
        if self.first_batch_at is None:
            self.first_batch_at = now

    @contextmanager
    def step(self) -> Iterator[None]:
        if self.sync is not None:
            self.sync()
        t = self.clock()
        if self._last_end is not None:
            self.gaps.append(t - self._last_end)
        yield
        if self.sync is not None:
            self.sync()
        end = self.clock()
        self.step_times.append(end - t)
        self.step_ends.append(end - (self.t0 if self.t0 is not None else t))
        self._last_end = end

    @property
    def time_to_first_batch(self) -> float | None:
        if self.t0 is None or self.first_batch_at is None:
            return None
        return self.first_batch_at - self.t0

    def summary(self) -> dict[str, Any]:
        """The timing fields of ``metrics.json``."""
        util = utilisation(self.step_times, self.gaps)
        return {
            "batch_fetch_s": distribution(self.fetch_times),
            "inter_step_gap_s": distribution(self.gaps),
            "step_time_s": distribution(self.step_times),
            "stall_count": count_stalls(self.fetch_times),
            "stall_threshold_s": 2.0 * float(np.mean(self.fetch_times))
            if self.fetch_times
            else None,
            "time_to_first_batch_s": self.time_to_first_batch,
            "compute_utilisation": util,
            "compute_idle": 1.0 - util if self.step_times else 0.0,
            "data_wait_fraction": 1.0 - util if self.step_times else 0.0,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """Raw per-step arrays (seconds) for ``timings.npz``."""
        return {
            "fetch_s": np.asarray(self.fetch_times),
            "step_s": np.asarray(self.step_times),
            "gap_s": np.asarray(self.gaps),
            "step_end_s": np.asarray(self.step_ends),
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "fetch_times": list(self.fetch_times),
            "step_times": list(self.step_times),
            "gaps": list(self.gaps),
            "step_ends": list(self.step_ends),
            "time_to_first_batch": self.time_to_first_batch,
        }

    def rewind(self, state: dict[str, Any]) -> None:
        """Keep only the steps ``state`` (an earlier :meth:`state_dict`, or ``{}``: none)
        holds; the time to first batch stays."""
        self.fetch_times = list(state.get("fetch_times", []))
        self.step_times = list(state.get("step_times", []))
        self.gaps = list(state.get("gaps", []))
        self.step_ends = list(state.get("step_ends", []))

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue after a resume (time to first batch keeps the first run's value)."""
        self.fetch_times = list(state["fetch_times"])
        self.step_times = list(state["step_times"])
        self.gaps = list(state["gaps"])
        self.step_ends = list(state.get("step_ends", []))
