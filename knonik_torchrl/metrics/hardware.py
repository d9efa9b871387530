"""A 2 Hz hardware monitor: CPU and RAM via psutil, GPU utilisation/memory/power via NVML.

NVML comes from the optional ``nvidia-ml-py`` package (``pynvml``); without it, or
without a GPU, the GPU fields are ``None``. Energy is NVML power integrated over
the monitor's samples (trapezoid).
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import psutil

__all__ = ["HardwareMonitor", "peak_rss", "process_tree_rss", "reset_peak_rss"]


_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _child_pids(pid: int) -> list[int] | None:
    """Children and further descendants from ``/proc/PID/task/TID/children``; None off Linux."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    found: list[int] = []
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                found.extend(int(c) for c in f.read().split())
        except FileNotFoundError:
            if tid == str(pid):
                return None  # a kernel without CONFIG_PROC_CHILDREN
        except OSError:
            continue  # the thread ended
    return found + [g for c in found for g in (_child_pids(c) or [])]


def _proc_age(pid: int) -> float:
    """Seconds since ``pid`` started (``/proc/PID/stat`` field 22, in clock ticks)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    with open("/proc/uptime") as f:
        uptime = float(f.read().split()[0])
    return uptime - int(fields[19]) / _TICKS


def _statm_rss(pid: int) -> int:
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * _PAGE


def process_tree_rss(pid: int | None = None, *, min_child_age_s: float = 0.0) -> int:
    """Resident set size in bytes of a process and all its live children.

    On Linux it reads ``/proc`` for the process and its descendants only (psutil's
    ``children()`` scans every process on the host, a cost the benchmarks' 10 ms
    sampling need not pay); psutil is the fallback elsewhere.

    Keyword Args:
        min_child_age_s: skip children younger than this: between ``fork`` and ``exec``
            a child briefly reports the whole parent's RSS.

    Examples:
        >>> process_tree_rss() > 0
        True
    """
    pid = pid or os.getpid()
    children = _child_pids(pid)
    if children is not None:
        try:
            total = _statm_rss(pid)
        except OSError:
            return 0
        for child in children:
            try:
                if min_child_age_s <= 0 or _proc_age(child) >= min_child_age_s:
                    total += _statm_rss(child)
            except (OSError, ValueError, IndexError):
                continue  # the child exited meanwhile
        return total
    try:
        proc = psutil.Process(pid)
        procs = [proc, *proc.children(recursive=True)]
    except psutil.Error:
        return 0
    total = 0
    now = time.time()
    for p in procs:
        try:
            if p.pid != pid and min_child_age_s > 0 and now - p.create_time() < min_child_age_s:
                continue
            total += p.memory_info().rss
        except psutil.Error:
            continue
    return total


def reset_peak_rss() -> bool:
    """Reset this process's peak-RSS high-water mark (Linux ``/proc/self/clear_refs``).

    Returns whether it was reset; :func:`peak_rss` then reports the peak since this call.
    """
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss() -> int | None:
    """This process's peak RSS in bytes (the kernel's ``VmHWM``), or None off Linux.

    Exact, unlike sampling: a peak between two samples is not missed.

    Examples:
        >>> peak_rss() >= process_tree_rss(min_child_age_s=1e9) > 0
        True
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


class _NVML:
    def __init__(self, index: int = 0) -> None:
        self.handle: Any = None
        try:
            import pynvml

            pynvml.nvmlInit()
            if pynvml.nvmlDeviceGetCount() > index:
                self.handle = pynvml.nvmlDeviceGetHandleByIndex(index)
                self.nvml = pynvml
                self.name = pynvml.nvmlDeviceGetName(self.handle)
        except Exception:  # no package, no driver, no GPU
            self.handle = None

    def sample(self) -> dict[str, float | None]:
        if self.handle is None:
            return {"gpu_util_pct": None, "gpu_mem_bytes": None, "gpu_power_w": None}
        n = self.nvml
        try:
            util = n.nvmlDeviceGetUtilizationRates(self.handle).gpu
            mem = n.nvmlDeviceGetMemoryInfo(self.handle).used
            power = n.nvmlDeviceGetPowerUsage(self.handle) / 1000.0
        except Exception:
            return {"gpu_util_pct": None, "gpu_mem_bytes": None, "gpu_power_w": None}
        return {"gpu_util_pct": float(util), "gpu_mem_bytes": float(mem), "gpu_power_w": power}


class HardwareMonitor:
    """Samples the machine every ``1 / hz`` seconds in a daemon thread.

    Args:
        hz: sampling rate (2 Hz by default).
        log_path: optional JSON-lines file, one sample per line.
        gpu_index: NVML device index.

    Examples:
        >>> with HardwareMonitor(hz=20) as mon:
        ...     time.sleep(0.15)
        >>> mon.summary()["peak_rss_bytes"] > 0
        True
    """

    def __init__(
        self, *, hz: float = 2.0, log_path: str | os.PathLike[str] | None = None, gpu_index: int = 0
    ) -> None:
        self.interval = 1.0 / hz
        self.log_path = Path(log_path) if log_path is not None else None
        self.gpu_index = gpu_index
        self.samples: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._nvml: _NVML | None = None
        self._t0 = 0.0

    def _sample(self) -> dict[str, Any]:
        vm = psutil.virtual_memory()
        assert self._nvml is not None
        rec: dict[str, Any] = {
            "t": time.perf_counter() - self._t0,
            "cpu_pct": psutil.cpu_percent(interval=None),
            "ram_used_bytes": int(vm.total - vm.available),
            "rss_tree_bytes": process_tree_rss(),
        }
        rec.update(self._nvml.sample())
        return rec

    def _run(self) -> None:
        fh = open(self.log_path, "a") if self.log_path is not None else None  # noqa: SIM115
        try:
            while not self._stop.is_set():
                rec = self._sample()
                self.samples.append(rec)
                if fh is not None:
                    fh.write(json.dumps(rec) + "\n")
                    fh.flush()
                self._stop.wait(self.interval)
        finally:
            if fh is not None:
                fh.close()

    def start(self) -> HardwareMonitor:
        if self._thread is not None:
            return self
        self._nvml = _NVML(self.gpu_index)
        self._t0 = time.perf_counter()
        psutil.cpu_percent(interval=None)
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="knonik-hwmon", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=5)
        self._thread = None

    def __enter__(self) -> HardwareMonitor:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def summary(self) -> dict[str, Any]:
        """Peaks and means over the samples, plus NVML energy in joules (or ``None``)."""
        s = self.samples
        rss = [r["rss_tree_bytes"] for r in s] + [process_tree_rss()]
        gpu_mem = [r["gpu_mem_bytes"] for r in s if r.get("gpu_mem_bytes") is not None]
        gpu_util = [r["gpu_util_pct"] for r in s if r.get("gpu_util_pct") is not None]
        power = [(r["t"], r["gpu_power_w"]) for r in s if r.get("gpu_power_w") is not None]
        energy = None
        if len(power) >= 2:
            pairs = zip(power, power[1:], strict=False)
            energy = sum((t1 - t0) * (p0 + p1) / 2 for (t0, p0), (t1, p1) in pairs)
        cpu = [r["cpu_pct"] for r in s]
        return {
            "samples": len(s),
            "hz": 1.0 / self.interval,
            "peak_rss_bytes": int(max(rss)),
            "mean_cpu_pct": float(sum(cpu) / len(cpu)) if cpu else None,
            "peak_ram_used_bytes": int(max((r["ram_used_bytes"] for r in s), default=0)),
            "gpu_present": bool(gpu_mem),
            "peak_gpu_mem_bytes": int(max(gpu_mem)) if gpu_mem else None,
            "mean_gpu_util_pct": float(sum(gpu_util) / len(gpu_util)) if gpu_util else None,
            "gpu_energy_j": energy,
        }
