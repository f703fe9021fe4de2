"""The explicit TSDF prior: grid sampling, fusion (numba against the torch reference), staleness
after graph updates, state round trip and the bank's prior + residual outputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ngm_service.core.errors import IncompatibleState
from ngm_service.core.types import Intrinsics
from ngm_service.map import prior_fusion
from ngm_service.map.config import EncodingConfig, MapConfig, PriorConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.map.prior import TSDF_SCALE, FieldPrior, grid_points
from ngm_service.map.prior_upkeep import rim_motion_m, stale_slots

TAU = 0.1


def prior(voxel: float = 0.25, color: bool = True, slots: int = 2) -> FieldPrior:
    p = FieldPrior(PriorConfig(enabled=True, voxel_size_m=voxel, color=color), 1.0)
    p.grow(slots)
    return p


def grids(p: FieldPrior):
    """Dense copies of every slot's grids."""
    return p.dense(torch.arange(p.capacity))


def test_grid_points_never_coarser_than_the_voxel() -> None:
    assert grid_points(1.0, 0.25) == 9
    assert grid_points(1.0, 0.032) == 64  # spacing 2 / 63 = 3.17 cm
    p = prior(0.032)
    assert p.spacing_m <= 0.032


def test_sample_is_exact_for_a_linear_field_and_zero_outside_the_cube() -> None:
    p = prior()
    n = p.n
    i, j, k = np.meshgrid(*[np.arange(n)] * 3, indexing="ij")
    s = (0.1 * i - 0.05 * j + 0.02 * k - 0.3).reshape(-1)  # within [-1, 1]
    p.store_dense([1], torch.from_numpy(np.round(s * TSDF_SCALE).astype(np.int16))[None], 3)
    u = torch.rand(500, 3, generator=torch.Generator().manual_seed(0))
    g = u.double() * (n - 1)
    want = 0.1 * g[:, 0] - 0.05 * g[:, 1] + 0.02 * g[:, 2] - 0.3
    got, _rgb, cov = p.sample(torch.ones(500, dtype=torch.long), u)
    torch.testing.assert_close(got.double(), want, atol=1e-4, rtol=0)
    torch.testing.assert_close(cov, torch.ones(500))
    outside = torch.tensor([[-0.01, 0.5, 0.5], [0.5, 1.02, 0.5]])
    s_out, _, cov_out = p.sample(torch.ones(2, dtype=torch.long), outside)
    assert torch.all(cov_out == 0) and torch.all(s_out == 1.0)
    # slot 0 was never observed: no coverage anywhere
    assert torch.all(p.sample(torch.zeros(500, dtype=torch.long), u)[2] == 0)


def test_sample_renormalises_over_the_observed_corners() -> None:
    p = prior()
    weight = torch.zeros(1, p.n**3, dtype=torch.uint8)
    weight[0, 0] = 1  # only grid point (0, 0, 0) observed
    p.store_dense([0], int(0.5 * TSDF_SCALE), weight)
    u = torch.tensor([[0.25, 0.5, 0.0]]) / (p.n - 1)  # in the first cell
    s, _, cov = p.sample(torch.zeros(1, dtype=torch.long), u)
    assert cov.item() == pytest.approx(0.75 * 0.5 * 1.0)
    assert s.item() == pytest.approx(0.5, abs=1e-4)


@pytest.mark.parametrize("color", [True, False])
def test_kernel_sample_equals_the_torch_reference(color: bool) -> None:
    """The numba read (no autograd, CPU) and the torch ops agree, with and without colour, at
    observed, partly observed and uncovered points and outside the cube; a point that needs
    a gradient takes the torch path."""
    from ngm_service.map import cpu_kernels

    if cpu_kernels.prepare() is None:
        pytest.skip("numba kernels unavailable")
    p = prior(0.1, color, 4)
    g = torch.Generator().manual_seed(1)
    shape = (4, p.n**3)
    tsdf = torch.randint(-32767, 32768, shape, generator=g).to(torch.int16)
    tsdf[1, p.n**3 // 3 :] = TSDF_SCALE  # free space: bricks that hold only counts
    weight = torch.randint(0, 3, shape, generator=g).to(torch.uint8)
    weight[3] = 0  # a slot never observed
    weight[2, : p.n**3 // 2] = 0
    rgb = torch.randint(0, 256, (*shape, 3), generator=g).to(torch.uint8) if color else None
    cw = torch.randint(0, 2, shape, generator=g).to(torch.uint8) if color else None
    if color:
        cw[1, p.n**3 // 3 :] = 0
    p.store_dense(torch.arange(4), tsdf, weight, rgb, cw)
    assert p.bricks.free.used() > 0 and p.bricks.surface.used() > 0
    field = torch.randint(0, 4, (5000,), generator=g)
    u = torch.rand(5000, 3, generator=g) * 1.2 - 0.1  # some outside the cube
    for with_color in (True, False):
        fast = cpu_kernels.prior_sample(p, field, u, with_color)
        assert fast is not None
        want = p.sample_torch(field, u, with_color)
        for a, b in zip(fast, want, strict=True):
            torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    leaf = u.clone().requires_grad_()
    s, _, _ = p.sample(field, leaf)
    s.sum().backward()
    assert leaf.grad is not None and leaf.grad.abs().sum() > 0
    assert cpu_kernels.prior_sample(p, field, leaf) is None
    assert cpu_kernels.prior_sample(p, torch.full((3,), 4), u[:3]) is None, "slot out of range"


def wall_keyframe(z_wall: float = 1.5, width: int = 48, height: int = 40):
    """A camera at the origin looking along +z at a wall at z = ``z_wall`` (colour by column)."""
    k = Intrinsics(30.0, 30.0, (width - 1) / 2, (height - 1) / 2, width, height)
    depth = np.full((height, width), z_wall, np.float32)
    depth[:5, :8] = 0.0  # missing depth
    rgb = np.zeros((height, width, 3), np.uint8)
    rgb[..., 0] = np.arange(width)[None, :] * 5
    rgb[..., 1] = 200
    return np.eye(4), k, depth, rgb


def test_fusion_of_a_wall_gives_its_signed_distance() -> None:
    """A field centred on the wall: s = (z_wall - z) / tau in the band, 1 in front, unobserved
    behind; colour near the surface only."""
    p = prior(voxel=0.05)
    T_W_C, k, depth, rgb = wall_keyframe()
    T_W_F = torch.eye(4)[None].clone()
    T_W_F[0, :3, 3] = torch.tensor([0.0, 0.0, 1.5])
    hits = prior_fusion.fuse_keyframe(
        p, torch.tensor([0]), T_W_F, T_W_C, k, depth, rgb, TAU, (0.05, 10.0), 7
    )
    assert hits > 0 and 7 in p.contributors[0]
    z = torch.linspace(1.2, 1.58, 40)
    p_F = torch.stack([torch.zeros(40), torch.zeros(40), z - 1.5], 1)
    s, col, cov = p.sample(torch.zeros(40, dtype=torch.long), p_F / 2 + 0.5)
    want = torch.clamp((1.5 - z) / TAU, max=1.0)
    seen = cov > 0.99
    assert seen[z < 1.55].all() and not seen[z > 1.57].any()  # behind by > tau: unseen
    torch.testing.assert_close(s[seen], want[seen], atol=0.02, rtol=0)
    near = seen & (z > 1.45)
    assert torch.allclose(col[near, 1], torch.full_like(col[near, 1], 200 / 255), atol=2e-3)


@pytest.mark.parametrize("color", [True, False])
def test_numba_fusion_equals_the_torch_reference(color: bool) -> None:
    pytest.importorskip("numba")
    rng = np.random.default_rng(3)
    T_W_C, k, _depth, rgb = wall_keyframe()
    depth = rng.uniform(0.5, 3.0, (k.height, k.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    ids = torch.tensor([0, 2])
    T_W_F = torch.eye(4).repeat(2, 1, 1)
    T_W_F[:, :3, 3] = torch.tensor([[0.2, 0.0, 1.0], [-0.5, 0.3, 2.0]])
    a, b = prior(0.1, color, 3), prior(0.1, color, 3)
    for _ in range(3):  # running averages over several observations
        T_C_F = prior_fusion.invert_se3_np(T_W_C)[None] @ T_W_F.double().numpy()
        ha, _changed = prior_fusion._fuse_numba(a, ids, T_C_F, k, depth, rgb, TAU, (0.05, 10.0))
        hb = prior_fusion.fuse_torch(b, ids, T_C_F, k, depth, rgb, TAU, (0.05, 10.0))
        np.testing.assert_array_equal(ha, hb)
        depth = depth * 1.01
    ga, gb = grids(a), grids(b)
    assert torch.equal(ga.weight, gb.weight)
    assert (ga.tsdf.int() - gb.tsdf.int()).abs().max() <= 1
    if color:
        assert torch.equal(ga.color_weight, gb.color_weight)
        assert (ga.rgb.int() - gb.rgb.int()).abs().max() <= 1
    assert a.bricks.free.used() > 0, "free space is kept as counts only"


def test_repair_keyframe_by_keyframe_equals_field_by_field() -> None:
    """``refuse_slots`` reads each view once for all the slots it fed; the grids are those
    of fusing every slot again on its own, and every slot keeps its contributors."""
    from ngm_service.map.prior_upkeep import StoredView, refuse_slot, refuse_slots

    T_W_C, k, depth, rgb = wall_keyframe()
    T_W_F = torch.eye(4).repeat(3, 1, 1)
    T_W_F[:, :3, 3] = torch.tensor([[0.0, 0.0, 1.5], [0.4, 0.0, 1.4], [-0.3, 0.2, 1.6]])
    views = {}
    for kid in range(3):  # three views from slightly different places
        T = T_W_C.copy()
        T[0, 3] = 0.05 * kid
        views[kid] = StoredView(T, k, depth, rgb)
    fed = {0: [0, 1, 2], 1: [0, 2], 2: [1, 2]}  # keyframe -> slots it was fused into
    a, b = prior(0.1, True, 3), prior(0.1, True, 3)
    for p in (a, b):
        for kid, slots in fed.items():
            idx = torch.tensor(slots)
            prior_fusion.fuse_keyframe(
                p, idx, T_W_F[idx], views[kid].T_W_C, k, depth, rgb, TAU, (0.05, 10.0), kid
            )
    together = refuse_slots(a, [0, 1, 2], T_W_F, views.get, TAU, (0.05, 10.0))
    one_by_one = sum(refuse_slot(b, s, T_W_F, views.get, TAU, (0.05, 10.0)) for s in range(3))
    assert together == one_by_one == 7
    for name, x, y in zip(grids(a)._fields, grids(a), grids(b), strict=True):
        assert torch.equal(x, y), name
    assert {s: sorted(c) for s, c in a.contributors.items()} == {0: [0, 1], 1: [0, 2], 2: [0, 1, 2]}


def test_fusion_reports_boxes_around_every_value_it_changed() -> None:
    """The changed blocks of the numba kernel, as world boxes, hold every grid point whose
    s, observed flag or colour changed, and not much more (the mesh marches only there)."""
    pytest.importorskip("numba")
    T_W_C, k, depth, rgb = wall_keyframe()
    p = prior(0.05, True, 2)
    ids = torch.tensor([0, 1])
    T_W_F = torch.eye(4).repeat(2, 1, 1)
    T_W_F[:, :3, 3] = torch.tensor([[0.0, 0.0, 1.5], [0.6, 0.0, 1.2]])
    prior_fusion.fuse_keyframe(p, ids, T_W_F, T_W_C, k, depth, rgb, TAU, (0.05, 10.0))
    before = grids(p)
    boxes: list[np.ndarray] = []
    nearer = depth.copy()
    nearer[:, : k.width // 3] -= 0.04  # a third of the wall seen 4 cm nearer
    prior_fusion.fuse_keyframe(p, ids, T_W_F, T_W_C, k, nearer, rgb, TAU, (0.05, 10.0), 1, boxes)
    after = grids(p)
    changed = (after.tsdf != before.tsdf) | (after.weight != before.weight) & (before.weight == 0)
    changed |= (after.rgb != before.rgb).any(-1)
    grid = prior_fusion.grid_points_F(p).double()  # [n^3, 3] field frame
    box = np.concatenate(boxes)
    assert len(box) > 0
    for slot in range(2):
        pts = (grid[changed[slot]] + T_W_F[slot, :3, 3].double()).numpy()
        assert len(pts) > 0
        inside = (pts[:, None] >= box[None, :, 0] - 1e-6) & (pts[:, None] <= box[None, :, 1] + 1e-6)
        assert inside.all(-1).any(1).all(), f"slot {slot}: a changed point outside every box"
    volume = np.prod(box[:, 1] - box[:, 0], axis=1).sum()
    assert volume < 0.5 * 2 * 8.0, "only the blocks that changed, not the whole cubes"


def test_fields_in_view_keeps_what_the_frustum_meets() -> None:
    _, k, _, _ = wall_keyframe()
    centers = np.array([[0, 0, 2.0], [0, 0, -3.0], [10.0, 0, 1.0], [0, 0, 30.0], [1.5, 0, 1.0]])
    seen = prior_fusion.fields_in_view(centers, np.eye(4), k, 1.0, far_m=5.0)
    np.testing.assert_array_equal(seen, [True, False, False, False, True])


def test_rim_motion_of_known_moves() -> None:
    T = np.eye(4)
    shifted = T.copy()
    shifted[:3, 3] = [0.03, 0.0, 0.04]
    assert rim_motion_m(T, shifted, 1.0) == pytest.approx(0.05)
    c, s = np.cos(0.01), np.sin(0.01)
    turned = T.copy()
    turned[:2, :2] = [[c, -s], [s, c]]
    assert rim_motion_m(T, turned, 1.0) == pytest.approx(0.01, rel=1e-3)


def test_a_contributor_that_moved_relative_to_the_field_makes_it_stale() -> None:
    p = prior()
    T_W_F = torch.eye(4).repeat(2, 1, 1)
    p.note_contributor(0, 5, np.eye(4))
    p.note_contributor(1, 6, np.eye(4))
    moved = np.eye(4)
    moved[0, 3] = 0.05
    assert stale_slots(p, T_W_F, {5: np.eye(4), 6: np.eye(4)}, 0.01) == []
    assert stale_slots(p, T_W_F, {5: moved, 6: np.eye(4)}, 0.01) == [0]
    # the field moving with its contributor (both by the same rigid motion) is consistent
    T_W_F[0] = torch.from_numpy(moved).float()
    assert stale_slots(p, T_W_F, {5: moved, 6: np.eye(4)}, 0.01) == []
    assert p.forget_keyframe(6) == [1] and 6 not in p.contributors[1]


def bank(prior_on: bool = True, voxel: float = 0.25) -> FieldBank:
    cfg = MapConfig(
        initial_capacity=2,
        encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off"),
        prior=PriorConfig(enabled=prior_on, voxel_size_m=voxel),
    )
    return FieldBank(cfg, "cpu", seed=0)


def test_bank_outputs_are_prior_plus_a_residual_that_starts_at_zero() -> None:
    b = bank()
    ids = b.add_fields(torch.zeros(3, 3), [0, 0, 0])  # grows past the initial capacity
    assert b.prior.capacity == b.capacity >= 3
    assert torch.all(b.params["w2"][ids] == 0) and torch.all(b.params["b2"][ids] == 0)
    b.prior.store_dense(ids, int(0.25 * TSDF_SCALE), 1)
    p_W = torch.rand(3, 10, 3) - 0.5
    out, cov = b.forward(ids, p_W, with_coverage=True)
    torch.testing.assert_close(out[..., 3], torch.full((3, 10), 0.25), atol=1e-4, rtol=0)
    torch.testing.assert_close(cov, torch.ones(3, 10))
    b.params["b2"][ids, 3] = 0.1  # a residual adds to the prior
    out2 = b.forward(ids, p_W)
    torch.testing.assert_close(out2[..., 3], out[..., 3] + 0.1)


def test_bank_state_round_trip_and_mismatch() -> None:
    b = bank()
    ids = b.add_fields(torch.zeros(1, 3), [0])
    b.prior.store_dense(ids, 100, 2)
    b.prior.note_contributor(int(ids[0]), 9, np.eye(4))
    state = b.state_dict()
    c = bank()
    c.load_state_dict(state)
    for x, y in zip(grids(c.prior), grids(b.prior), strict=True):
        assert torch.equal(x, y)
    assert list(c.prior.contributors[int(ids[0])]) == [9]
    with pytest.raises(IncompatibleState, match=r"prior\.enabled"):
        bank(prior_on=False).load_state_dict(state)
    with pytest.raises(IncompatibleState, match="points per axis"):
        bank(voxel=0.5).load_state_dict(state)
    with pytest.raises(IncompatibleState, match=r"prior\.enabled"):
        bank().load_state_dict(bank(prior_on=False).state_dict())
