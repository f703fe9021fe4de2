"""A tiny real mapper and wall keyframes for engine tests (32x24 images, 4-level tables)."""

from __future__ import annotations

import numpy as np

from ngm_service.core.types import Intrinsics, Keyframe
from ngm_service.engine.mapper import Mapper
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.queries.config import QueryConfig
from ngm_service.training.config import TrainingConfig

K = Intrinsics(16.0, 16.0, 15.5, 11.5, 32, 24)


def wall_keyframe(kid: int, step_m: float = 0.5) -> Keyframe:
    """Keyframe ``kid``: a flat wall 1.5 m ahead, the camera ``step_m * kid`` along x."""
    T = np.eye(4)
    T[0, 3] = step_m * kid
    rgb = np.full((24, 32, 3), 120, np.uint8)
    return Keyframe(kid, float(kid), rgb, np.full((24, 32), 1.5, np.float32), K, T)


def tiny_mapper() -> Mapper:
    """A real mapper small enough to train in milliseconds on the CPU."""
    return Mapper(
        MapConfig(encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off")),
        TrainingConfig(fields_per_step=2, rays_per_field=16),
        QueryConfig(mesh_min_iterations=0),
    )
