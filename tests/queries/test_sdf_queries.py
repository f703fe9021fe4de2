"""Blended SDF queries: brute-force reference, outside behaviour, chunking, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from qstandin import AnalyticBank, grid_centers

from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries import sdf
from ngm_service.queries.blend import SKIP_WEIGHT
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.sdf import query_sdf, sdf_gradient

CFG = QueryConfig()


def _reference(bank, p_W: np.ndarray, cfg: QueryConfig, with_color: bool = True):
    """Per-point loop: k nearest centres, softmax(-xi d), weights < 1e-3 dropped, renormalised."""
    ids = bank.alive_ids().numpy()
    centers = bank.centers_W()[ids].double().numpy()
    s_out, rgb_out, obs = [], [], []
    for p in p_W:
        d = np.linalg.norm(centers - p, axis=1)
        order = np.argsort(d, kind="stable")[: cfg.knn]
        if d[order[0]] >= bank.radius_m:
            s_out.append(1.0)
            rgb_out.append(np.ones(3))
            obs.append(False)
            continue
        w = np.exp(-cfg.distance_factor * (d[order] - d[order[0]]))
        w /= w.sum()
        w[w < SKIP_WEIGHT] = 0.0
        w /= w.sum()
        f = torch.as_tensor(ids[order])
        pts = torch.as_tensor(p, dtype=torch.float32).expand(len(order), 1, 3).contiguous()
        vals = bank.infer(f, pts)[:, 0].double().numpy()
        blended = (w[:, None] * vals).sum(0)
        s_out.append(blended[3])
        rgb_out.append(blended[:3])
        obs.append(True)
    return np.array(s_out), np.array(rgb_out), np.array(obs)


@pytest.fixture
def analytic_bank():
    centers = grid_centers((-1, -1, -1), (1, 1, 1), 1.0) + 0.05
    bias = np.linspace(-0.3, 0.3, len(centers))
    return AnalyticBank(centers, sphere=((0.1, 0.0, 0.0), 0.7), bias=bias)


def test_blend_matches_brute_force_on_analytic_bank(analytic_bank):
    rng = np.random.default_rng(1)
    p = rng.uniform(-2.3, 2.3, (400, 3)).astype(np.float32)
    res = query_sdf(analytic_bank, FieldIndex(analytic_bank), p, CFG, with_color=True)
    s_ref, rgb_ref, obs_ref = _reference(analytic_bank, p, CFG)
    np.testing.assert_array_equal(res.observed, obs_ref)
    np.testing.assert_allclose(res.sdf_m, s_ref * analytic_bank.truncation_m, atol=1e-5)
    ref_u8 = (np.clip(rgb_ref, 0, 1) * 255 + 0.5).astype(np.uint8)
    assert np.abs(res.color.astype(int) - ref_u8.astype(int)).max() <= 1


def test_blend_matches_brute_force_on_real_bank():
    fb = pytest.importorskip("ngm_service.map.field_bank")
    from ngm_service.map.config import EncodingConfig, MapConfig

    cfg = MapConfig(encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off"))
    bank = fb.FieldBank(cfg, "cpu", seed=3)
    rng = np.random.default_rng(2)
    bank.add_fields(torch.as_tensor(rng.uniform(0, 3, (7, 3)), dtype=torch.float32), [0] * 7)
    with torch.no_grad():  # make the outputs differ visibly between fields
        bank.params["b2"][:7] += torch.randn(7, 4, generator=torch.Generator().manual_seed(0))
    p = rng.uniform(-0.8, 3.8, (300, 3)).astype(np.float32)
    res = query_sdf(bank, FieldIndex(bank), p, CFG, with_color=True)
    s_ref, _rgb, obs_ref = _reference(bank, p, CFG)
    np.testing.assert_array_equal(res.observed, obs_ref)
    np.testing.assert_allclose(res.sdf_m, s_ref * bank.truncation_m, atol=1e-5)


def test_outside_every_field_is_free_and_unobserved(analytic_bank):
    p = np.array([[10.0, 0, 0], [0, -9, 0], [3.2, 3.2, 3.2]], np.float32)
    res = query_sdf(
        analytic_bank, FieldIndex(analytic_bank), p, CFG, with_grad=True, with_color=True
    )
    assert not res.observed.any()
    np.testing.assert_allclose(res.sdf_m, analytic_bank.truncation_m)
    assert (res.color == 255).all()
    assert (res.grad == 0).all()


def test_empty_bank_and_empty_query(analytic_bank):
    bank = AnalyticBank(np.zeros((0, 3)), sphere=((0, 0, 0), 1.0))
    res = query_sdf(bank, FieldIndex(bank), np.zeros((5, 3), np.float32), CFG, with_color=True)
    assert not res.observed.any() and res.color.shape == (5, 3)
    res = query_sdf(
        analytic_bank,
        FieldIndex(analytic_bank),
        np.zeros((0, 3)),
        CFG,
        with_grad=True,
        with_color=True,
    )
    assert res.sdf_m.shape == (0,) and res.grad.shape == (0, 3) and res.color.shape == (0, 3)


def test_chunking_gives_identical_answers(analytic_bank):
    p = np.random.default_rng(3).uniform(-2, 2, (5000, 3)).astype(np.float32)
    index = FieldIndex(analytic_bank)
    whole = query_sdf(analytic_bank, index, p, CFG, with_color=True)
    small = CFG.model_copy(update={"chunk_points": 1024, "infer_batch_points": 256})
    chunked = query_sdf(analytic_bank, index, p, small, with_color=True)
    np.testing.assert_array_equal(whole.observed, chunked.observed)
    np.testing.assert_allclose(whole.sdf_m, chunked.sdf_m, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(whole.color, chunked.color)


@pytest.mark.parametrize("mode", ["autograd", "fd"])
def test_gradient_is_the_surface_normal(mode):
    centers = grid_centers((-1, -1, -1), (1, 1, 1), 1.0)
    bank = AnalyticBank(centers, sphere=((0.1, 0.0, 0.0), 0.7))
    rng = np.random.default_rng(4)
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = (np.array([0.1, 0, 0]) + n * (0.7 + rng.uniform(-0.05, 0.05, (200, 1)))).astype(np.float32)
    cfg = CFG.model_copy(update={"gradient_mode": mode, "gradient_eps_m": 0.002})
    res = query_sdf(bank, FieldIndex(bank), p, cfg, with_grad=True)
    g = res.grad / np.linalg.norm(res.grad, axis=1, keepdims=True)
    assert np.median((g * n).sum(1)) > 0.999
    np.testing.assert_allclose(np.linalg.norm(res.grad, axis=1), 1.0, atol=0.02)


class HostOnlyBank(AnalyticBank):
    """Evaluates its fields off torch, as a host kernel would: no gradient in positions."""

    def forward(self, field_ids, p_W, params=None):
        return super().forward(field_ids, torch.from_numpy(p_W.numpy()))


def _sphere_normals(n: int = 200):
    rng = np.random.default_rng(4)
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    p = np.array([0.1, 0, 0]) + normal * (0.7 + rng.uniform(-0.05, 0.05, (n, 1)))
    return p.astype(np.float32), normal


@pytest.mark.parametrize("entry", ["query_sdf", "sdf_gradient"])
def test_auto_gradient_falls_back_to_differences_where_autograd_cannot(entry):
    """``auto``: a bank not differentiable in positions gets central differences (and keeps
    them); ``autograd`` asked of such a bank is an error, by either entry point."""
    centers = grid_centers((-1, -1, -1), (1, 1, 1), 1.0)
    p, normal = _sphere_normals()

    def gradient(bank, mode: str) -> np.ndarray:
        cfg = CFG.model_copy(update={"gradient_mode": mode, "gradient_eps_m": 0.002})
        if entry == "query_sdf":
            return query_sdf(bank, FieldIndex(bank), p, cfg, with_grad=True).grad
        return sdf_gradient(bank, FieldIndex(bank), torch.from_numpy(p), cfg).numpy()

    bank = HostOnlyBank(centers, sphere=((0.1, 0.0, 0.0), 0.7))
    g = gradient(bank, "auto")
    g = g / np.linalg.norm(g, axis=1, keepdims=True)
    assert np.median((g * normal).sum(1)) > 0.999
    assert sdf._NO_POSITION_GRAD.get(bank, False)
    with pytest.raises(RuntimeError, match="requires grad"):
        gradient(HostOnlyBank(centers, sphere=((0.1, 0.0, 0.0), 0.7)), "autograd")


def test_index_rebuilds_only_when_version_changes(analytic_bank):
    index = FieldIndex(analytic_bank)
    p = np.zeros((3, 3), np.float32)
    query_sdf(analytic_bank, index, p, CFG)
    query_sdf(analytic_bank, index, p, CFG)
    assert index.rebuilds == 1
    T = analytic_bank.T_W_F[:1].clone()
    T[:, 0, 3] += 0.5
    analytic_bank.set_poses(torch.tensor([0]), T)
    query_sdf(analytic_bank, index, p, CFG)
    assert index.rebuilds == 2
    ids, dist = index.knn(np.array([[-0.45, -0.95, -0.95]]), 2)
    assert int(ids[0, 0]) == 0 and float(dist[0, 0]) < 1e-6
