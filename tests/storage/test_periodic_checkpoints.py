"""Periodic checkpoints and log compaction (issue 15 item 3) through the real service.

With ``checkpoint_interval_s`` short, checkpoints keep being written while keyframes stream in
and only ``checkpoints_kept`` stay; with ``wal_compaction`` the log segments that every kept
checkpoint covers are deleted, so the log stays bounded; a restart still has every keyframe.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient

W, H = 256, 192
STORAGE = {
    "checkpoint_interval_s": 0.5,
    "checkpoints_kept": 2,
    "wal_compaction": True,
    "wal_segment_max_bytes": 1 << 20,
}
ENGINE = {"mode": "continuous", "ack": "accepted", "checkpoint_on_shutdown": False}


def _keyframe(i: int) -> tuple[np.ndarray, np.ndarray, dict[str, Any], np.ndarray]:
    rng = np.random.default_rng(i)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)  # incompressible: fills segments
    depth = np.full((H, W), 2.0, np.float32)
    K = {"fx": 200.0, "fy": 200.0, "cx": W / 2, "cy": H / 2, "width": W, "height": H}
    T = np.eye(4)
    T[0, 3] = 0.05 * i
    return rgb, depth, K, T


def _segments(data: Path) -> list[str]:
    return sorted(p.name for p in (data / "wal").glob("wal-*.log"))


@pytest.mark.timeout(180)
def test_periodic_checkpoints_are_pruned_and_the_log_compacted(
    make_service: Any, zrouter: str, tmp_path: Path
) -> None:
    data = tmp_path / "data"
    svc = make_service(engine=ENGINE, storage={**STORAGE, "data_dir": str(data)})
    ngm = NgmClient.connect(zrouter, timeout_s=30.0)
    ngm.wait_until_ready(30.0)
    seen_segments: set[str] = set()
    seen_checkpoints: set[str] = set()
    for i in range(40):
        ngm.add_keyframe(i, *_keyframe(i))
        seen_segments.update(_segments(data))
        seen_checkpoints.update(p.name for p in (data / "checkpoints").glob("ckpt-*.ngmc"))
        time.sleep(0.1)
    deadline = time.monotonic() + 30
    while ngm.status().keyframes < 40 and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.5)  # at least one more periodic checkpoint covering everything
    kept = sorted(p.name for p in (data / "checkpoints").glob("ckpt-*.ngmc"))
    seen_checkpoints.update(kept)
    segments = _segments(data)
    assert len(seen_checkpoints) >= 3, seen_checkpoints  # written periodically, ...
    assert len(kept) <= STORAGE["checkpoints_kept"], kept  # ... and pruned
    assert len(seen_segments) >= 4, seen_segments  # 40 x ~150 KB rolled several segments
    assert len(segments) < len(seen_segments), (segments, seen_segments)  # compacted
    assert sum(p.stat().st_size for p in (data / "wal").glob("wal-*.log")) < 3 << 20
    svc.close()

    make_service(engine=ENGINE, storage={**STORAGE, "data_dir": str(data)})
    ngm.wait_until_ready(30.0)
    assert ngm.status().keyframes == 40
    assert all(ngm.add_keyframe(i, *_keyframe(i)).duplicate for i in (0, 17, 39))
    ngm.close()


@pytest.mark.timeout(120)
def test_queries_go_on_while_a_checkpoint_is_written(
    make_service: Any, zrouter: str, tmp_path: Path
) -> None:
    """A save takes no write lock (the worker, the map's only writer, is busy saving): an SDF
    query during a slow save answers at once. Under the write lock the soak's 1.8 GB
    checkpoints held every query for 5 s."""
    import threading

    svc = make_service(engine=ENGINE, storage={"data_dir": str(tmp_path / "data")})
    ngm = NgmClient.connect(zrouter, timeout_s=30.0)
    ngm.wait_until_ready(30.0)
    ngm.add_keyframe(0, *_keyframe(0))
    while ngm.status().keyframes < 1:
        time.sleep(0.05)
    mapper = svc.engine.mapper
    real = mapper.state_dict

    def slow_state_dict() -> Any:
        time.sleep(2.0)  # a map of thousands of keyframes
        return real()

    mapper.state_dict = slow_state_dict
    saver = threading.Thread(target=ngm.save)
    saver.start()
    time.sleep(0.3)  # the save is running
    t0 = time.perf_counter()
    ngm.sdf(np.zeros((1000, 3), np.float32))
    took = time.perf_counter() - t0
    saver.join(30.0)
    assert took < 1.0, f"an SDF query waited {took:.2f} s for a checkpoint"
    ngm.close()
