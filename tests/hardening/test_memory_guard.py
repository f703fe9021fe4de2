"""Memory bound (issue 4 item 2, part): near the device's memory, keyframes get BUSY, not OOM.

``engine.memory_high_water`` is set below what the host already uses, so the guard trips at
once: a keyframe is refused with BUSY, status carries a warning, and queries still work.
"""

from __future__ import annotations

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
