"""The memory guard reads the container's cgroup limit, not only the host's RAM."""

from __future__ import annotations

from pathlib import Path

from ngm_service.engine.device_memory import device_memory_mb


def _cgroup(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_a_cgroup_v2_limit_below_the_host_is_the_total(tmp_path: Path) -> None:
    root = _cgroup(
        tmp_path,
        {
            "memory.max": str(512 << 20),
            "memory.current": str(300 << 20),
            "memory.stat": f"anon 1\ninactive_file {100 << 20}\n",
        },
    )
    used, total = device_memory_mb("cpu", cgroup_root=root)
    assert total == 512.0
    assert used == 200.0  # reclaimable page cache is not counted


def test_cgroup_v1_and_no_limit(tmp_path: Path) -> None:
    v1 = _cgroup(
        tmp_path / "v1",
        {
            "memory/memory.limit_in_bytes": str(1 << 30),
            "memory/memory.usage_in_bytes": str(256 << 20),
        },
    )
    assert device_memory_mb("cpu", cgroup_root=v1) == (256.0, 1024.0)
    unlimited = _cgroup(tmp_path / "v2", {"memory.max": "max", "memory.current": "1"})
    host = device_memory_mb("cpu", cgroup_root=tmp_path / "none")
    assert host is not None and host[1] > 0
    assert device_memory_mb("cpu", cgroup_root=unlimited)[1] == host[1]  # host RAM then
