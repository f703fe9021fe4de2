"""Queries of a box room mapped with the explicit prior and no training: SDF on both sides of the
walls, unobserved space, colour, the prior-first mesh, both evaluation paths, and re-fusion
after a graph update that moves keyframes relative to their fields."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from qboxroom import ROOM_MAX, ROOM_MIN, render_keyframes, room_sdf, wall_color

from ngm_service.core.types import GraphUpdate
from ngm_service.engine.mapper import Mapper
from ngm_service.map.config import EncodingConfig, MapConfig, PriorConfig
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries.blend import blend
from ngm_service.queries.config import QueryConfig
from ngm_service.training.config import TrainingConfig

TAU = 0.1


def make_mapper(**query: object) -> Mapper:
    map_cfg = MapConfig(
        truncation_m=TAU,
        encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off"),
        prior=PriorConfig(enabled=True, voxel_size_m=0.04),
    )
    train_cfg = TrainingConfig(fields_per_step=4, rays_per_field=32)
    return Mapper(map_cfg, train_cfg, QueryConfig(mesh_block_cells=16, **query))


@pytest.fixture(scope="module")
def room() -> Mapper:
    mapper = make_mapper()
    for kf in render_keyframes(12, 96, 72):
        mapper.add_keyframe(kf)
    return mapper


def test_sdf_within_tau_on_both_sides_of_the_walls(room: Mapper) -> None:
    """Thresholds from measurement (box room, 12 keyframes, 4 cm grid), with margin: projective
    TSDF overestimates distances seen at an angle, so errors grow away from the surface."""
    rng = np.random.default_rng(0)
    p = rng.uniform(ROOM_MIN - 0.08, ROOM_MAX + 0.08, (40000, 3)).astype(np.float32)
    truth = room_sdf(p.astype(np.float64))
    res = room.sdf(p)
    near = res.observed & (np.abs(truth) < 0.02)
    inside = res.observed & (truth > 0.02) & (truth < 0.08)
    behind = res.observed & (truth < -0.02) & (truth > -0.08)
    assert near.sum() > 1000 and inside.sum() > 1000 and behind.sum() > 1000
    err = np.abs(res.sdf_m - truth)
    assert np.quantile(err[near], 0.9) < 0.012  # measured 0.008
    assert np.quantile(err[inside], 0.9) < 0.03 and np.quantile(err[behind], 0.9) < 0.03
    assert np.mean(res.sdf_m[inside] > 0) > 0.99
    assert np.mean(res.sdf_m[behind] < 0) > 0.99  # the negative side really is negative
    far = (truth > 0.3) & res.observed
    assert far.sum() > 100 and np.all(np.abs(res.sdf_m[far] - TAU) < 1e-4)  # free, truncated
    # far behind a wall nobody has seen: unobserved
    deep = np.array([[1.5, 1.2, -0.6], [-0.6, 1.2, 1.0]], np.float32)
    assert not room.sdf(deep).observed.any()


def test_colour_near_the_walls_is_the_rendered_colour(room: Mapper) -> None:
    rng = np.random.default_rng(1)
    p = rng.uniform(ROOM_MIN, ROOM_MAX, (20000, 3))
    p[:, 2] = ROOM_MIN[2] + 0.005  # on the floor
    res = room.sdf(p.astype(np.float32), with_color=True)
    want = wall_color(p)
    ok = res.observed
    assert ok.mean() > 0.5  # the cameras see part of the floor
    err = np.abs(res.color[ok].astype(float) - want[ok])
    assert np.median(err) < 3 and np.quantile(err, 0.95) < 8  # of 255 (measured 0.3, 1.7)


def test_prior_first_mesh_lies_on_the_walls(room: Mapper) -> None:
    mesh = room.mesh(0.03)
    assert len(mesh.faces) > 2000
    dist = np.abs(room_sdf(mesh.vertices_W.astype(np.float64)))
    assert np.median(dist) < 0.003 and np.quantile(dist, 0.95) < 0.012  # measured 0.7, 5.3 mm
    assert np.mean(dist > 0.05) < 1e-3  # no phantom surface behind the walls
    assert room.mesh_cache.last_stats.candidate_blocks > 0


def test_newton_step_puts_vertices_on_the_zero_set_of_prior_plus_network() -> None:
    """A constant residual -0.3 moves the zero set 3 cm (projective) into the free side; the
    vertices follow it (without the step they would stay on the prior's zero set)."""
    mapper = make_mapper()
    for kf in render_keyframes(12, 96, 72):
        mapper.add_keyframe(kf)
    ids = mapper.bank.alive_ids()
    mapper.bank.params["b2"][ids, 3] = -0.3
    mapper.bank.iterations[ids] = 1  # as after a step (a field that never trained is skipped)
    mesh = mapper.mesh(0.03)
    off = np.abs(mapper.sdf(mesh.vertices_W).sdf_m)
    assert np.median(off) < 0.003 and np.quantile(off, 0.95) < 0.012  # measured 0.9, 5.7 mm
    assert np.median(room_sdf(mesh.vertices_W.astype(np.float64))) > 0.015


def test_torch_and_kernel_paths_agree_with_the_prior(room: Mapper) -> None:
    pytest.importorskip("numba")
    from ngm_service.map import cpu_kernels

    assert cpu_kernels.prepare() is not None
    rng = np.random.default_rng(2)
    p = torch.from_numpy(rng.uniform(ROOM_MIN - 0.5, ROOM_MAX + 0.5, (3000, 3)).astype(np.float32))
    cfg = room.query_cfg
    ref = blend(
        room.bank,
        FieldIndex(room.bank, kernels=False),
        p,
        cfg.model_copy(update={"cpu_kernels": False}),
        True,
    )
    got = blend(room.bank, FieldIndex(room.bank), p, cfg, True)
    assert torch.equal(got.observed, ref.observed)
    torch.testing.assert_close(got.s, ref.s, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(got.rgb, ref.rgb, atol=2e-5, rtol=1e-4)
    prior_ref = blend(
        room.bank,
        FieldIndex(room.bank, kernels=False),
        p,
        cfg.model_copy(update={"cpu_kernels": False}),
        prior_only=True,
    )
    prior_got = blend(room.bank, FieldIndex(room.bank), p, cfg, prior_only=True)
    torch.testing.assert_close(prior_got.s, prior_ref.s, atol=2e-5, rtol=1e-4)


def test_mesh_cells_near_the_prior_surface_keep_every_triangle(room: Mapper) -> None:
    """The prior is evaluated only at the corners of the cells marked near its surface: equal
    values there, NaN elsewhere, a fraction of the lattice, and the same triangles as whole
    blocks (the kernel's cells, the numpy path's whole blocks)."""
    pytest.importorskip("numba")
    from ngm_service.map import cpu_kernels
    from ngm_service.queries import mesh_blocks as mb
    from ngm_service.queries import mesh_prior
    from ngm_service.queries.mesh_weld import march

    assert cpu_kernels.prepare() is not None
    bank, cfg = room.bank, room.query_cfg
    grid = mb.make_grid(0.03, cfg.mesh_block_cells, 1, bank.truncation_m)
    ids = bank.alive_ids().cpu()
    blocks, masks, sub = mesh_prior.prior_surface_blocks(bank, grid, ids, None)
    assert masks is not None and sub == mesh_prior.CELL_VOXELS and len(masks) == len(blocks)
    assert masks.reshape(len(blocks), -1).any(1).all() and masks.mean() < 0.5
    whole = mesh_prior._near_blocks(bank, grid, ids.long())
    assert {tuple(b) for b in blocks} >= {tuple(b) for b in whole}  # reach >= one spacing
    index = FieldIndex(bank, ids)
    full = mesh_prior.prior_block_volumes(bank, index, cfg, grid, blocks)
    part = mesh_prior.prior_block_volumes(bank, index, cfg, grid, blocks, masks, sub)
    done = np.isfinite(part)
    assert np.array_equal(part[done], full[done]) and done.mean() < 0.5
    faces_full = sum(len(march(v, b, grid).faces) for v, b in zip(full, blocks, strict=True))
    faces_part = sum(len(march(v, b, grid).faces) for v, b in zip(part, blocks, strict=True))
    # measured: a quarter of the cells and lattice points, all 100,155 triangles
    assert faces_full > 2000 and faces_part >= 0.995 * faces_full


def _wall_error(mapper: Mapper) -> float:
    """90th percentile distance of the mesh from the walls, metres."""
    mesh = mapper.mesh(0.03)
    return float(np.quantile(np.abs(room_sdf(mesh.vertices_W.astype(np.float64))), 0.9))


def test_a_graph_update_refuses_the_fields_it_made_stale() -> None:
    """Keyframes ingested with every other pose 6 cm off (drift), then a graph update restating
    the true poses: the fields whose priors mixed both are stale; once fused again the mesh is
    as close to the walls as a map built at the true poses."""
    kfs = render_keyframes(12, 96, 72)
    off = np.eye(4)
    off[:3, 3] = [0.06, 0.0, 0.0]
    mapper = make_mapper()
    for kf in kfs:
        T = off @ kf.T_W_C if kf.keyframe_id % 2 else kf.T_W_C
        mapper.add_keyframe(
            type(kf)(kf.keyframe_id, kf.timestamp_s, kf.rgb, kf.depth_m, kf.intrinsics, T)
        )
    truth = {kf.keyframe_id: kf.T_W_C for kf in kfs}
    mapper.apply_graph_update(GraphUpdate(1, truth, ()))
    assert mapper.prior_stale > 0
    moved_error = _wall_error(mapper)
    while mapper.maintain_prior(4):
        pass
    assert mapper.prior_stale == 0
    reference = make_mapper()
    for kf in kfs:
        reference.add_keyframe(kf)
    refused, ref = _wall_error(mapper), _wall_error(reference)
    # measured: moved 10.8 mm (the ghost of the 6 cm offset), re-fused 4.0, reference 3.9
    assert moved_error > 2 * ref
    assert refused < 1.2 * ref + 0.001
