"""The throughput benchmark runs end to end on a tiny batch (eager, no compile)."""

from __future__ import annotations

from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.training.bench_step import measure_step_throughput
from ngm_service.training.config import TrainingConfig


def test_measure_step_throughput_smoke() -> None:
    out = measure_step_throughput(
        MapConfig(encoding=EncodingConfig(compile="off")),
        TrainingConfig(fields_per_step=2, rays_per_field=16),
        steps=2,
        warmup=1,
    )
    assert out["points"] == 2 * 16 * 24
    assert out["points_per_s"] > 0 and out["update_points_per_s"] > 0
    assert out["fields"] > 0 and out["compile_active"] is False
    assert out["calib_gather_ns"] > 0
