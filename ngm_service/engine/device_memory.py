"""How full the device's memory is, for the memory guard (``engine.memory_high_water``).

On CPU the bound that kills the process is the container's cgroup limit when there is one,
not the host's RAM: a service in a 4 GiB container on a 128 GiB host must refuse keyframes
near 4 GiB. cgroup v2 (``memory.max`` / ``memory.current``) and v1
(``memory.limit_in_bytes`` / ``memory.usage_in_bytes``) are read; the tighter of the cgroup
and the host wins. On CUDA, memory the caching allocator holds but does not use counts as
free (``mem_get_info`` counts it as used).
"""

from __future__ import annotations

from pathlib import Path

CGROUP_ROOT = Path("/sys/fs/cgroup")
"""Where the process's cgroup files are (a container sees its own cgroup here)."""

_UNLIMITED = 1 << 60
"""cgroup v1 writes a huge number for "no limit"."""


def device_memory_mb(device: str, cgroup_root: Path | None = None) -> tuple[float, float] | None:
    """(used, total) memory of a device in MiB: GPU memory on cuda, RAM on cpu.

    Args:
        device: ``cpu``, ``cuda`` or ``cuda:N``.
        cgroup_root: The cgroup mount (default ``CGROUP_ROOT``).

    Returns:
        The pair, or None when it cannot be read.
    """
    try:
        if device.startswith("cuda"):
            return _cuda_mb(device)
        host = _host_mb()
        limited = _cgroup_mb(CGROUP_ROOT if cgroup_root is None else cgroup_root)
        if limited is not None and limited[1] < host[1]:
            return limited
        return host
    except (OSError, KeyError, ValueError, RuntimeError, IndexError):
        return None


def _cuda_mb(device: str) -> tuple[float, float]:
    import torch

    dev = torch.device(device)
    free, total = torch.cuda.mem_get_info(dev)
    cached_free = torch.cuda.memory_reserved(dev) - torch.cuda.memory_allocated(dev)
    return (total - free - cached_free) / 2**20, total / 2**20


def _host_mb() -> tuple[float, float]:
    info: dict[str, float] = {}
    with open("/proc/meminfo") as f:
        for line in f:
            name, value = line.split(":", 1)
            info[name] = float(value.split()[0]) / 1024
    return info["MemTotal"] - info["MemAvailable"], info["MemTotal"]


def _cgroup_mb(root: Path) -> tuple[float, float] | None:
    """(used, limit) of the cgroup in MiB, or None without a limit."""
    for limit_name, usage_name, stat_name, inactive in (
        ("memory.max", "memory.current", "memory.stat", "inactive_file"),  # v2
        (
            "memory/memory.limit_in_bytes",
            "memory/memory.usage_in_bytes",
            "memory/memory.stat",
            "total_inactive_file",
        ),  # v1
    ):
        limit_file, usage_file = root / limit_name, root / usage_name
        if not limit_file.is_file() or not usage_file.is_file():
            continue
        raw = limit_file.read_text().strip()
        if raw == "max" or int(raw) >= _UNLIMITED:
            return None
        used = int(usage_file.read_text().strip())
        # page cache the kernel can drop (the log's and checkpoints' pages) is not pressure
        used -= _stat(root / stat_name).get(inactive, 0)
        return max(used, 0) / 2**20, int(raw) / 2**20
    return None


def _stat(path: Path) -> dict[str, int]:
    if not path.is_file():
        return {}
    pairs = (line.split() for line in path.read_text().splitlines())
    return {p[0]: int(p[1]) for p in pairs if len(p) == 2 and p[1].isdigit()}
