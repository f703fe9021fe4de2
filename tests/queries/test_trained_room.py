"""Queries on a box room trained for a few seconds with the real bank, trainer and ray caster."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from qboxroom import (
    ROOM_MAX,
    ROOM_MIN,
    camera,
    caster,
    points_on_walls,
    poses,
    render_keyframes,
    room_sdf,
    wall_color,
)

from ngm_service.engine.mapper import Mapper
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.queries.config import QueryConfig
from ngm_service.training.config import TrainingConfig

TAU = 0.1


@pytest.fixture(scope="module")
def room() -> Mapper:
    torch.manual_seed(0)
    map_cfg = MapConfig(
        truncation_m=TAU,
        encoding=EncodingConfig(levels=6, log2_table_size=10, finest_scale=0.01, compile="off"),
    )
    train_cfg = TrainingConfig(fields_per_step=8, rays_per_field=64, learning_rate=1e-2)
    mapper = Mapper(map_cfg, train_cfg, QueryConfig(mesh_min_iterations=0, mesh_block_cells=16))
    for kf in render_keyframes(8):
        mapper.add_keyframe(kf)
    for _ in range(200):
        mapper.train_step()
    return mapper


def test_sdf_sign_and_value_near_the_walls(room):
    p = np.random.default_rng(0).uniform(ROOM_MIN, ROOM_MAX, (20000, 3))
    truth = room_sdf(p)
    res = room.sdf(p.astype(np.float32))
    band = (np.abs(truth) < TAU) & res.observed
    assert band.sum() > 500
    assert np.mean(np.abs(res.sdf_m[band] - truth[band]) < TAU) > 0.99
    clear = (truth > 1.5 * TAU) & (truth < 0.6) & res.observed
    assert np.mean(res.sdf_m[clear] > 0) > 0.98


def test_mesh_lies_on_the_walls(room):
    mesh = room.mesh(0.04)
    assert len(mesh.faces) > 1000
    dist = np.abs(room_sdf(mesh.vertices_W.astype(np.float64)))
    assert np.median(dist) < 0.02
    assert len(np.unique(mesh.vertices_W, axis=0)) == len(mesh.vertices_W)
    again = room.mesh(0.04)
    assert room.mesh_cache.last_stats.computed_blocks == 0
    np.testing.assert_array_equal(again.faces, mesh.faces)


def test_render_matches_ray_cast_depth(room):
    from ngm_service.datasets.types import Intrinsics as DsIntrinsics

    k = camera(32, 24)
    T = poses(8)[1]
    view = room.render(T, k)
    assert view.rgb.shape == (24, 32, 3) and view.rgb.dtype == np.uint8
    assert view.depth_m.dtype == np.float32 and view.normals_W.shape == (24, 32, 3)
    _, truth = caster().render(T, DsIntrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height))
    hit = view.depth_m > 0
    assert hit.mean() > 0.9
    assert np.median(np.abs(view.depth_m[hit] - truth[hit])) < 0.03


def test_map_quality_colour_learned_by_the_network(room):
    """Without the prior, the colour is the network's alone: on the walls it is the rendered
    colour function (a channel swap in the loss target or the sampling fails this)."""
    p = points_on_walls(20000, 0.01, seed=5)
    res = room.sdf(p.astype(np.float32), with_color=True)
    ok = res.observed
    assert ok.mean() > 0.4
    err = np.abs(res.color[ok].astype(float) - wall_color(p)[ok])
    assert np.median(err) < 25 and np.quantile(err, 0.9) < 70  # of 255; measured 12, 47
