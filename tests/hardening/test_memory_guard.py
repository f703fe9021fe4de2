"""Memory bound (issue 4 item 2, part): near the device's memory, keyframes get BUSY, not OOM.

``engine.memory_high_water`` is set below what the host already uses, so the guard trips at
once: a keyframe is refused with BUSY, status carries a warning, and queries still work.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmBusy, NgmClient
from ngm_service.engine.device_memory import device_memory_mb


def test_keyframes_busy_near_device_memory(make_service: Any, zrouter: str, frames: list) -> None:
    make_service(engine={"memory_high_water": 1e-6})
    f = frames[0]
    with NgmClient.connect(zrouter, timeout_s=20.0, ingest_retries=1) as ngm:
        ngm.wait_until_ready(30.0)
        with pytest.raises(NgmBusy, match="memory"):
            ngm.add_keyframe(0, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
        st = ngm.status()
        assert st.keyframes == 0
        assert any("refused" in w for w in st.warnings), st.warnings
        assert ngm.sdf(np.zeros((4, 3), np.float32)).sdf_m.shape == (4,)


def test_no_warning_below_high_water(make_service: Any, zrouter: str) -> None:
    make_service(engine={"memory_high_water": 1.0})
    with NgmClient.connect(zrouter, timeout_s=20.0) as ngm:
        ngm.wait_until_ready(30.0)
        assert ngm.status().warnings == []


def test_device_memory_reads_cpu() -> None:
    used, total = device_memory_mb("cpu") or (0.0, 0.0)
    assert 0 < used < total


def test_the_guard_reads_the_cgroup_before_each_keyframe(
    make_service: Any, zrouter: str, frames: list, tmp_path: Any, monkeypatch: Any
) -> None:
    """A container near its cgroup limit refuses the next keyframe, however much RAM the
    host has and although the last keyframe's own check saw room."""
    from ngm_service.engine import device_memory

    (tmp_path / "memory.max").write_text(str(1 << 30))
    current = tmp_path / "memory.current"
    current.write_text(str(100 << 20))
    monkeypatch.setattr(device_memory, "CGROUP_ROOT", tmp_path)
    make_service(engine={"memory_high_water": 0.9})
    f = frames[0]
    with NgmClient.connect(zrouter, timeout_s=20.0, ingest_retries=1) as ngm:
        ngm.wait_until_ready(30.0)
        assert not ngm.add_keyframe(0, f.rgb, f.depth_m, f.intrinsics, f.T_W_C).duplicate
        current.write_text(str(980 << 20))  # something else in the container took the rest
        time.sleep(0.6)
        with pytest.raises(NgmBusy, match=r"980 of 1024 MB"):
            ngm.add_keyframe(1, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
