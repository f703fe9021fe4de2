"""The prior's sparse bricks: lossless against dense grids, memory only where observed, rows
reused, saved and restored (also from the dense grids of older states), and fusion that
promotes free space to a surface brick equal to the torch reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ngm_service.map import prior_fusion
from ngm_service.map.config import PriorConfig
from ngm_service.map.prior import TSDF_SCALE, UNOBSERVED, FieldPrior
from ngm_service.map.prior_bricks import BRICK_CELLS, NO_BRICK

TAU = 0.1


def prior(voxel: float, slots: int, color: bool = True) -> FieldPrior:
    p = FieldPrior(PriorConfig(enabled=True, voxel_size_m=voxel, color=color), 1.0)
    p.grow(slots)
    return p


def scene_grids(p: FieldPrior, seed: int = 0):
    """Dense grids of 3 slots: a wall with free space before it and nothing behind (slot 0),
    free space only (slot 1), never observed (slot 2)."""
    n, g = p.n, torch.Generator().manual_seed(seed)
    x = torch.arange(n**3) // (n * n)  # x-major: x is the slowest axis
    s = ((n // 2 - x).float() * 0.3).clamp(max=1.0)
    tsdf = (s * TSDF_SCALE).round().to(torch.int16).repeat(3, 1)
    weight = torch.randint(1, 5, (3, n**3), generator=g).to(torch.uint8)
    weight[0, s < -1] = 0
    weight[0, x < 3] = 0  # out of view
    tsdf[1] = int(TSDF_SCALE)
    weight[2] = 0
    rgb = torch.randint(0, 256, (3, n**3, 3), generator=g).to(torch.uint8)
    cw = ((s.abs() < 1) & (weight[0] > 0)).to(torch.uint8).repeat(3, 1)
    cw[1:] = 0
    return tsdf, weight, rgb, cw


@pytest.mark.parametrize("voxel", [0.05, 0.07])  # n = 41 and 30: partial bricks at the end
def test_bricks_give_back_the_dense_grids(voxel: float) -> None:
    p = prior(voxel, 3)
    tsdf, weight, rgb, cw = scene_grids(p)
    p.store_dense(torch.arange(3), tsdf, weight, rgb, cw)
    got = p.dense(torch.arange(3))
    torch.testing.assert_close(got.weight, weight)
    torch.testing.assert_close(got.tsdf, torch.where(weight > 0, tsdf, UNOBSERVED).short())
    assert torch.equal(got.color_weight, cw)
    assert torch.equal(got.rgb[cw > 0], rgb[cw > 0])
    table = p.bricks.table
    assert (table[2] == NO_BRICK).all(), "a slot never observed holds no brick"
    assert (table[1] <= -2).all(), "free space keeps its counts only"
    assert (table[0] >= 0).any() and (table[0] <= -2).any() and (table[0] == NO_BRICK).any()


def test_memory_follows_what_was_observed() -> None:
    """A wall seen from the front: the bricks hold a small part of what dense grids did."""
    from tests.map.test_prior import wall_keyframe

    p = prior(0.032, 2)
    T_W_C, k, depth, rgb = wall_keyframe(width=160, height=120)
    k = type(k)(100.0, 100.0, 79.5, 59.5, 160, 120)
    T_W_F = torch.eye(4).repeat(2, 1, 1)
    T_W_F[:, :3, 3] = torch.tensor([[0.0, 0.0, 1.5], [0.3, 0.0, 1.2]])
    prior_fusion.fuse_keyframe(p, torch.arange(2), T_W_F, T_W_C, k, depth, rgb, TAU, (0.05, 9.0))
    dense_bytes = 2 * p.n**3 * 7
    assert p.bricks.surface.used() > 0 and p.bricks.free.used() > 0
    assert p.memory_bytes() < 0.35 * dense_bytes


def test_rows_of_cleared_slots_are_reused() -> None:
    p = prior(0.05, 3)
    grids = scene_grids(p)
    p.store_dense(torch.arange(3), *grids)
    used, capacity = p.bricks.surface.used(), p.bricks.surface.capacity
    for _ in range(3):
        p.clear(torch.arange(3))
        assert p.bricks.surface.used() == 0 and p.bricks.free.used() == 0
        p.store_dense(torch.arange(3), *grids)
    assert p.bricks.surface.used() == used and p.bricks.surface.capacity == capacity


def test_state_round_trip_and_the_dense_states_of_before() -> None:
    p = prior(0.05, 3)
    tsdf, weight, rgb, cw = scene_grids(p)
    p.store_dense(torch.arange(3), tsdf, weight, rgb, cw)
    p.note_contributor(0, 4, np.eye(4))
    want = p.dense(torch.arange(3))
    q = prior(0.05, 1)
    q.load_state_dict(p.state_dict())
    assert q.capacity == 3 and list(q.contributors[0]) == [4]
    for a, b in zip(q.dense(torch.arange(3)), want, strict=True):
        assert torch.equal(a, b)
    legacy = {  # as FieldPrior.state_dict wrote it before the bricks
        "n": p.n, "color": True, "tsdf": tsdf, "weight": weight, "rgb": rgb,
        "color_weight": cw, "contributors": {},
    }  # fmt: skip
    r = prior(0.05, 1)
    r.load_state_dict(legacy)
    for a, b in zip(r.dense(torch.arange(3)), want, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("color", [True, False])
def test_free_space_that_sees_a_surface_later_fuses_as_the_reference(color: bool) -> None:
    """A wall at 2.5 m, then one at 1.4 m: bricks that held free space only now hold the new
    surface; the kernel's two passes equal the torch reference on dense grids."""
    pytest.importorskip("numba")
    from tests.map.test_prior import wall_keyframe

    a, b = prior(0.05, 2, color), prior(0.05, 2, color)
    T_W_F = torch.eye(4).repeat(2, 1, 1)
    T_W_F[:, :3, 3] = torch.tensor([[0.0, 0.0, 1.8], [0.5, 0.2, 1.5]])
    free_before = None
    for z_wall in (2.5, 2.5, 1.4, 1.4):
        T_W_C, k, depth, rgb = wall_keyframe(z_wall)
        T_C_F = prior_fusion.invert_se3_np(T_W_C)[None] @ T_W_F.double().numpy()
        ids = torch.arange(2)
        ha, _ = prior_fusion._fuse_numba(a, ids, T_C_F, k, depth, rgb, TAU, (0.05, 10.0))
        hb = prior_fusion.fuse_torch(b, ids, T_C_F, k, depth, rgb, TAU, (0.05, 10.0))
        np.testing.assert_array_equal(ha, hb)
        if free_before is None:
            free_before = (a.bricks.table <= -2).clone()
    promoted = free_before & (a.bricks.table >= 0)
    assert promoted.any(), "free bricks became surface bricks"
    for name, x, y in zip(a.dense(ids)._fields, a.dense(ids), b.dense(ids), strict=True):
        assert x.numel() == 0 or (x.int() - y.int()).abs().max() <= 1, name
    assert a.bricks.surface.used() * BRICK_CELLS < 2 * a.n**3


def test_reads_of_a_prior_with_nothing_fused_yet() -> None:
    """Before the first keyframe the pools are empty: the torch read (training's warm-up,
    with a gradient) answers "no data" with and without colour."""
    for color in (True, False):
        p = prior(0.1, 2, color)
        u = torch.rand(50, 3, requires_grad=True)
        s, rgb, cov = p.sample(torch.zeros(50, dtype=torch.long), u)
        assert torch.all(cov == 0) and torch.all(s == 1.0) and rgb.shape == (50, 3)
