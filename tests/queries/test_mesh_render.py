"""Mesh extraction (welding, block culling, cache) and view rendering on analytic stand-ins."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from qstandin import AnalyticBank, grid_centers

from ngm_service.core.types import Intrinsics
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.mesh import MeshCache, extract_mesh, mesh_to_bytes
from ngm_service.queries.render import render_view

CFG = QueryConfig()
SPHERE = ((0.13, 0.02, -0.05), 0.7)


@pytest.fixture
def sphere_bank():
    return AnalyticBank(grid_centers((-1, -1, -1), (1, 1, 1), 1.0), sphere=SPHERE)


def _dense_blocks(bank, cells: int, voxel: float) -> int:
    c = bank.centers_W().numpy()
    size = cells * voxel
    lo = np.floor((c.min(0) - bank.radius_m) / size)
    hi = np.floor((c.max(0) + bank.radius_m) / size)
    return int(np.prod(hi - lo + 1))


def test_sphere_mesh_is_welded_watertight_and_on_the_surface(sphere_bank):
    trimesh = pytest.importorskip("trimesh")
    cache = MeshCache()
    mesh = extract_mesh(sphere_bank, FieldIndex(sphere_bank), CFG, voxel_size_m=0.04, cache=cache)
    assert mesh.vertices_W.dtype == np.float32 and mesh.faces.dtype == np.int32
    assert mesh.colors.dtype == np.uint8 and mesh.colors.shape == mesh.vertices_W.shape
    assert len(np.unique(mesh.vertices_W, axis=0)) == len(mesh.vertices_W)  # welded seams
    err = sphere_bank.true_sdf(torch.from_numpy(mesh.vertices_W)).abs()
    assert float(err.max()) < 0.003
    tm = trimesh.Trimesh(mesh.vertices_W, mesh.faces, process=False)
    assert tm.is_watertight
    assert tm.volume == pytest.approx(4 / 3 * math.pi * SPHERE[1] ** 3, rel=0.02)  # outward
    expected = (np.sin(mesh.vertices_W) * 0 + 1) / (1 + np.exp(-mesh.vertices_W)) * 255
    assert np.abs(mesh.colors - expected).max() <= 2
    stats = cache.last_stats
    assert stats.surface_blocks < stats.candidate_blocks
    # only near-surface samples were evaluated densely: far fewer than a dense grid of blocks
    dense = stats.candidate_blocks * (CFG.mesh_block_cells + 1) ** 3
    assert stats.fine_points < 0.1 * dense


def test_blocks_outside_field_spheres_are_never_evaluated():
    centers = np.array([[0.0, 0, 0], [6.0, 6, 6]])  # two far-apart fields: a big empty box
    bank = AnalyticBank(centers, sphere=((0.0, 0, 0), 0.5))
    cache = MeshCache()
    extract_mesh(bank, FieldIndex(bank), CFG, voxel_size_m=0.02, cache=cache)
    stats = cache.last_stats
    assert stats.candidate_blocks < 0.1 * _dense_blocks(bank, CFG.mesh_block_cells, 0.02)
    per_sphere = (2 * bank.radius_m / (CFG.mesh_block_cells * 0.02) + 1) ** 3
    assert stats.candidate_blocks <= 2 * per_sphere


def test_cache_hit_and_partial_recompute(sphere_bank):
    index = FieldIndex(sphere_bank)
    cache = MeshCache()
    first = extract_mesh(sphere_bank, index, CFG, voxel_size_m=0.04, cache=cache)
    calls = sphere_bank.infer_calls
    again = extract_mesh(sphere_bank, index, CFG, voxel_size_m=0.04, cache=cache)
    assert cache.last_stats.computed_blocks == 0 and sphere_bank.infer_calls == calls
    np.testing.assert_array_equal(first.vertices_W, again.vertices_W)
    # change one corner field's output: only blocks within its reach are recomputed
    sphere_bank.bias[0] = 0.5
    cache.mark_dirty([0])
    partial = extract_mesh(sphere_bank, index, CFG, voxel_size_m=0.04, cache=cache)
    stats = cache.last_stats
    assert 0 < stats.computed_blocks < stats.candidate_blocks
    fresh = extract_mesh(sphere_bank, index, CFG, voxel_size_m=0.04)
    np.testing.assert_allclose(
        np.sort(partial.vertices_W, 0), np.sort(fresh.vertices_W, 0), atol=1e-6
    )
    # moving a field without marking it is detected from its centre
    T = sphere_bank.T_W_F[26:27].clone()
    T[:, :3, 3] += 0.2
    sphere_bank.set_poses(torch.tensor([26]), T)
    extract_mesh(sphere_bank, index, CFG, voxel_size_m=0.04, cache=cache)
    assert 0 < cache.last_stats.computed_blocks < cache.last_stats.candidate_blocks


def test_bounds_crop_and_export(sphere_bank):
    trimesh = pytest.importorskip("trimesh")
    bounds = np.array([[0.0, -1, -1], [1.0, 1, 1]])
    mesh = extract_mesh(sphere_bank, None, CFG, voxel_size_m=0.04, bounds=bounds)
    assert len(mesh.faces) and (mesh.vertices_W[:, 0] >= 0).all()
    for fmt in ("ply", "glb"):
        data = mesh_to_bytes(mesh, fmt)
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=False)
        assert len(loaded.vertices) == len(mesh.vertices_W)
    with pytest.raises(ValueError):
        mesh_to_bytes(mesh, "obj")


def test_render_box_room_depth_and_normals():
    lo, hi = np.array([-2.0, -1.5, -1.2]), np.array([2.0, 1.5, 1.2])
    bank = AnalyticBank(grid_centers(lo + 0.2, hi - 0.2, 0.9), box=(lo, hi))
    intr = Intrinsics(fx=40.0, fy=40.0, cx=31.5, cy=23.5, width=64, height=48)
    T = np.eye(4)
    T[:3, 3] = [0.3, 0.1, -0.2]  # looking along +z at the wall z = 1.2
    res = render_view(bank, FieldIndex(bank), CFG, T, intr, with_normals=True)
    assert res.rgb.shape == (48, 64, 3) and res.rgb.dtype == np.uint8
    assert res.depth_m.shape == (48, 64) and res.depth_m.dtype == np.float32
    # ray-box truth: z-depth of the first wall along each pixel ray
    v, u = np.mgrid[0:48, 0:64]
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (hi - T[:3, 3]) / d, (lo - T[:3, 3]) / d).min(-1)
    assert np.median(np.abs(res.depth_m - t)) < 0.01
    wall = np.abs(res.depth_m - 1.4) < 0.01  # pixels that see the far wall
    assert wall.sum() > 100
    assert np.median(res.normals_W[wall][:, 2]) < -0.99


def test_incremental_extraction_yields_between_batches(sphere_bank):
    from ngm_service.queries.mesh import extract_mesh_steps

    cache = MeshCache()
    cfg = CFG.model_copy(update={"mesh_blocks_per_step": 8})
    steps = extract_mesh_steps(sphere_bank, cfg, voxel_size_m=0.04, cache=cache)
    yields = 0
    while True:
        try:
            next(steps)
        except StopIteration as done:
            mesh = done.value
            break
        yields += 1
        cache.mark_dirty([3])  # e.g. a training step between two batches
    assert yields >= 2 and cache.dirty == {3}
    whole = extract_mesh(sphere_bank, None, CFG, voxel_size_m=0.04)
    np.testing.assert_allclose(np.sort(mesh.vertices_W, 0), np.sort(whole.vertices_W, 0), atol=1e-6)
