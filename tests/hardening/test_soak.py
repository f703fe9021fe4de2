"""Soak (issue 4 item 4, "Long runs"): 8 SDF clients at full rate + 5 keyframes/s, bounded length.

``NGM_SOAK_S`` sets the loaded phase (default 10 s for CI; the 30-minute run is by hand with
``ngm-bench soak --seconds 1800``, which starts the service itself with its caps on). Asserts
no error other than BUSY, at most 5 % of queries BUSY, a bounded p99, every answer consistent
with the known wall (``wrong_answers``), that training progressed and that the sampler took its
timeline; prints the report. The corridor, the oracle and the data-dir reading are checked
without a service.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ngm_service.transport.soak import run_soak
from ngm_service.transport.soak_monitor import data_dir_usage
from ngm_service.transport.soak_scene import WALL_Z_M, Corridor, answer_is_wrong, query_points

SOAK_S = float(os.environ.get("NGM_SOAK_S", "10"))
P99_LIMIT_MS = 500.0
"""8 clients of 1,000 points on 2 cores while keyframes stream in: measured p99 19-43 ms."""


@pytest.mark.timeout(SOAK_S + 180)
def test_soak(make_service: Any, zrouter: str) -> None:
    make_service(engine={"mode": "continuous"})
    report = run_soak(zrouter, SOAK_S, clients=8, points=1000, ingest_hz=5.0)
    print("\nsoak:", json.dumps({k: v for k, v in report.items() if k != "timeline"}))
    assert report["errors"] == {}, report
    assert report["ingest_errors"] == {}, report
    assert report["queries"] > 0
    assert report["ingest_acked"] > 0
    assert report["iterations"][1] > report["iterations"][0], "training did not progress"
    assert report["busy_fraction"] <= 0.05, report
    assert report["wrong_answers"] == 0, report
    assert report["sdf_p99_ms"] < P99_LIMIT_MS, report
    tl = report["timeline"]
    assert report["samples"] >= 3 and len(tl["rss_mb"]) == report["samples"]
    assert all(r is not None and r > 0 for r in tl["rss_mb"]), tl["rss_mb"]
    assert tl["fields"] == sorted(tl["fields"]), "the map lost fields"
    assert sum(tl["queries"]) == report["queries"]


def test_corridor_grows_then_revisits() -> None:
    path = Corridor.for_run(keyframes=102, growth_fraction=0.5, length_m=10.0, size=(32, 24))
    assert path.growth_keyframes == 51 and path.step_m == pytest.approx(0.05)
    xs = [path.x_of(n) for n in range(200)]
    assert xs[:51] == sorted(xs[:51]) and xs[50] == pytest.approx(path.length_m)
    assert min(xs[51:]) >= 0.0 and max(xs[51:]) <= path.length_m + 1e-9  # revisits only
    assert xs[100] == pytest.approx(0.0) and xs[150] == pytest.approx(path.length_m)
    rgb, depth, T, K = path.keyframe(60)
    assert rgb.shape == (24, 32, 3) and abs(float(depth.mean()) - WALL_Z_M) < 1e-3
    assert T[0, 3] == pytest.approx(xs[60]) and K["width"] == 32
    assert Corridor.for_run(1800 * 5, 0.4, 30.0, (160, 120)).length_m == pytest.approx(30.0)


def test_oracle_knows_the_wall() -> None:
    pts = query_points(np.random.default_rng(0), 500, 0.0, 1.0)
    truth = (WALL_Z_M - pts[:, 2]).astype(np.float32)
    observed = np.ones(len(pts), bool)
    observed[-8:] = False
    assert not answer_is_wrong(observed, truth, pts)
    assert answer_is_wrong(observed, -truth, pts)  # signs flipped
    far_seen = observed.copy()
    far_seen[-1] = True
    assert answer_is_wrong(far_seen, truth, pts)


def test_data_dir_usage_reads_the_layout(tmp_path: Path) -> None:
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "wal").mkdir()
    (tmp_path / "spill" / "store-x").mkdir(parents=True)
    for name in ("ckpt-000004.ngmc", "ckpt-000005.ngmc", ".ckpt-000006.tmp"):
        (tmp_path / "checkpoints" / name).write_bytes(b"x" * (1 << 20))
    for name in ("wal-000002.log", "wal-000003.log", "wal.lock"):
        (tmp_path / "wal" / name).write_bytes(b"x" * (1 << 19))
    (tmp_path / "spill" / "store-x" / "kf-1.rgb.npy").write_bytes(b"x" * (1 << 18))
    got = data_dir_usage(tmp_path)
    assert got["checkpoints"] == 2 and got["checkpoint_seq"] == 5 and got["checkpoint_mb"] == 2
    assert got["wal_segments"] == ["wal-000002.log", "wal-000003.log"] and got["wal_mb"] == 1
    assert got["spill_mb"] == 0.25
    assert data_dir_usage(tmp_path / "absent")["checkpoints"] == 0
