"""A description of the machine a benchmark or training run ran on (torch-free).

Every benchmark JSON and ``metrics.json`` records one, so numbers from different machines
are never compared by accident.
"""

from __future__ import annotations

import os
import platform
import sys
from importlib import metadata
from typing import Any

__all__ = ["describe_machine"]

_PACKAGES = ("numpy", "torch", "torchrl", "tensordict", "av", "h5py", "zstandard")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gb() -> float | None:
    try:
        import psutil
    except ImportError:
        return None
    return round(psutil.virtual_memory().total / 2**30, 1)


def describe_machine(**extra: Any) -> dict[str, Any]:
    """Platform, CPU, memory, load and package versions, plus ``extra`` fields.

    Package versions come from the installed distributions (nothing is imported); the
    GPU is named only when torch is already imported and sees one.

    Examples:
        >>> d = describe_machine(note="example")
        >>> sorted(k for k in ("cpu", "cpu_count", "python", "note") if k in d)
        ['cpu', 'cpu_count', 'note', 'python']
    """
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    desc: dict[str, Any] = {
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "memory_gb": _memory_gb(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "packages": versions,
    }
    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_available():
        desc["gpu"] = torch.cuda.get_device_name(0)
    desc.update(extra)
    return desc
